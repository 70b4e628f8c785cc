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

measured y = [p, v].  The gain is the steady-state Kalman gain of this model
(computed by ``mavguard design``), and the observer is sampled exactly for each
measured step like the others.  ``F_hat`` is the attack at the command level, not
lagged, so -F_hat cancels it where it enters: in the setpoint.  ``predict(tau)``
extrapolates it along its ramp, to the middle of the next hold interval plus the
link latency.
"""

from __future__ import annotations

import numpy as np

from .linalg import Discretizer, as_matrix, as_vector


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


class LagAwareEstimator:
    """``step(dt, y, a_nom, lag_meas=None)``; keeps ``F_hat`` (command level) and ``F_dot``.

    ``lag_meas`` (3x2, optional): the attack's share of the achieved acceleration and
    its rate per axis, [g, g'], measured from ATTITUDE (``attitude_accel``).  Axes
    with a lag then use the gain designed for the four measurements; without it
    (no ATTITUDE, or an axis without lag) the position/velocity gain.
    """

    def __init__(self, axes: list[dict]):
        """``axes``: three dicts with wn, zeta, omega, the gain K (n x 2) and optionally
        K_att (n x 4), the gain when the lag states are measured."""
        if len(axes) != 3:
            raise ValueError("the lag-aware estimator needs one model per axis (3)")
        self.axes = []
        for i, ax in enumerate(axes):
            wn, zeta, omega = float(ax.get("wn", 0.0)), float(ax.get("zeta", 0.7)), float(ax.get("omega", 0.0))
            modes = {}
            for mode, key, att in (("pv", "K", False), ("att", "K_att", True)):
                if key not in ax or (att and wn <= 0):
                    continue
                M, N, C, names = axis_model(wn, zeta, omega, attitude=att)
                K = as_matrix(ax[key], (len(names), C.shape[0]), f"lag-aware {key}[{i}]")
                Mo = M - K @ C
                if np.max(np.linalg.eigvals(Mo).real) >= 0:
                    raise ValueError(f"lag-aware estimator axis {i} ({mode}) is not stable with its gain")
                modes[mode] = Discretizer(Mo, np.hstack([N, K]))
            if "pv" not in modes:
                raise ValueError(f"lag-aware estimator axis {i} has no position/velocity gain K")
            idx = {n: j for j, n in enumerate(axis_model(wn, zeta, omega)[3])}
            self.axes.append({"modes": modes, "s": np.zeros(len(idx)), "idx": idx, "w": None,
                              "lagged": wn > 0})
        self.F_hat = np.zeros(3)
        self.F_dot = np.zeros(3)
        self.harmonic = np.zeros(3)
        self.used_attitude = False

    def reset(self, y) -> None:
        y = as_vector(y, 6, "y")
        for i, ax in enumerate(self.axes):
            ax["s"][:] = 0.0
            ax["s"][ax["idx"]["p"]] = y[i]
            ax["s"][ax["idx"]["v"]] = y[3 + i]
            ax["w"] = None
        self.F_hat[:] = 0.0
        self.F_dot[:] = 0.0
        self.harmonic[:] = 0.0

    def rebase(self, a_nom) -> None:
        for i, ax in enumerate(self.axes):
            if ax["w"] is not None:
                ax["w"][0] = float(a_nom[i])

    def step(self, dt: float, y, a_nom, lag_meas=None) -> np.ndarray:
        """Advance over ``dt``.  ``lag_meas`` is a (3x2) array or a function of the
        updated vertical estimate (a_z expected, F_hat_z) returning one: the attitude
        gives the horizontal acceleration only once the thrust, i.e. the vertical
        acceleration, is known, so the vertical axis (never lagged) is updated first."""
        y = np.asarray(y, dtype=float)
        a_nom = np.asarray(a_nom, dtype=float)
        self.used_attitude = False
        meas = lag_meas
        for i in (2, 0, 1):
            if i != 2 and callable(meas):
                meas = meas(a_nom[2] + self.F_hat[2])
            self._step_axis(i, dt, y, a_nom, None if callable(meas) else meas)
        return self.F_hat

    def _step_axis(self, i: int, dt: float, y, a_nom, lag_meas) -> None:
        ax = self.axes[i]
        use_att = lag_meas is not None and "att" in ax["modes"]
        w = [a_nom[i], y[i], y[3 + i]]
        if use_att:
            w += [float(lag_meas[i][0]), float(lag_meas[i][1])]
        w = np.array(w)
        prev = ax["w"]
        if prev is None or dt <= 0:
            if prev is None:
                ax["s"][ax["idx"]["p"]] = y[i]
                ax["s"][ax["idx"]["v"]] = y[3 + i]
            ax["w"] = w
            return
        if prev.size != w.size:  # the measurement set changed: hold what is new
            prev = np.concatenate([prev[:3], w[3:]]) if w.size > prev.size else prev[:3]
        phi, g0, g1 = ax["modes"]["att" if use_att else "pv"](dt)
        ax["s"] = phi @ ax["s"] + g0 @ prev + g1 @ (w - prev)
        ax["w"] = w
        self.used_attitude |= use_att
        idx = ax["idx"]
        h = ax["s"][idx["h"]] if "h" in idx else 0.0
        self.harmonic[i] = h
        self.F_hat[i] = ax["s"][idx["F"]] + h
        self.F_dot[i] = ax["s"][idx["Fd"]] + (ax["s"][idx["hd"]] if "hd" in idx else 0.0)

    def predict(self, tau: float) -> np.ndarray:
        """F_hat extrapolated ``tau`` seconds ahead along its ramp (and harmonic)."""
        return self.F_hat + self.F_dot * tau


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
