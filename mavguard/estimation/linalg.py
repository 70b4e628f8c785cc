"""Small linear-algebra helpers for the estimators (numpy only).

* ``as_matrix`` validates a matrix once, at construction, and names it in the error
  (the python-control ``_ssmatrix`` idea).
* ``expm`` is a scaling-and-squaring Taylor exponential, accurate to round-off for
  the small, modestly scaled matrices the observers use (no scipy in the hot path).
* ``Discretizer`` turns x' = M x + N w into its exact sampled form for a measured,
  irregular step h, with w interpolated linearly between samples (first-order
  hold), and caches the result per step length: telemetry steps are quantised to
  the vehicle's millisecond clock, so a flight sees only a handful of distinct h.
* ``columns`` lets an elementwise formula be written once for one sample and for
  rows of samples (the engine's live step and its batch path, batch.py).
"""

from __future__ import annotations

import math
from typing import Optional, Sequence

import numpy as np


class Scalar:
    """numpy's elementwise functions for one sample held as Python floats, where numpy's
    per-call overhead would cost ~10x the arithmetic (the engine's forwarding thread)."""

    cos, sin, sqrt, hypot = math.cos, math.sin, math.sqrt, math.hypot
    maximum, minimum = max, min

    @staticmethod
    def where(cond, a, b):
        return a if cond else b

    @staticmethod
    def stack(cols):
        return np.array(cols)

    @staticmethod
    def col(a):
        return a


class Rows:
    """The same functions on rows of samples (arrays of m)."""

    cos, sin, sqrt, hypot = np.cos, np.sin, np.sqrt, np.hypot
    maximum, minimum, where = np.maximum, np.minimum, np.where

    @staticmethod
    def stack(cols):
        return np.stack(cols, axis=-1)

    @staticmethod
    def col(a):
        """A per-sample value as a column, to scale rows."""
        return a[:, None]


def columns(a):
    """``(xp, cols)``: the columns of ``a`` and the functions to compute with them, so that
    an elementwise formula is written once.  One sample (a 1-D array or a sequence):
    Python floats and ``Scalar``; rows (m x k): arrays of m and ``Rows``.
    ``xp.stack(cols)`` puts computed columns back together as (k,) or (m, k)."""
    if isinstance(a, np.ndarray):
        return (Scalar, a.tolist()) if a.ndim == 1 else (Rows, list(a.T))
    return Scalar, (a if isinstance(a, list) else [float(c) for c in a])


class ShapeError(ValueError):
    """A matrix has the wrong shape or content (a configuration mistake)."""


def as_matrix(value, shape: Optional[Sequence[Optional[int]]] = None, name: str = "matrix",
              square: bool = False) -> np.ndarray:
    """Return ``value`` as a 2-D float array, checking its shape and finiteness.

    ``shape`` may hold None for a free dimension.  1-D input is read as a column.
    """
    try:
        m = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise ShapeError(f"{name} must be a numeric matrix, got {value!r}") from None
    if m.ndim == 0:
        m = m.reshape(1, 1)
    elif m.ndim == 1:
        m = m.reshape(-1, 1)
    elif m.ndim != 2:
        raise ShapeError(f"{name} must be 2-D, got {m.ndim}-D")
    if square and m.shape[0] != m.shape[1]:
        raise ShapeError(f"{name} must be square, got {m.shape[0]}x{m.shape[1]}")
    if shape is not None:
        for got, want, what in zip(m.shape, shape, ("rows", "columns")):
            if want is not None and got != want:
                want_s = "x".join("*" if s is None else str(s) for s in shape)
                raise ShapeError(f"{name} must be {want_s}, got {m.shape[0]}x{m.shape[1]}")
    if not np.all(np.isfinite(m)):
        raise ShapeError(f"{name} has non-finite entries")
    return m


def as_vector(value, n: int, name: str = "vector") -> np.ndarray:
    try:
        v = np.array(value, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise ShapeError(f"{name} must be {n} numbers, got {value!r}") from None
    if v.size == 1 and n > 1:
        v = np.full(n, float(v[0]))
    if v.size != n:
        raise ShapeError(f"{name} must have {n} entries, got {v.size}")
    if not np.all(np.isfinite(v)):
        raise ShapeError(f"{name} has non-finite entries")
    return v


def expm(a: np.ndarray) -> np.ndarray:
    """Matrix exponential by scaling and squaring with a degree-18 Taylor series."""
    a = np.asarray(a, dtype=float)
    norm = np.max(np.sum(np.abs(a), axis=1)) if a.size else 0.0
    s = 0
    if norm > 0.5:
        s = int(np.ceil(np.log2(norm / 0.5)))
    x = a / (2.0 ** s)
    n = a.shape[0]
    result = np.eye(n)
    term = np.eye(n)
    for k in range(1, 19):
        term = term @ x / k
        result = result + term
    for _ in range(s):
        result = result @ result
    return result


class Discretizer:
    """Exact sampled form of x' = M x + N w with first-order-hold input.

    For a step of length h with w going linearly from w0 to w1:
        x1 = Phi x0 + G0 w0 + G1 (w1 - w0),
    read off expm([[M h, N h, 0], [0, 0, I], [0, 0, 0]]) = [[Phi, G0, G1], [0, I, I], [0, 0, I]].
    """

    def __init__(self, M: np.ndarray, N: np.ndarray, resolution: float = 1e-6, cache_size: int = 64):
        self.M = np.asarray(M, dtype=float)
        self.N = np.asarray(N, dtype=float)
        n, m = self.N.shape
        if self.M.shape != (n, n):
            raise ShapeError(f"M must be {n}x{n}, got {self.M.shape[0]}x{self.M.shape[1]}")
        self._n, self._m = n, m
        self._res = resolution
        self._cache: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self._cache_size = cache_size

    def __call__(self, h: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        key = int(round(h / self._res))
        hit = self._cache.get(key)
        if hit is not None:
            return hit
        h = key * self._res
        n, m = self._n, self._m
        z = np.zeros((n + 2 * m, n + 2 * m))
        z[:n, :n] = self.M * h
        z[:n, n:n + m] = self.N * h
        z[n:n + m, n + m:] = np.eye(m)
        e = expm(z)
        out = (e[:n, :n].copy(), e[:n, n:n + m].copy(), e[:n, n + m:].copy())
        if len(self._cache) >= self._cache_size:
            self._cache.pop(next(iter(self._cache)))
        self._cache[key] = out
        return out
