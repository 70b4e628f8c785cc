"""The model's own error, bounded (docs/theory.md, section 13).

The observers predict the vehicle's acceleration from the setpoint through a linear
response lag and a static envelope.  On a real airframe that prediction is exact only
at rest: the attitude loop lags the tilt angle, not the acceleration (a = g tan(theta)),
the thrust is projected on an attitude that is still turning, and the saturation is a
thrust-vector rule the envelope approximates.  During a legitimate transient the error
e_a of the expected acceleration is therefore not inside the constant allowance m_bar;
it is inside a bound that the transient itself gives, per axis,

    mu = d_lag [|u_0,h - a_0,h|, |u_0,h - a_0,h|, |u_0,z - a_0,z|] + d_sat |s(u_0)| 1
         + e_z |u_0,h - a_0,h| (|u_0,h| + |a_0,h|) / g                                      (13.1)

with u_0 the command the GCS's setpoint gives (Eq. 5), a_0 the same through the lag
(what the model expects achieved), s the envelope's excess, e_z the unit vector down:
  * d_lag, the relative error of the lag model on a transient: |e_a| <= d_lag |u - a|,
    measured from step responses of the vehicle (``mavguard identify``; docs); the tilt
    lags as a vector, so its error turns between the horizontal axes, which both take
    the norm of the horizontal transient;
  * d_sat, the relative error of the envelope on the part it clips;
  * the vertical term, second order: with the tilt theta lagging its target theta_d,
    a thrust projected on the target attitude (PX4's collective = T_z / cos theta_d) or
    on the current one (the paper's f = F~ . b3) leaves a vertical error of
    g |cos theta / cos theta_d - 1| or g sin theta |sin(theta - theta_d)| / cos theta_d,
    both <= |a_h - a_d,h| (|a_h| + |a_d,h|) / g to second order (tan theta = a_h / g).

The bound is 0 in steady flight (u_0 = a_0, nothing clipped), so it costs no
sensitivity there: a setpoint attack does not move u_0 (the guard computes it from the
GCS's setpoint) and is detected as before.  During a maneuver it widens:

* the interval bounds, by Delta' = Psi Delta + B mu (the interval observer's own error
  system, driven by the extra acceleration error; Psi Metzler keeps Delta >= 0, so
  inclusion holds with xu + Delta, xl - Delta whenever |e_a| <= mu);
* the attack estimate's thresholds, by nu: F_hat responds linearly to e_a with some
  impulse response h (the filter's, sampled); with |h_k| <= c a^k (an envelope fitted to
  the computed h) the spurious part of F_hat obeys |F_hat_sp,k| <= sum_j |h_k-j| mu_j <=
  nu_k, nu_k = a nu_k-1 + c mu_k.  F_hat within nu of zero is not evidence: the
  detector and the engagement see shrink(F_hat, nu).

What an attacker gets from this: nothing in steady flight; during a maneuver of size
|u_0 - a_0| an attack adds to the acceleration error unnoticed only while its effect
stays inside mu, i.e. below d_lag times the maneuver's own transient (measured in
docs/theory.md, section 13).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .equations import recur
from .linalg import expm
from .model import B

GRAVITY = 9.80665


@dataclass(frozen=True)
class ModelError:
    """The relative errors of the model that (13.1) scales; zero: the paper's exact model."""

    lag: float = 0.0  # d_lag: |e_a| <= lag |u - a| on a transient
    sat: float = 0.0  # d_sat: |e_a| <= sat |s| where the envelope clips
    coupling: bool = False  # the vertical second-order term of a tilting thrust
    memory: float = 0.0  # tau_m: the transient's size is held, decaying with this time constant [s]
    rate: float = 0.0  # d_rate: the acceleration's rate (ATTITUDE's body rates) is off by <= rate |a_0'| (held)

    @property
    def active(self) -> bool:
        return self.lag > 0 or self.sat > 0 or self.coupling or self.rate > 0


def transient(err: ModelError, u0: np.ndarray, a0: np.ndarray, s0) -> np.ndarray:
    """The transient's size that (13.1) scales, one sample (3,) or rows (m, 3):
    d_lag [|D_h|, |D_h|, |D_z|] + d_sat |s0|, D = u0 - a0 (u0 the GCS's command as the
    vehicle can follow it, a0 the same through the lag, s0 what the envelope clipped,
    None: nothing)."""
    if u0.ndim == 1:  # one sample, on floats (the live path)
        dx, dy, dz = float(u0[0] - a0[0]), float(u0[1] - a0[1]), float(u0[2] - a0[2])
        dh = err.lag * math.hypot(dx, dy)
        sat = 0.0
        if s0 is not None and err.sat > 0:
            sat = err.sat * math.sqrt(float(s0[0] * s0[0] + s0[1] * s0[1] + s0[2] * s0[2]))
        return np.array((dh + sat, dh + sat, err.lag * abs(dz) + sat))
    d = u0 - a0
    # the tilt lags as a vector: its error turns between x and y, so both horizontal
    # axes take the norm of the horizontal transient
    dh = np.hypot(d[..., 0], d[..., 1])
    mu = err.lag * np.stack([dh, dh, np.abs(d[..., 2])], axis=-1)
    if s0 is not None and err.sat > 0:
        mu = mu + err.sat * np.sqrt(np.sum(s0 * s0, axis=-1, keepdims=True))
    return mu


def coupling(err: ModelError, u0: np.ndarray, a0: np.ndarray) -> np.ndarray:
    """The vertical second-order term of (13.1): |D_h| (|u0_h| + |a0_h|) / g on z."""
    if u0.ndim == 1:  # one sample, on floats (the live path)
        if not err.coupling:
            return np.zeros(3)
        ux, uy, ax, ay = float(u0[0]), float(u0[1]), float(a0[0]), float(a0[1])
        z = math.hypot(ux - ax, uy - ay) * (math.hypot(ux, uy) + math.hypot(ax, ay)) / GRAVITY
        return np.array((0.0, 0.0, z))
    d = u0 - a0
    z = np.hypot(d[..., 0], d[..., 1]) * (np.hypot(u0[..., 0], u0[..., 1]) + np.hypot(a0[..., 0], a0[..., 1]))
    z = z / GRAVITY if err.coupling else 0.0 * z
    return np.stack([np.zeros_like(z), np.zeros_like(z), z], axis=-1)


def held(err: ModelError, dt: float, prev, x: np.ndarray, frozen: bool = False) -> np.ndarray:
    """The transient's size held: P_k = max(x_k, e^(-dt / tau_m) P_k-1), for one sample
    (``prev`` the last P, or None at a start) or rows (``prev`` the P before the first
    row).  A lag model's error outlives the instant its transient is large (its phase
    error shows when u - a crosses zero), so the bound keeps the recent peak for the
    lag's own memory.  Rows: P_k = max_j x_j e^(-(k - j) dt / tau_m), a running maximum
    in the log domain.

    ``frozen`` (under attack evidence, 13.4): the held size may not grow,
    P_k = min(max(x_k, e^(-dt / tau_m) P_k-1), P_k-1), one row after the other."""
    if prev is None:
        return x
    if frozen:
        a = math.exp(-dt / err.memory) if err.memory > 0 else 0.0
        if x.ndim == 1:
            return np.minimum(np.maximum(x, a * prev), prev)
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(prev))):
            out = np.empty_like(x)
            p = prev
            for k in range(x.shape[0]):
                p = np.minimum(np.maximum(x[k], a * p), p)
                out[k] = p
            return out
        # the same float64 operations, one column at a time on Python floats (five times
        # faster than a row of numpy calls per sample): p = min(max(x, a p), p)
        cols = []
        for col, p in zip(x.T.tolist(), np.broadcast_to(prev, x.shape[1:]).tolist()):
            run = []
            for xv in col:
                lo = a * p
                v = xv if xv > lo else lo
                p = v if v < p else p
                run.append(p)
            cols.append(run)
        return np.array(cols).T.reshape(x.shape)
    if err.memory <= 0:
        return x
    c = dt / err.memory
    if x.ndim == 1:
        return np.maximum(x, math.exp(-c) * prev)
    m = x.shape[0]
    j = np.arange(1, m + 1)[:, None] * c
    with np.errstate(divide="ignore"):
        lx = np.concatenate([np.log(prev)[None, :], np.log(x) + j])
    return np.exp(np.maximum.accumulate(lx, axis=0)[1:] - j)


class Widening:
    """Delta' = Psi Delta + B mu + q, sampled exactly with a first-order hold on the
    inputs w = [mu; q] (3 + 6): the interval bounds' widening (13.2), mu the acceleration
    error's bound, q the noise's share beyond the configured noise (|L| dn, section 14).
    e^{Psi h} and the hold integrals are elementwise >= 0 for a Metzler Psi, so Delta
    stays >= 0 from Delta(0) = 0 for inputs >= 0."""

    def __init__(self, Psi: np.ndarray):
        self.Psi = np.asarray(Psi, float)
        self.Bw = np.hstack([B, np.eye(6)])
        self._cache: dict[int, tuple] = {}

    def discrete(self, dt: float) -> tuple:
        key = int(round(dt * 1e6))
        hit = self._cache.get(key)
        if hit is None:
            h = key * 1e-6
            n, m = 6, 9
            z = np.zeros((n + 2 * m, n + 2 * m))
            z[:n, :n] = self.Psi * h
            z[:n, n:n + m] = self.Bw * h
            z[n:n + m, n + m:] = np.eye(m)
            e = expm(z)
            phi, g0, g1 = e[:n, :n], e[:n, n:n + m], e[:n, n + m:]
            # x1 = phi x0 + (g0 - g1) mu0 + g1 mu1, each part >= 0 elementwise
            hit = (np.ascontiguousarray(phi.T), np.ascontiguousarray((g0 - g1).T), np.ascontiguousarray(g1.T))
            if len(self._cache) > 64:
                self._cache.clear()
            self._cache[key] = hit
        return hit

    def jump(self, dw: np.ndarray) -> np.ndarray:
        """The steady widening an input step dw >= 0 adds, -Psi^-1 Bw dw (>= 0: -Psi^-1 >= 0
        for a Metzler Hurwitz Psi): taken at once when the noise estimate rises."""
        return -np.linalg.solve(self.Psi, self.Bw @ dw)

    def step(self, delta: np.ndarray, dt: float, mu0: np.ndarray, mu1: np.ndarray) -> np.ndarray:
        phiT, g0T, g1T = self.discrete(dt)
        return delta @ phiT + mu0 @ g0T + mu1 @ g1T

    def run(self, delta: np.ndarray, dt: float, mu_prev: np.ndarray, mu: np.ndarray) -> np.ndarray:
        """Rows: Delta after each step of a run (mu at the start and the end of each)."""
        phiT, g0T, g1T = self.discrete(dt)
        return recur(delta, phiT.T, mu_prev @ g0T + mu @ g1T)


def envelope_of(h: np.ndarray, dt: float) -> tuple[float, float]:
    """(c, a) with |h_k| <= c a^k for every k and the bound's sum c / (1 - a) smallest over
    a grid of decay times (13.3): the first-order filter that bounds F_hat's spurious part."""
    h = np.abs(np.asarray(h, float))
    k = np.arange(h.size)
    best = None
    for tau in np.geomspace(0.02, 5.0, 60):
        a = math.exp(-dt / tau)
        c = float(np.max(h / a ** k))
        total = c / (1.0 - a)
        if best is None or total < best[0]:
            best = (total, c, a)
    return best[1], best[2]


def shrink(F: np.ndarray, nu: np.ndarray) -> np.ndarray:
    """F_hat less what the model's error explains: sign(F) max(|F| - nu, 0) per axis."""
    return np.sign(F) * np.maximum(np.abs(F) - nu, 0.0)
