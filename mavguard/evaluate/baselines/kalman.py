"""Chi-square and CUSUM tests on the innovations of the lag-aware Kalman filter.

The residual generator is a separate instance of the lag-aware filter's model
(``estimation/lagaware.py``: ``axis_model``'s lag, the noise intensities of the guard's
``LagAwareDesign``) under the no-attack hypothesis H0: per axis

    p' = v,   v' = g,   g'' = wn^2 (u - g) - 2 zeta wn g'      (a lagged axis)
    p' = v,   v' = u                                           (an axis without lag)

with u Eq. 5's command for the setpoint the vehicle was sent (``common.command``), zero-
order hold over each measured step, process noise q_pos on p, q_model on v, q_lag on g',
measurement [p, v] with the design's noise floors (or the noise the guard was told, if
larger).  Unlike the guard's own filter it has no attack states: an attack is a change
of the innovations' mean, which is what a chi-square or CUSUM test looks for (a filter
that estimates the attack would absorb it into its states and whiten the innovations
again).  Steady-state gain and innovation covariance S for each step length
(``lagaware.dare_filter``), cached.

* chi-square (Mehra and Peschon, "An innovations approach to fault detection and
  diagnosis in dynamic systems", Automatica 7, 1971; the chi-square detector of the
  paper's ref. [17]): the normalised innovation squared nu' S^-1 nu (6 degrees of freedom
  a sample) summed over a sliding window of ``CHI2_WINDOW`` s; alarm above h.
* CUSUM (Page, "Continuous inspection schemes", Biometrika 41, 1954; on the same
  innovations): g_k = max(0, g_k-1 + NIS_k / 6 - kappa), alarm above h.  kappa (the
  drift) and h come from the tuning (``baselines/__init__.py``): its ARL0 is set by
  giving it the proposed chain's false-alarm rate on the legit suite.
"""

from __future__ import annotations

import numpy as np

from mavguard.estimation.lagaware import LagAwareDesign, dare_filter
from mavguard.estimation.linalg import expm

from .common import command

__all__ = ["innovations", "chi2_statistic", "cusum_statistic", "CHI2_WINDOW"]

CHI2_WINDOW = 0.2  # s: the chi-square test's window (10 samples at 50 Hz)


class _Axis:
    def __init__(self, wn: float, zeta: float, design: LagAwareDesign, sigma: tuple):
        if wn > 0:
            M = np.array([[0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1], [0, 0, -wn * wn, -2 * zeta * wn]], float)
            N = np.array([0, 0, 0, wn * wn], float)
            q = [design.q_pos, design.q_model, 0.0, design.q_lag]
        else:
            M = np.array([[0, 1], [0, 0]], float)
            N = np.array([0, 1], float)
            q = [design.q_pos, design.q_model]
        self.M, self.N, self.Qc = M, N, np.diag(q)
        self.n = M.shape[0]
        self.lagged = wn > 0
        self.C = np.eye(self.n)[:2]
        self.R = np.diag(np.square([max(design.sigma_p, sigma[0]), max(design.sigma_v, sigma[1])]))
        self._cache: dict = {}

    def step(self, dt: float) -> tuple:
        """(Phi, Gamma, K, S^-1) for samples ``dt`` apart (cached per microsecond)."""
        key = int(round(dt * 1e6))
        hit = self._cache.get(key)
        if hit is None:
            n, h = self.n, key * 1e-6
            Z = np.zeros((n + 1, n + 1))
            Z[:n, :n], Z[:n, n] = self.M * h, self.N * h
            E = expm(Z)
            phi, gam = E[:n, :n], E[:n, n]
            V = np.zeros((2 * n, 2 * n))  # Van Loan
            V[:n, :n], V[:n, n:], V[n:, n:] = -self.M * h, self.Qc * h, self.M.T * h
            F = expm(V)
            Qd = F[n:, n:].T @ F[:n, n:]
            Qd = 0.5 * (Qd + Qd.T)
            P = dare_filter(phi, self.C, Qd, self.R)
            S = self.C @ P @ self.C.T + self.R
            K = P @ self.C.T @ np.linalg.inv(S)
            hit = self._cache[key] = (phi, gam, K, np.linalg.inv(S))
        return hit


def innovations(rec) -> np.ndarray:
    """The normalised innovation squared nu' S^-1 nu per sample (sum over the three axes,
    6 degrees of freedom); NaN at each (re)start."""
    m = rec.model
    design = rec.design if getattr(rec, "design", None) is not None else LagAwareDesign()
    axes = [_Axis(m.lag.wn[i], m.lag.zeta[i], design, rec.sigma) for i in range(3)]
    u = command(rec)
    n = len(rec)
    nis = np.full(n, np.nan)
    xs = [None, None, None]
    for k in range(n):
        if rec.start[k]:
            for i, ax in enumerate(axes):
                x = np.zeros(ax.n)
                x[0], x[1] = rec.p[k, i], rec.v[k, i]
                if ax.lagged:
                    x[2] = u[k, i]
                xs[i] = x
            continue
        dt = rec.t[k] - rec.t[k - 1]
        total = 0.0
        for i, ax in enumerate(axes):
            phi, gam, K, Si = ax.step(dt)
            x = phi @ xs[i] + gam * u[k - 1, i]
            nu = np.array([rec.p[k, i] - x[0], rec.v[k, i] - x[1]])
            total += float(nu @ Si @ nu)
            xs[i] = x + K @ nu
        nis[k] = total
    return nis


def chi2_statistic(rec, nis: np.ndarray, window: float = CHI2_WINDOW) -> np.ndarray:
    """The sum of NIS over the last ``window`` s (since the last restart)."""
    out = np.full(len(nis), np.nan)
    acc, q = 0.0, []
    for k in range(len(nis)):
        if rec.start[k]:
            acc, q = 0.0, []
            continue
        q.append((rec.t[k], nis[k]))
        acc += nis[k]
        while q and q[0][0] <= rec.t[k] - window + 1e-9:
            acc -= q.pop(0)[1]
        out[k] = acc
    return out


def cusum_statistic(rec, nis: np.ndarray, kappa: float) -> np.ndarray:
    """Page's CUSUM of NIS / 6 - kappa, reset at each restart."""
    out = np.full(len(nis), np.nan)
    g = 0.0
    for k in range(len(nis)):
        if rec.start[k]:
            g = 0.0
            continue
        g = max(0.0, g + nis[k] / 6.0 - kappa)
        out[k] = g
    return out
