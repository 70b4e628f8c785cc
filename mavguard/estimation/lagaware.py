"""Lag-aware attack estimator: the RAO's job on a vehicle whose attitude loop lags.

The paper's RAO (rao.py) assumes the attack acts on the acceleration at once
(x' = A x + B (u + F_a)).  On a multirotor the position controller's demand becomes
an attitude demand first, and the achieved horizontal acceleration follows it
through the attitude loop: roughly a second-order lag (wn ~ 15 rad/s, zeta ~ 0.65
for the paper's Table 4 vehicle).  An estimator that ignores it estimates the
lagged attack and, worse, reads the lag of its own correction as more attack;
closing the compensation loop through that error diverges on the rigid body.
The paper's RAO cannot carry the lag: with the lag states in the model, C B of the
augmented system is zero and Theorem 3's matching condition fails.

This estimator models, per axis i (decoupled, NED):

    p' = v + w_p
    v' = a_nom + g + w_v        a_nom: what the guard expects without attack
                                (Eq. 5 on the forwarded setpoint, through the lag)
    g'' = wn^2 (F - g) - 2 zeta wn g'      the attack's share of the achieved
                                           acceleration (absent on an axis without lag:
                                           then g = F)
    F'  = Fd,  Fd' = w_F        the attack at the command level, locally a ramp
    h'' = -omega^2 h            optional: a harmonic attack of known frequency

measured y = [p, v] (and, from ATTITUDE, [g, g']).  It is a discrete-time Kalman
filter of this model, predicted exactly over each measured step (first-order hold
on a_nom, Van Loan for the process noise) and updated with the sample: a
continuous-time observer fed with interpolated samples cannot follow a lag that
is faster than the telemetry (15 rad/s against 10 Hz).  ``F_hat`` is the attack at the command level, not
lagged, so -F_hat cancels it where it enters: in the setpoint.  ``predict(tau)``
extrapolates it along its ramp, to the middle of the next hold interval plus the
link latency.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .linalg import Discretizer, as_vector, expm


def axis_model(wn: float, zeta: float, omega: float = 0.0, attitude: bool = False):
    """Continuous model (M, N_a, C, names) of one axis; N_a maps a_nom into the state.

    ``attitude``: the lag states g, g' are measured too (from ATTITUDE), so C has
    four rows [p, v, g, g'] on a lagged axis.
    """
    names = ["p", "v"]
    if wn > 0:
        names += ["g", "gd"]
    names += ["F", "Fd"]
    if omega > 0:
        names += ["h", "hd"]
    k = {n: i for i, n in enumerate(names)}
    n = len(names)
    M = np.zeros((n, n))
    M[k["p"], k["v"]] = 1.0
    if wn > 0:
        M[k["v"], k["g"]] = 1.0
        M[k["g"], k["gd"]] = 1.0
        M[k["gd"], k["g"]] = -wn * wn
        M[k["gd"], k["gd"]] = -2.0 * zeta * wn
        M[k["gd"], k["F"]] = wn * wn
        if omega > 0:
            M[k["gd"], k["h"]] = wn * wn
    else:
        M[k["v"], k["F"]] = 1.0
        if omega > 0:
            M[k["v"], k["h"]] = 1.0
    M[k["F"], k["Fd"]] = 1.0
    if omega > 0:
        M[k["h"], k["hd"]] = 1.0
        M[k["hd"], k["h"]] = -omega * omega
    N = np.zeros((n, 1))
    N[k["v"], 0] = 1.0
    rows = 4 if (attitude and wn > 0) else 2
    C = np.zeros((rows, n))
    C[0, k["p"]] = 1.0
    C[1, k["v"]] = 1.0
    if rows == 4:
        C[2, k["g"]] = 1.0
        C[3, k["gd"]] = 1.0
    return M, N, C, names


@dataclass
class LagAwareDesign:
    """Noise and process intensities of the lag-aware Kalman filter (docs/theory.md, section 7)."""

    sigma_p: float = 0.002  # position noise per sample [m] (floored: never 0)
    sigma_v: float = 0.005  # velocity noise [m/s]
    sigma_g: float = 0.05  # attitude-derived acceleration noise [m/s^2]
    sigma_gd: float = 0.3  # its rate [m/s^3]
    q_attack: float = 1.0e4  # attack jerk intensity [(m/s^3)^2 s]: how fast F may change
    q_harmonic: float = 1.0e3  # harmonic attack state intensity
    q_model: float = 1.0e-2  # acceleration model error [(m/s^2)^2 s]
    q_lag: float = 1.0  # lag model error on g' [(m/s^3)^2 s]
    q_pos: float = 1.0e-6  # position model error [m^2/s]


class _Axis:
    """A discrete-time Kalman filter of one axis, sampled exactly at each measured step."""

    def __init__(self, wn: float, zeta: float, omega: float, d: LagAwareDesign):
        M, N, C4, names = axis_model(wn, zeta, omega, attitude=wn > 0)
        self.names = names
        self.idx = {n: j for j, n in enumerate(names)}
        n = len(names)
        self.n = n
        self.lagged = wn > 0
        self.omega = omega
        self.C = C4  # rows p, v (and g, g' on a lagged axis)
        Q = np.zeros((n, n))
        k = self.idx
        Q[k["p"], k["p"]] = d.q_pos
        Q[k["v"], k["v"]] = d.q_model
        Q[k["Fd"], k["Fd"]] = d.q_attack
        if "gd" in k:
            Q[k["gd"], k["gd"]] = d.q_lag
        if "hd" in k:
            Q[k["hd"], k["hd"]] = d.q_harmonic
        self.R = np.diag(np.square([d.sigma_p, d.sigma_v, d.sigma_g, d.sigma_gd][:C4.shape[0]]))
        self.M, self.Qc = M, Q
        self._disc = Discretizer(M, N)
        self._qd: dict[int, np.ndarray] = {}
        self.s = np.zeros(n)
        self.P = np.eye(n)
        self.u = None

    def _Qd(self, dt: float) -> np.ndarray:
        """Van Loan: expm([[-M, Qc], [0, M']] dt) = [[., F12], [0, F22]], Qd = F22' F12."""
        key = int(round(dt * 1e6))
        q = self._qd.get(key)
        if q is None:
            n = self.n
            Z = np.zeros((2 * n, 2 * n))
            Z[:n, :n] = -self.M * dt
            Z[:n, n:] = self.Qc * dt
            Z[n:, n:] = self.M.T * dt
            E = expm(Z)
            q = E[n:, n:].T @ E[:n, n:]
            q = 0.5 * (q + q.T)
            if len(self._qd) > 64:
                self._qd.clear()
            self._qd[key] = q
        return q

    def reset(self, p: float, v: float, P0: np.ndarray) -> None:
        self.s[:] = 0.0
        self.s[self.idx["p"]] = p
        self.s[self.idx["v"]] = v
        self.P = P0.copy()
        self.u = None

    def step(self, dt: float, z: np.ndarray, u: float) -> None:
        if self.u is None or dt <= 0:
            self.u = u
            return
        phi, g0, g1 = self._disc(dt)
        # predict (first-order hold on the known input)
        self.s = phi @ self.s + g0[:, 0] * self.u + g1[:, 0] * (u - self.u)
        self.P = phi @ self.P @ phi.T + self._Qd(dt)
        self.u = u
        # update with the rows measured this sample
        m = z.size
        C = self.C[:m]
        R = self.R[:m, :m]
        S = C @ self.P @ C.T + R
        K = np.linalg.solve(S, C @ self.P).T
        self.s = self.s + K @ (z - C @ self.s)
        IKC = np.eye(self.n) - K @ C
        self.P = IKC @ self.P @ IKC.T + K @ R @ K.T  # Joseph form: stays symmetric PSD


class LagAwareEstimator:
    """``step(dt, y, a_nom, lag_meas=None)``; keeps ``F_hat`` (command level) and ``F_dot``.

    ``lag_meas`` (3x2, or a function of the vertical estimate returning one): the
    attack's share of the achieved acceleration and its rate per axis, [g, g'],
    measured from ATTITUDE (``attitude_accel``).  A lagged axis uses it when given;
    without it the filter runs on position and velocity alone.
    """

    def __init__(self, wn, zeta, omega: float = 0.0, design: LagAwareDesign | None = None):
        d = design or LagAwareDesign()
        wn = as_vector(wn, 3, "lag wn")
        zeta = as_vector(zeta, 3, "lag zeta")
        self.design = d
        self.axes = [_Axis(float(wn[i]), float(zeta[i]), float(omega), d) for i in range(3)]
        self.F_hat = np.zeros(3)
        self.F_dot = np.zeros(3)
        self.harmonic = np.zeros(3)
        self.used_attitude = False

    def reset(self, y) -> None:
        y = as_vector(y, 6, "y")
        for i, ax in enumerate(self.axes):
            P0 = np.diag([self.design.sigma_p ** 2, self.design.sigma_v ** 2] + [1.0] * (ax.n - 2))
            if "F" in ax.idx:
                P0[ax.idx["F"], ax.idx["F"]] = 1.0e2
            ax.reset(y[i], y[3 + i], P0)
        self.F_hat[:] = 0.0
        self.F_dot[:] = 0.0
        self.harmonic[:] = 0.0

    def rebase(self, a_nom) -> None:
        for i, ax in enumerate(self.axes):
            if ax.u is not None:
                ax.u = float(a_nom[i])

    def step(self, dt: float, y, a_nom, lag_meas=None) -> np.ndarray:
        """Advance over ``dt``.  The attitude gives the horizontal acceleration only
        once the thrust, i.e. the vertical acceleration, is known, so the vertical
        axis (never lagged) is updated first and a callable ``lag_meas`` gets the
        updated vertical expectation a_z = a_nom_z + F_hat_z."""
        y = np.asarray(y, dtype=float)
        a_nom = np.asarray(a_nom, dtype=float)
        self.used_attitude = False
        meas = lag_meas
        for i in (2, 0, 1):
            if i != 2 and callable(meas):
                meas = meas(a_nom[2] + self.F_hat[2])
            ax = self.axes[i]
            z = [y[i], y[3 + i]]
            if ax.lagged and meas is not None and not callable(meas):
                z += [float(meas[i][0]), float(meas[i][1])]
                self.used_attitude = True
            ax.step(dt, np.array(z), float(a_nom[i]))
            k = ax.idx
            h = ax.s[k["h"]] if "h" in k else 0.0
            self.harmonic[i] = h
            self.F_hat[i] = ax.s[k["F"]] + h
            self.F_dot[i] = ax.s[k["Fd"]] + (ax.s[k["hd"]] if "hd" in k else 0.0)
        return self.F_hat

    def predict(self, tau: float, ramp: bool = True) -> np.ndarray:
        """F_hat extrapolated ``tau`` seconds ahead: the harmonic part exactly along its
        known frequency, the rest along its estimated ramp when ``ramp``."""
        out = np.empty(3)
        for i, ax in enumerate(self.axes):
            k = ax.idx
            f = ax.s[k["F"]] + (ax.s[k["Fd"]] * tau if ramp else 0.0)
            if "h" in k:
                w = ax.omega
                h, hd = ax.s[k["h"]], ax.s[k["hd"]]
                f += h * np.cos(w * tau) + hd / w * np.sin(w * tau)
            out[i] = f
        return out


def attitude_accel(attitude, rates, vertical_accel: float, gravity: float = 9.80665):
    """Achieved horizontal acceleration and its rate from ATTITUDE (NED, ZYX Euler).

    The thrust points along -b3 = -R e3; with T the specific thrust, the vertical
    balance T b3_z = g - a_z gives T, and a_h = -T b3_h.  b3' = R (w x e3) =
    R[:, 0] q - R[:, 1] p with body rates (p, q, r).  The thrust's own rate is
    neglected (it is small while the guard keeps the vertical command steady).
    Returns (a, a') as 3-vectors with zero vertical entries.
    """
    ph, th, ps = attitude
    p, q, _ = rates
    cph, sph = np.cos(ph), np.sin(ph)
    cth, sth = np.cos(th), np.sin(th)
    cps, sps = np.cos(ps), np.sin(ps)
    Rm = np.array([[cps * cth, cps * sth * sph - sps * cph, cps * sth * cph + sps * sph],
                   [sps * cth, sps * sth * sph + cps * cph, sps * sth * cph - cps * sph],
                   [-sth, cth * sph, cth * cph]])
    b3 = Rm[:, 2]
    b3d = Rm[:, 0] * q - Rm[:, 1] * p
    bz = max(b3[2], 0.1)
    T = (gravity - vertical_accel) / bz
    a = np.array([-T * b3[0], -T * b3[1], 0.0])
    # d/dt (b3_h / b3_z) = (b3d_h b3_z - b3_h b3d_z) / b3_z^2
    ad = np.array([-(gravity - vertical_accel) * (b3d[0] * bz - b3[0] * b3d[2]) / (bz * bz),
                   -(gravity - vertical_accel) * (b3d[1] * bz - b3[1] * b3d[2]) / (bz * bz), 0.0])
    return a, ad
