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
filter of this model: the engine predicts it exactly over each measured step
(first-order hold on a_nom, inside the engine's stacked system) and updates it
with the sample through the steady-state gain for that step length (Van Loan for
the process noise, a doubling Riccati solve, cached): a continuous-time observer
fed with interpolated samples cannot follow a lag that is faster than the
telemetry (15 rad/s against 10 Hz).  F_hat is the attack at the command level, not lagged,
so -F_hat cancels it where it enters: in the setpoint.  The engine extrapolates it
along its ramp (and the harmonic along its known frequency) to the middle of the
next hold interval.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .linalg import columns, expm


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


class AxisModel:
    """One axis of the lag-aware filter: its model, noise intensities and steady-state
    Kalman gains per step length (the engine stacks the model and applies the gain)."""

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
        self.Nvec = N[:, 0].copy()
        self._gains: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
        self._qd: dict[int, np.ndarray] = {}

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

    def steady_gain(self, dt: float, rows: int) -> tuple[np.ndarray, np.ndarray]:
        """The steady-state Kalman gain for samples every ``dt`` with the first ``rows``
        measurement rows (2: p, v; 4: with g, g'), and those rows of C (cached)."""
        key = (int(round(dt * 1e6)), rows)
        hit = self._gains.get(key)
        if hit is None:
            C, R = self.C[:rows], self.R[:rows, :rows]
            phi = expm(self.M * (key[0] * 1e-6))
            P = dare_filter(phi, C, self._Qd(key[0] * 1e-6), R)
            K = np.linalg.solve(C @ P @ C.T + R, C @ P).T
            hit = (K, C)
            if len(self._gains) > 64:
                self._gains.clear()
            self._gains[key] = hit
        return hit


def dare_filter(phi: np.ndarray, C: np.ndarray, Q: np.ndarray, R: np.ndarray,
                tol: float = 1e-12, max_iter: int = 60) -> np.ndarray:
    """Steady-state predicted covariance P of x_k+1 = phi x_k + w (Q), y = C x + v (R):
    P = phi (P - P C' (C P C' + R)^-1 C P) phi' + Q, by the structured doubling
    algorithm (quadratic convergence; the dual of the control-form iteration with
    A = phi', B = C')."""
    n = phi.shape[0]
    A = phi.T.copy()
    G = C.T @ np.linalg.solve(R, C)
    H = Q.copy()
    eye = np.eye(n)
    for _ in range(max_iter):
        W = eye + G @ H
        A_W = np.linalg.solve(W.T, A.T).T  # A W^-1
        G_new = G + A_W @ G @ A.T
        H_new = H + A.T @ H @ np.linalg.solve(W, A)
        A = A_W @ A
        done = np.max(np.abs(H_new - H)) <= tol * max(1.0, np.max(np.abs(H_new)))
        G, H = G_new, H_new
        if done:
            break
    else:
        raise ValueError("lag-aware filter: the Riccati iteration did not converge")
    return 0.5 * (H + H.T)


def attitude_accel(att, vertical_accel, gravity: float = 9.80665):
    """Achieved horizontal acceleration and its rate from ATTITUDE (NED, ZYX Euler).

    ``att`` = (roll, pitch, yaw, p, q, r): one sample (a sequence of six) with a float
    ``vertical_accel``, or rows (m x 6) with an array of m.  Returns (a_x, a_y, a_x',
    a_y'), floats or arrays of m.

    The thrust points along -b3 = -R e3; with T the specific thrust, the vertical
    balance T b3_z = g - a_z gives T, and a_h = -T b3_h.  b3' = R (w x e3) =
    R[:, 0] q - R[:, 1] p with body rates (p, q, r).  The thrust's own rate is
    neglected (it is small while the guard keeps the vertical command steady).
    """
    xp, (ph, th, ps, p, q, _) = columns(att)
    cph, sph, cth, sth, cps, sps = xp.cos(ph), xp.sin(ph), xp.cos(th), xp.sin(th), xp.cos(ps), xp.sin(ps)
    # columns of R = Rz(psi) Ry(theta) Rx(phi)
    r00, r10, r20 = cps * cth, sps * cth, -sth
    r01, r11 = cps * sth * sph - sps * cph, sps * sth * sph + cps * cph
    b0, b1, b2 = cps * sth * cph + sps * sph, sps * sth * cph - cps * sph, cth * cph
    d0, d1, d2 = r00 * q - r01 * p, r10 * q - r11 * p, r20 * q - (cth * sph) * p  # b3'
    bz = xp.maximum(b2, 0.1)
    g_az = gravity - vertical_accel
    T = g_az / bz
    # d/dt (b3_h / b3_z) = (b3d_h b3_z - b3_h b3d_z) / b3_z^2
    k = g_az / (bz * bz)
    return -T * b0, -T * b1, -k * (d0 * bz - b0 * d2), -k * (d1 * bz - b1 * d2)
