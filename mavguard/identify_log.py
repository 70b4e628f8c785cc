"""``mavguard identify FILE``: the vehicle model fitted to a recorded nominal flight.

The flight (a tlog or an MCAP) goes through the daemon's own guard (``replay.run.
guard_pass``), so the setpoints are read exactly as the guard reads them (frames,
type_masks, the absent fields' meaning) and paired with the telemetry as the
estimator is: per sample, the position and velocity and the GCS's setpoint in force.
The model fitted is the one the guard runs (docs/theory.md sections 1, 15):

    u   = kp (p_sp - p) + kv (v_sp - v) + a_sp        (Eq. 5; a term only where the
                                                       setpoint's fields run that loop)
    a   = Lag(u),  Lag(s) = wn^2 / (s^2 + 2 zeta wn s + wn^2)   (per axis)

and, with ``structure="px4"``, PX4's velocity-loop integral (15.1) as further
regressors: ki times the integral of the velocity error (two regressors, the integrals
of the position and the velocity parts, plus a constant per segment for the
integrator's unknown start); the D term, -kd times the velocity's derivative
low-passed at ``d_lp_hz``, with the vehicle's kd when given (``fit_log``).

Lag is linear, so for a given (wn, zeta) the achieved acceleration is linear in the
gains: a = kp Lag(E_p) + kv Lag(E_v) + Lag(a_sp) (+ ...).  The fit is a variable
projection: a grid over (wn, zeta), then a local refinement, each point solving the
gains by linear least squares.  The measured acceleration is the central difference of
the telemetry's velocity.  The first ``settle`` seconds of every segment (a gap, a
restart) are left out of the residual, since the lag's state at a segment's start is
unknown.  The telemetry's noise comes from the second differences of the position and
the velocity, as the guard estimates it online (estimation/noise.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from .estimation.calllog import RESTART, CallLog
from .estimation.model import ControlTerms
from .estimation.noise import MEDIAN_ABS_NORMAL, second_differences
from .estimation.velloop import filtered_derivative

AXES = "xyz"
GRAVITY = 9.80665
# a command beyond this share of the tilt limit's acceleration counts as saturated: the
# tilt limit cuts the thrust vector's horizontal part, not the command, and a lag keeps
# the vehicle short of it before the limit is reached
SATURATED = 0.8
SAT_PASSES = 4
JUMP_P, JUMP_V, JUMP_A = 0.1, 0.1, 0.5  # [m], [m/s], [m/s^2] in one telemetry step
# the share of the measured acceleration's variance an axis's fit must explain for its
# gains to be written: half (below it, the flight did not excite the loops enough for
# the gains to mean anything; the printed figures say how much each explains)
MIN_EXPLAINED = 0.5
# a lag faster than this is not resolved by 50 Hz telemetry (a quarter of its sampling
# rate in rad/s: the lag's phase at the Nyquist frequency is then under 20 degrees)
NO_LAG_WN = 0.25 * 2.0 * math.pi * 50.0


@dataclass
class AxisFit:
    kp: float
    kv: float
    wn: float  # 0: no lag
    zeta: float
    rms: float  # residual RMS [m/s^2]
    explained: float  # 1 - SS_res / SS_tot of the measured acceleration
    n: int  # samples in the residual
    ki: Optional[float] = None
    kd: Optional[float] = None


@dataclass
class VehicleFit:
    sysid: int
    structure: str
    axes: dict = field(default_factory=dict)  # "x" -> AxisFit
    sigma_p: float = 0.0
    sigma_v: float = 0.0
    samples: int = 0
    seconds: float = 0.0
    saturated: int = 0  # samples left out: the command beyond the tilt limit, and after


class IdentifyError(ValueError):
    """The recording cannot give a model (no telemetry with setpoints, too short)."""


def _segments(log: CallLog, max_gap: float) -> list:
    """Index ranges of samples without a restart or a gap between them."""
    t = log.t
    cuts = set(int(b) for b, r in zip(log.ev_before, log.ev_ref) if r == RESTART)
    cuts |= set((np.nonzero(np.diff(t) > max_gap)[0] + 1).tolist())
    cuts |= set((np.nonzero(np.diff(t) <= 0)[0] + 1).tolist())
    edges = sorted(c for c in cuts if 0 < c < len(t))
    out, s = [], 0
    for c in edges + [len(t)]:
        if c - s >= 10:
            out.append((s, c))
        s = c
    return out


_LAG: dict = {}


def _lag(wn: float, zeta: float, T: np.ndarray, U: np.ndarray) -> np.ndarray:
    """Lag applied to the columns of U over the uniform times T, from rest, the input
    linear between samples: the exact sampled second-order system (first-order hold),
    as a digital filter."""
    if wn <= 0:
        return U.copy()
    from scipy.signal import cont2discrete, lfilter, ss2tf

    h = float(T[1] - T[0])
    key = (round(wn, 12), round(zeta, 12), round(h, 9))
    ba = _LAG.get(key)
    if ba is None:
        A = np.array([[0.0, 1.0], [-wn * wn, -2.0 * zeta * wn]])
        B = np.array([[0.0], [wn * wn]])
        sysd = cont2discrete((A, B, np.array([[1.0, 0.0]]), np.zeros((1, 1))), h, method="foh")
        b, a = ss2tf(*sysd[:4])
        ba = _LAG[key] = (np.asarray(b).ravel(), np.asarray(a).ravel())
        if len(_LAG) > 4096:
            _LAG.clear()
    return lfilter(ba[0], ba[1], U, axis=0)


def _uniform(T: np.ndarray, *cols: np.ndarray) -> tuple:
    """The segment resampled on a uniform grid at its median step (linear interpolation:
    telemetry steps jitter by a millisecond or so)."""
    h = float(np.median(np.diff(T)))
    Tu = T[0] + h * np.arange(int((T[-1] - T[0]) / h) + 1)
    out = []
    for c in cols:
        c2 = c.reshape(len(T), -1)
        out.append(np.stack([np.interp(Tu, T, c2[:, j]) for j in range(c2.shape[1])], axis=1).reshape(
            (len(Tu),) + c.shape[1:]))
    return (Tu, *out)


def _integral(T: np.ndarray, X: np.ndarray) -> np.ndarray:
    """The trapezoid's running integral of X's columns over T, from 0."""
    out = np.zeros_like(X)
    out[1:] = np.cumsum(0.5 * (X[1:] + X[:-1]) * np.diff(T)[:, None], axis=0)
    return out


def _axis_data(log: CallLog, segs: list, i: int, structure: str, d_lp_hz: float, settle: float,
               kd: float = 0.0):
    """Per segment: times, the regressors (columns: E_p, E_v, a_sp, then PX4's) and the
    measured acceleration on axis i."""
    unit = ControlTerms(np.ones(3), np.ones(3))
    rows = unit.rows(log.ref_p, log.ref_v, log.ref_a)
    out = []
    for s, e in segs:
        ref = log.ref[s:e]
        nkp, p_sp, kvm, v_sp, a_sp = (r[ref] for r in rows[:5])
        T, P, V = log.t[s:e], log.p[s:e], log.v[s:e]
        Ep = nkp[:, i] * (P[:, i] - p_sp[:, i])  # (p_sp - p) where the position loop runs
        Ev = -kvm[:, i] * (V[:, i] - v_sp[:, i])  # (v_sp - v) where the velocity loop runs
        cols = [Ep, Ev, a_sp[:, i]]
        if structure == "px4":
            on = kvm[:, i]
            cols += [_integral(T, (Ep * on)[:, None])[:, 0], _integral(T, (Ev * on)[:, None])[:, 0], on]
        if kd:
            # the D term with the vehicle's kd, a known part of the command: folded into
            # the feed-forward column, whose coefficient is 1 (``_solve``)
            cols[2] = cols[2] - kd * filtered_derivative(T, V[:, i:i + 1], d_lp_hz)[:, 0] * kvm[:, i]
        U = np.stack(cols, axis=1)
        # the measured acceleration: the velocity's central difference, at the interior samples
        a = np.full(e - s, np.nan)
        a[1:-1] = (V[2:, i] - V[:-2, i]) / (T[2:] - T[:-2])
        # a setpoint that jumps makes the command jump, which a central difference
        # across it smears: the samples next to a jump leave the residual.  A jump: the
        # fields change, or the setpoint moves in one step by more than its own
        # feed-forward explains by JUMP_P, JUMP_V or JUMP_A (a streamed trajectory moves
        # smoothly; a new goal does not)
        jump = np.zeros(e - s, bool)
        dT = np.diff(T)[:, None]
        fields = (np.isnan(log.ref_p[ref, 0]) * 4 + np.isnan(log.ref_v[ref, 0]) * 2 + np.isnan(log.ref_a[ref, 0]))
        big = ((np.abs(np.diff(p_sp, axis=0) - v_sp[:-1] * dT) > JUMP_P).any(axis=1)
               | (np.abs(np.diff(v_sp, axis=0) - a_sp[:-1] * dT) > JUMP_V).any(axis=1)
               | (np.abs(np.diff(a_sp, axis=0)) > JUMP_A).any(axis=1) | (np.diff(fields) != 0))
        ch = np.nonzero(big)[0]
        for d in (-1, 0, 1, 2):
            jump[np.clip(ch + d, 0, e - s - 1)] = True
        T1, U1, a1, j1 = _uniform(T[1:-1], U[1:-1], a[1:-1], jump[1:-1].astype(float))
        keep = (T1 - T1[0] >= settle) & (j1 == 0)
        out.append((T1, U1, a1, keep))
    return out


def _solve(data, wn: float, zeta: float, structure: str):
    """The gains for one (wn, zeta): linear least squares over every segment."""
    Xs, ys = [], []
    for T, U, a, keep in data:
        Y = _lag(wn, zeta, T, U)
        Xs.append(Y[keep])
        ys.append(a[keep])
    X = np.concatenate(Xs)
    y = np.concatenate(ys)
    if y.shape[0] < 4 * X.shape[1]:
        raise IdentifyError(f"too few samples to fit ({y.shape[0]} left after the settling and the saturation)")
    # a_sp's coefficient is 1 (Eq. 5): move it to the left side
    y = y - X[:, 2]
    A = np.delete(X, 2, axis=1)
    if structure == "px4":
        # the per-segment constant: split the 'on' column (index 4 after the deletion) by segment
        sizes = [int(k.sum()) for _, _, _, k in data]
        const = A[:, 4].copy()
        blocks = np.zeros((A.shape[0], len(sizes)))
        r = 0
        for j, n in enumerate(sizes):
            blocks[r:r + n, j] = const[r:r + n]
            r += n
        A = np.concatenate([np.delete(A, 4, axis=1), blocks], axis=1)
    coef, *_ = np.linalg.lstsq(A, y, rcond=None)
    res = y - A @ coef
    tot = (y + X[:, 2]) - np.mean(y + X[:, 2])
    return coef, float(np.sqrt(np.mean(res * res))), float(1.0 - (res @ res) / max(tot @ tot, 1e-300)), len(y)


def fit_axis(data, structure: str, allow_no_lag: bool) -> AxisFit:
    from scipy.optimize import minimize

    best = None
    for wn in np.geomspace(2.0, 40.0, 14):
        for zeta in (0.4, 0.55, 0.7, 0.85, 1.0, 1.2):
            r = _solve(data, wn, zeta, structure)
            if best is None or r[1] < best[0]:
                best = (r[1], wn, zeta)
    f = lambda q: _solve(data, math.exp(q[0]), min(max(q[1], 0.05), 3.0), structure)[1]  # noqa: E731
    opt = minimize(f, [math.log(best[1]), best[2]], method="Nelder-Mead",
                   options={"xatol": 1e-3, "fatol": 1e-6, "maxiter": 200})
    wn, zeta = math.exp(opt.x[0]), min(max(opt.x[1], 0.05), 3.0)
    coef, rms, expl, n = _solve(data, wn, zeta, structure)
    if allow_no_lag and wn > NO_LAG_WN:
        rms = math.inf  # faster than the telemetry resolves: no lag
        c0, rms0, expl0, n0 = _solve(data, 0.0, 0.0, structure)
        if rms0 <= rms * 1.001:
            wn, zeta, coef, rms, expl, n = 0.0, 0.7, c0, rms0, expl0, n0
    out = AxisFit(float(coef[0]), float(coef[1]), float(wn), float(zeta), rms, expl, n)
    if structure == "px4":
        out.ki = float(coef[3])  # the velocity part's integral
    return out


def _command(U: np.ndarray, f: AxisFit) -> np.ndarray:
    """Eq. 5's command on one axis from its regressors and the fitted gains."""
    return f.kp * U[:, 0] + f.kv * U[:, 1] + U[:, 2]


def _dilate(T: np.ndarray, mask: np.ndarray, seconds: float) -> np.ndarray:
    """``mask`` and the ``seconds`` after each of its samples."""
    out = mask.copy()
    idx = np.nonzero(mask)[0]
    if idx.size:
        ends = np.searchsorted(T, T[idx] + seconds, side="right")
        d = np.zeros(len(T) + 1, int)
        np.add.at(d, idx, 1)
        np.add.at(d, ends, -1)
        out = np.cumsum(d)[:-1] > 0
    return out


def fit_log(log: CallLog, structure: str = "paper", sysid: int = 1, d_lp_hz: float = 5.0, settle: float = 0.5,
            max_gap: float = 0.2, max_tilt: float = math.radians(45.0), kd=None) -> Optional[VehicleFit]:
    """The model fitted to one vehicle's engine calls (None: too little to fit).  ``kd``:
    the velocity loop's D gains per axis when known (PX4 MPC_*_VEL_D_ACC): the D term
    is then part of the command.  It is not fitted: its regressor is the velocity's own
    filtered derivative, the measured acceleration itself a few ms earlier, so a fit
    trades it against the lag and the gains (measured: kd -0.8, zeta 0.13 on the PX4
    mock); left out, the gains absorb it (kv by about 1 / (1 + kd))."""
    kd3 = [0.0, 0.0, 0.0] if kd is None else [float(k) for k in kd]
    segs = _segments(log, max_gap) if len(log) >= 50 else []
    if not segs:
        return None
    vf = VehicleFit(sysid, structure, samples=int(sum(e - s for s, e in segs)),
                    seconds=float(sum(log.t[e - 1] - log.t[s] for s, e in segs)))
    data = [_axis_data(log, segs, i, structure, d_lp_hz, settle, kd3[i]) for i in range(3)]
    for i, ax in enumerate(AXES):
        vf.axes[ax] = fit_axis(data[i], structure, allow_no_lag=True)
        vf.axes[ax].kd = kd3[i] if kd is not None else None
    # where the vehicle could not follow the command (its tilt limit), the model does not
    # hold: those samples, and the lag's settling after them, leave the fit, which is
    # made again on the rest; the command is the fitted model's, so this repeats until
    # no more samples leave (at most SAT_PASSES times)
    for _ in range(SAT_PASSES):
        masks = []
        for j in range(len(segs)):
            T = data[0][j][0]
            u = [_command(data[i][j][1], vf.axes[AXES[i]]) for i in range(3)]
            lim = (GRAVITY - u[2]) * math.tan(max_tilt)
            masks.append(_dilate(T, np.hypot(u[0], u[1]) > SATURATED * lim, settle))
        kept = sum(int(d[3].sum()) for d in data[0])
        left = sum(int((d[3] & m).sum()) for d, m in zip(data[0], masks))
        if not left or kept - left < kept // 2:
            break  # nothing more, or a fit too poor to say what saturated (it would take most)
        for j, sat in enumerate(masks):
            for i in range(3):
                Tj, U, a, keep = data[i][j]
                data[i][j] = (Tj, U, a, keep & ~sat)
        vf.saturated += left
        for i, ax in enumerate(AXES):
            vf.axes[ax] = fit_axis(data[i], structure, allow_no_lag=True)
            vf.axes[ax].kd = kd3[i] if kd is not None else None
    dp, dv = [], []
    for s, e in segs:
        d = second_differences(log.t[s:e], np.hstack([log.p[s:e], log.v[s:e]]))
        dp.append(np.abs(d[:, :3]).ravel())
        dv.append(np.abs(d[:, 3:]).ravel())
    vf.sigma_p = float(np.median(np.concatenate(dp)) / MEDIAN_ABS_NORMAL)
    vf.sigma_v = float(np.median(np.concatenate(dv)) / MEDIAN_ABS_NORMAL)
    return vf


def identify_file(path: str, structure: Optional[str] = None, **kw) -> list:
    """The model of each vehicle in the recording (a list of VehicleFit): the file through
    the daemon's guard, each vehicle's calls through ``fit_log``.  ``structure`` None: the
    vehicle's autopilot's ("px4" for a PX4, else Eq. 5)."""
    from .replay.run import guard_pass

    _, calls, _ = guard_pass(path)
    fits = []
    for sysid, vc in sorted(calls.items()):
        st = structure or ("px4" if vc.autopilot == "px4" else "paper")
        try:
            vf = fit_log(vc.log, st, sysid, **kw)
        except IdentifyError:
            vf = None
        if vf is not None:
            fits.append(vf)
    if not fits:
        raise IdentifyError(f"{path}: no vehicle with at least 50 telemetry samples under a setpoint "
                            "(the fit needs a nominal flight with the GCS's setpoints in the recording)")
    return fits


def config_text(fit: VehicleFit) -> str:
    """A guard configuration with the fitted model (keys the proxy and replay accept)."""
    ax = [fit.axes[a] for a in AXES]
    r = lambda xs, n=4: "[" + ", ".join(f"{x:.{n}g}" for x in xs) + "]"  # noqa: E731
    lines = [f"# mavguard identify: sysid {fit.sysid}, {fit.seconds:.0f} s of flight, {fit.samples} samples",
             "# (fit residual RMS per axis: " + ", ".join(f"{a.rms:.3f}" for a in ax) + " m/s^2; explained: "
             + ", ".join(f"{100 * a.explained:.1f} %" for a in ax) + ")",
             "[vehicle]",
             f'structure = "{fit.structure}"']
    bad = unfit(fit)
    if bad:
        lines.append(f"# not written, left to the vehicle's parameters: {bad}")
    else:
        lines += [f"kp = {r([a.kp for a in ax])}", f"kv = {r([a.kv for a in ax])}"]
        if fit.structure == "px4":
            lines += [f"ki = {r([max(a.ki, 0.0) for a in ax])}"]
            if ax[0].kd is not None:
                lines += [f"kd = {r([a.kd for a in ax])}"]
        lines += [f"lag_wn = {r([a.wn for a in ax])}", f"lag_zeta = {r([a.zeta for a in ax], 3)}"]
    lines += ["", "[telemetry]", f"sigma_p = {fit.sigma_p:.4g}", f"sigma_v = {fit.sigma_v:.4g}", ""]
    return "\n".join(lines)


def unfit(fit: VehicleFit) -> str:
    """Why the gains cannot be used ("" when they can): a gain that is not positive, or
    an axis whose model explains less than MIN_EXPLAINED of the measured acceleration (a
    flight that does not excite the loops: a steady circle, a hover)."""
    why = []
    for name, a in fit.axes.items():
        if not (a.kp > 0 and a.kv > 0):
            why.append(f"{name}: kp {a.kp:.3g}, kv {a.kv:.3g} not positive")
        elif a.explained < MIN_EXPLAINED:
            why.append(f"{name}: the model explains {100 * a.explained:.0f} % of the acceleration")
    return "; ".join(why)
