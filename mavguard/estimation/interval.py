"""Interval observer (Pan et al., Section 3.2, Theorem 2, Eq. 22-26), full-state form.

The guard measures the whole state (LOCAL_POSITION_NED: p and v), so C = I6, the
transformation U of Eq. 22 is the identity and h2 is empty (n - p = 0).  Eq. 25
then reads, with the output-injection sign corrected (the paper adds L_io e_y with
L_io = A11 - A12 G - Psi, which makes the error matrix 2 A - Psi instead of Psi):

    xu' = A xu - L (xu - y) + B a + D+ dd_hi - D- dd_lo + |L| n + B m
    xl' = A xl - L (xl - y) + B a + D+ dd_lo - D- dd_hi - |L| n - B m
    L = A - Psi,  Psi Metzler and Hurwitz                  (Theorem 2)

so the bound errors eu = xu - x, el = x - xl obey

    eu' = Psi eu + (D+ dd_hi - D- dd_lo - D dd) + (L n_y + |L| n) + B (m - e_a) >= ...

Every forcing term is >= 0 when dd is inside its bounds (Lemma 1), the telemetry
noise n_y is inside +-n and the acceleration model error e_a inside +-m; Psi
Metzler keeps eu, el >= 0 from eu(0), el(0) >= 0 (Lemma 3, Eq. 26).  An attack adds
-B F_a to eu' (and +B F_a to el'), which no bound covers: y leaves [xl, xu].

The residual of Property 4 compares the measurement with the bounds widened by the
noise bound:  r = max(max(y - n - xu), max(xl - y - n)).  r > 0 is attack evidence.

``a`` is the acceleration the guard expects the vehicle to achieve with the setpoint
it forwarded (Eq. 5 on the measured state, through the vehicle's response lag when
one is configured); ``m`` bounds how wrong that expectation can be without an
attack (controller fed with noisy telemetry, sampling, unmodelled lag).
"""

from __future__ import annotations

import numpy as np

from .linalg import Discretizer, as_matrix, as_vector
from .model import A, B


def is_metzler(M: np.ndarray, tol: float = 1e-12) -> bool:
    off = M - np.diag(np.diag(M))
    return bool(np.all(off >= -tol))


class IntervalObserver:
    """``step(dt, y, a)``; keeps ``upper``, ``lower`` and the residual ``r``."""

    def __init__(self, Psi, D, dd_lower, dd_upper, noise_bound=None, accel_bound=None,
                 init_margin: float = 0.05):
        self.Psi = as_matrix(Psi, (6, 6), "interval Psi")
        if not is_metzler(self.Psi):
            raise ValueError("interval observer matrix Psi must be Metzler (Theorem 2)")
        if np.max(np.linalg.eigvals(self.Psi).real) >= 0:
            raise ValueError("interval observer matrix Psi must be Hurwitz (Theorem 2)")
        self.D = as_matrix(D, (6, None), "D")
        q = self.D.shape[1]
        lo = as_vector(dd_lower, q, "dd_lower")
        hi = as_vector(dd_upper, q, "dd_upper")
        self.n_bar = np.zeros(6) if noise_bound is None else as_vector(noise_bound, 6, "noise bound")
        self.m_bar = np.zeros(3) if accel_bound is None else as_vector(accel_bound, 3, "accel bound")
        self.L = A - self.Psi
        Dp, Dm = np.maximum(self.D, 0.0), np.maximum(-self.D, 0.0)  # Definition 2
        slack = np.abs(self.L) @ self.n_bar + B @ self.m_bar
        # Lemma 1: D+ lo - D- hi <= D dd <= D+ hi - D- lo
        self.w_upper = Dp @ hi - Dm @ lo + slack
        self.w_lower = Dp @ lo - Dm @ hi - slack
        # x' = Psi x + [L, B, I] [y; a; w]
        self._disc = Discretizer(self.Psi, np.hstack([self.L, B, np.eye(6)]))
        self.init_margin = float(init_margin)
        self.upper = np.zeros(6)
        self.lower = np.zeros(6)
        self.r = -np.inf
        self.violation = np.zeros(6)
        self._w_prev = None

    def reset(self, y) -> None:
        """Eq. 26 with C = I: bounds around the first measurement, widened by the noise.

        ``y`` may be one measurement (6,) or a batch (N, 6) of independent flights
        (the observer is linear, so a batch runs in one set of matrix products)."""
        y = np.asarray(y, dtype=float)
        self.upper = y + self.n_bar + self.init_margin
        self.lower = y - self.n_bar - self.init_margin
        self.r = -np.inf if y.ndim == 1 else np.full(y.shape[0], -np.inf)
        self.violation = np.zeros_like(y)
        self._w_prev = None

    def rebase(self, a) -> None:
        """The expected acceleration jumped at this sample (a new setpoint went out)."""
        if self._w_prev is not None:
            self._w_prev = (self._w_prev[0], np.asarray(a, dtype=float))

    def step(self, dt: float, y, a):
        y = np.asarray(y, dtype=float)
        a = np.asarray(a, dtype=float)
        if self._w_prev is None:
            self.reset(y)
            self._w_prev = (y, a)
            return self.r
        y0, a0 = self._w_prev
        phi, g0, g1 = self._disc(dt)
        # x' = Psi x + [L, B, I] [y; a; w], w the bound's forcing, sampled with
        # first-order hold on y and a (row vectors: works for one flight or a batch)
        gy, ga, gw = g0[:, :6], g0[:, 6:9], g0[:, 9:]
        hy, ha = g1[:, :6], g1[:, 6:9]
        common = y0 @ gy.T + a0 @ ga.T + (y - y0) @ hy.T + (a - a0) @ ha.T
        self.upper = self.upper @ phi.T + common + gw @ self.w_upper
        self.lower = self.lower @ phi.T + common + gw @ self.w_lower
        # r(t) = max{ max(y - n - xu), max(xl - y - n) }     (Property 4)
        over = y - self.n_bar - self.upper
        under = self.lower - y - self.n_bar
        self.violation = np.maximum(over, under)
        r = np.max(self.violation, axis=-1)
        self.r = float(r) if np.ndim(r) == 0 else r
        self._w_prev = (y, a)
        return self.r
