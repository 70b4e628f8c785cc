"""The autopilot's velocity loop beyond Eq. 5: PX4's integral and derivative terms and
its velocity limits (docs/theory.md, section 15).

PX4's position controller (PositionControl.cpp, ``_positionControl`` and
``_velocityControl``) is a cascade

    v_sp = sat(v_ff + P_pos (p_sp - p))                       (limits MPC_XY_VEL_MAX, MPC_Z_VEL_MAX_UP/_DN)
    a_sp = a_ff + P_vel (v_sp - v) + I - D v'_f,  I' = I_vel (v_sp - v)

with v'_f the velocity's derivative low-passed at MPC_VELD_LP.  Without the limits,
the I and the D terms it is Eq. 5 with kp = P_pos P_vel and kv = P_vel, so the guard
writes the command as

    u = Eq. 5 (x, ref) + c_lim (x, ref) + c,    c = I - kd v'_f               (15.1)

where c_lim = kv (sat(v_sp) - v_sp) is nonzero only while a limit cuts and c, the
loop's own state, is the same for every setpoint evaluated at one sample (the
vehicle's integrator integrates what the vehicle was sent, the setpoint in force).
Both I and v'_f are functions of the telemetry and of the setpoints in force only,
so they are known inputs to the linear chain: the chain stays the one of Eq. 5 with
the command it is fed corrected by (15.1).

Discretised exactly for the telemetry's piecewise-linear velocity between samples
(step h, filter time constant tau_d = 1 / (2 pi MPC_VELD_LP)):

    v'_f,k = a v'_f,k-1 + (1 - a) (v_k - v_k-1) / h,   a = exp(-h / tau_d)     (15.2)
    I_k    = I_k-1 + ki h (e_k-1 + e_k) / 2,           e = v_sp - v            (15.3)

(the trapezoid is exact for e linear over the step).  Where the setpoint runs no
velocity loop on an axis (an acceleration alone: PX4's velocity error is NaN there,
``_addIfNotNanVector`` leaves a_ff alone and the integrator holds), c is 0 on that
axis and I holds; with neither a horizontal position nor a horizontal velocity,
PX4 resets the horizontal integrator (MulticopterPositionControl::Run,
``resetIntegralXY``), and so does the loop here.

PX4 also bounds |I_z| <= g and runs anti-windup where the thrust saturates; both
happen where the vehicle cannot produce the demand (``anti_windup``).  The loop is
evaluated by ``Engine.step`` only, one sample at a time: the batch path (batch.py)
steps every sample of an engine with a loop.

The structures "paper" and "ardupilot" (whose velocity loop runs on a shaped target,
not modelled yet) have no loop: ``VelocityLoop.of`` returns None and the engine
evaluates Eq. 5 alone, bit for bit as before.
"""

from __future__ import annotations

import math
from typing import Optional

import numpy as np

GRAVITY = 9.80665  # PX4's CONSTANTS_ONE_G: the bound on |I_z|


class VelocityLoop:
    """The loop's state (I, v'_f and the last sample's v and e) and its equations."""

    def __init__(self, model, d_lp_hz: float):
        self.kpp = np.asarray(model.kp, float) / np.asarray(model.kv, float)  # P_pos
        self.kv = np.asarray(model.kv, float)
        self.ki = np.asarray(model.ki, float)
        self.kd = np.asarray(model.kd, float)
        vm = np.asarray(model.vel_max, float)
        self.vel_xy, self.vel_up, self.vel_dn = float(vm[0]), float(vm[1]), float(vm[2])
        self.tau_d = 1.0 / (2.0 * math.pi * d_lp_hz) if d_lp_hz > 0 else 0.0
        self._alpha: dict = {}
        self.reset()

    @classmethod
    def of(cls, model, d_lp_hz: float = 5.0) -> Optional["VelocityLoop"]:
        """The loop of ``model`` (a VehicleModel), or None where (15.1) is Eq. 5."""
        if model.structure != "px4":
            return None
        if not (np.any(np.asarray(model.ki) > 0) or np.any(np.asarray(model.kd) > 0)
                or np.any(np.isfinite(model.vel_max))):
            return None
        return cls(model, d_lp_hz)

    def reset(self) -> None:
        self.I = np.zeros(3)
        self.vd = np.zeros(3)
        self.c = np.zeros(3)
        self._v: Optional[np.ndarray] = None
        self._x: Optional[np.ndarray] = None
        self._e: Optional[np.ndarray] = None
        self._frac, self._arrived = 1.0, False
        self._darw = np.zeros(3)  # the anti-windup's correction of the error at the last sample
        self.terms_last = None
        self.on_last = np.ones(3)

    def alpha(self, h: float) -> float:
        """a = exp(-h / tau_d) of (15.2)."""
        a = self._alpha.get(h)
        if a is None:
            a = math.exp(-h / self.tau_d) if self.tau_d > 0 else 0.0
            if len(self._alpha) > 64:
                self._alpha.clear()
            self._alpha[h] = a
        return a

    def noise_gain(self, h: float) -> np.ndarray:
        """kd g_d per axis: what telemetry noise of std s on the velocity puts into the
        command through the D term, kd g_d s in std, with g_d = (1 - a)/h sqrt(2/(1 + a))
        the std of (15.2)'s output for white noise of unit std (section 15, "Noise")."""
        a = self.alpha(h)
        return self.kd * ((1.0 - a) / h * math.sqrt(2.0 / (1.0 + a)))

    # -- the velocity setpoint and its limits --------------------------------------
    def v_sp(self, x: np.ndarray, terms: tuple) -> np.ndarray:
        """v_sp before the limits: v_ff + P_pos (p_sp - p) on the axes with a position
        (Eq. 5's terms: -kp or 0, p_sp, kv or 0, v_sp, ...); one sample or rows."""
        nkp, p_sp, _, v_ff = terms[:4]
        return v_ff + (nkp / self.kv) * (x[..., :3] - p_sp)

    def on(self, terms: tuple) -> np.ndarray:
        """The axes whose velocity loop runs for this setpoint (1.0 / 0.0)."""
        return (terms[2] != 0).astype(float)

    def limit(self, x: np.ndarray, terms: tuple) -> Optional[np.ndarray]:
        """c_lim of (15.1) for one sample, None where no limit cuts: kv (sat(v_sp) - v_sp)
        with PX4's limits, the horizontal one by ControlMath::constrainXY (the position
        part first, then as much of the feed-forward as fits)."""
        vs = self.v_sp(x, terms)
        nkp, _, kvm, v_ff = terms[:4]
        v0x, v0y = float(vs[0] - v_ff[0]), float(vs[1] - v_ff[1])  # the position part
        sx, sy, sz = float(vs[0]), float(vs[1]), float(vs[2])
        out_x, out_y, out_z = sx, sy, min(max(sz, -self.vel_up), self.vel_dn)
        if kvm[0] != 0 and math.hypot(sx, sy) > self.vel_xy:
            out_x, out_y = constrain_xy(v0x, v0y, sx - v0x, sy - v0y, self.vel_xy)
        if kvm[2] == 0:
            out_z = sz
        if out_x == sx and out_y == sy and out_z == sz:
            return None
        return self.kv * np.array((out_x - sx, out_y - sy, out_z - sz))

    def executed(self, a: np.ndarray) -> np.ndarray:
        """The acceleration the thrust vector PX4 makes of the demand ``a`` produces (before
        its limits): PositionControl::_accelerationControl tilts the body to (-a_x, -a_y, g)
        (MPC_ACC_DECOUPLE, the default: the tilt does not follow the vertical demand) and
        scales the collective thrust to the vertical demand, so the horizontal acceleration
        produced is a_h (g - a_z) / g                                            (15.4)
        (``demand`` keeps ``a`` for ``anti_windup``)."""
        k = (GRAVITY - a[2]) / GRAVITY
        self.demand = a
        return np.array((a[0] * k, a[1] * k, a[2]))

    # -- the loop's state ----------------------------------------------------------
    def error(self, x: np.ndarray, terms: tuple) -> np.ndarray:
        """e = v_sp - v on the axes whose loop runs, else 0 (the limits applied where they
        cut: one sample)."""
        e = self.v_sp(x, terms) - x[..., 3:]
        lim = self.limit(x, terms)
        if lim is not None:
            e = e + lim / self.kv
        return e * self.on(terms)

    def start(self, x: np.ndarray, terms: tuple) -> np.ndarray:
        """The first sample, or the first after the engine restarted (a gap, a pause):
        v'_f = 0, and I as it was.  The vehicle's integrator does not restart with the
        guard's estimator: it holds what it integrated, and starting it again from 0
        would read that as a steady attack."""
        I = self.I
        self.reset()
        self.I = I
        self._v = x[3:].copy()
        self._x, self._frac, self._darw, self._arrived = x.copy(), 1.0, np.zeros(3), False
        self.terms_last = terms
        self._e = self.error(x, terms)
        on = self.on_last = self.on(terms)
        if on[0] == 0 and on[1] == 0:
            self.I[0] = self.I[1] = 0.0  # resetIntegralXY
        self.c = self.I * on
        return self.c

    def integrator_from_report(self, vel_sp, acc_sp, a_ff, v, vd) -> np.ndarray:
        """The vehicle's integrator from its own report of one controller run (docs/theory.md
        15.7): PX4's POSITION_TARGET_LOCAL_NED carries the run's velocity setpoint (after
        ``_positionControl`` and its limits) and acceleration setpoint (after
        ``_velocityControl``, I taken before that run's update), so
        I = a_sp - a_ff - kv (v_sp - v) + kd v'_f with the state of that run; NaN on an axis
        whose report has no velocity or acceleration setpoint (no velocity loop there)."""
        vel_sp, acc_sp = np.asarray(vel_sp, float), np.asarray(acc_sp, float)
        return acc_sp - np.asarray(a_ff, float) - self.kv * (vel_sp - np.asarray(v, float)) + self.kd * np.asarray(vd, float)

    def tracked(self, trk, t: float, p, v, max_gap: float):
        """(t, x, v'_f) after a paused sample (``Engine.track``): the state and (15.2) on it,
        from ``trk``, the last one (None, or older than ``max_gap``: v'_f starts at 0)."""
        x = np.array([p[0], p[1], p[2], v[0], v[1], v[2]], dtype=float)
        if not math.isfinite(x[0] + x[1] + x[2] + x[3] + x[4] + x[5]):
            return trk
        if trk is None or not 0.0 < t - trk[0] <= max_gap:
            return (t, x, np.zeros(3))
        h = t - trk[0]
        return (t, x, filtered_derivative_step(trk[2], self.alpha(h), trk[1][3:], x[3:], h))

    def from_report(self, trk, t_e: float, vel_sp, acc_sp, a_ff, t: float, p, v, max_gap: float) -> tuple:
        """The loop's state at the vehicle's report of its run at ``t_e`` (``Engine.resync``):
        (I by (15.7), the state there, v'_f there, the time taken for it, v'_f at ``t``).  The
        state and v'_f are interpolated between ``trk`` (``tracked``) and the sample (``t``,
        ``p``, ``v``), a report older than ``trk`` taken at ``trk``; I keeps its held value on
        an axis the report has no velocity loop on, and its horizontal part is 0 where the
        report has no horizontal velocity (``resetIntegralXY``); |I_z| <= g."""
        x = np.array([p[0], p[1], p[2], v[0], v[1], v[2]], dtype=float)
        vel_sp, acc_sp = np.asarray(vel_sp, dtype=float), np.asarray(acc_sp, dtype=float)
        if trk is not None and 0.0 < t - trk[0] <= max_gap and t_e < t:
            t0, x0, vd0 = trk
            h = t - t0
            vd = filtered_derivative_step(vd0, self.alpha(h), x0[3:], x[3:], h)
            s = min(max((t_e - t0) / h, 0.0), 1.0)
            x_e, vd_e, t_s = x0 + s * (x - x0), vd0 + s * (vd - vd0), max(t_e, t0)
        else:
            x_e, vd_e, t_s = x, np.zeros(3), t
            vd = vd_e
        I_e = self.integrator_from_report(vel_sp, acc_sp, a_ff, x_e[3:], vd_e)
        I = self.I.copy()
        ok = np.isfinite(I_e)
        I[ok] = I_e[ok]
        if not (math.isfinite(vel_sp[0]) and math.isfinite(vel_sp[1])):
            I[0] = I[1] = 0.0  # no horizontal velocity loop: resetIntegralXY
        I[2] = min(max(I[2], -GRAVITY), GRAVITY)
        return I, x_e, vd_e, t_s, vd

    def step(self, h: float, x: np.ndarray, terms: tuple, changes=()) -> np.ndarray:
        """Advance (15.2), (15.3) over a step of ``h`` to sample ``x`` with the setpoint in
        force ``terms``; returns c of (15.1) at the sample.

        ``changes``: the setpoints that reached the vehicle during the step, as (s, terms)
        with s in (0, 1) the fraction of the step at which each arrived, in order; then
        ``terms`` is the one in force over the first part (since the last sample) and the
        last change's over the rest.  The vehicle's integrator integrates each setpoint's
        error from when it arrived (15.3a): the trapezoid is taken per part, on the state
        interpolated linearly between the samples."""
        a = self.alpha(h)
        v = x[3:]
        # v'_f,k = a v'_f,k-1 + (1 - a) (v_k - v_k-1) / h   (15.2)
        self.vd = filtered_derivative_step(self.vd, a, self._v, v, h)
        I = self.I
        if changes:
            x0, s0, e0, T = self._x, 0.0, self._e, terms
            for s1, T1 in changes:
                xs = x0 + s1 * (x - x0)
                on = self.on(T)
                I = I + self.ki * (0.5 * h * (s1 - s0)) * (e0 + self.error(xs, T) + self._darw) * on
                if on[0] == 0 and on[1] == 0:
                    I[0] = I[1] = 0.0  # resetIntegralXY
                s0, T = s1, T1
                # the new setpoint's error from its arrival, with the anti-windup's last
                # correction (PX4 corrects at every cycle; the deficit is taken as continuous)
                e0 = self.error(xs, T) + self._darw
            terms, frac, e_start = T, 1.0 - s0, e0
        else:
            frac, e_start = 1.0, self._e
        e = self.error(x, terms)
        on = self.on(terms)
        # I_k = I_k-1 + ki h (e_k-1 + e_k) / 2   (15.3), held where the loop does not run
        I = I + self.ki * (0.5 * h * frac) * (e_start + e) * on
        if on[0] == 0 and on[1] == 0:
            I[0] = I[1] = 0.0  # resetIntegralXY
        I[2] = min(max(I[2], -GRAVITY), GRAVITY)
        self.I, self._v, self._e, self.on_last = I, v.copy(), e, on
        self._x, self._frac, self._arrived = x.copy(), frac, bool(changes)
        self.terms_last = terms  # the setpoint in force at the vehicle at the sample
        self.c = (I - self.kd * self.vd) * on
        return self.c

    def anti_windup(self, h: float, produced: np.ndarray, s_z: float) -> None:
        """PX4's anti-windup on the integration of the step just made, for the command in
        force: the demand (``executed``'s last input) and the acceleration the vehicle
        produces of it (``produced``: (15.4), less what the envelope clips, its thrust
        saturation included).  Horizontally the tracking anti-windup
        e_xy -= (2 / kv) (a_sp,xy - a_prod,xy) where the produced acceleration falls short
        (|a_sp,xy| > |a_prod,xy|, ``acc_limited_xy``); vertically the error is dropped where
        it would drive the thrust further into its limit, which PX4 tests on the thrust
        _accelerationControl made, before the horizontal margin takes its share
        (PositionControl::_velocityControl: thr_z >= -MPC_THR_MIN or <= -MPC_THR_MAX, i.e.
        the demand beyond the vertical clamp [az_min, az_max]; ``s_z``: the demand less
        its clamp).  Taken from the next step on: the command of this sample used I before
        the correction, as PX4's does."""
        if h <= 0:
            return
        d = self.demand
        e = self._e.copy()
        if d[0] * d[0] + d[1] * d[1] > produced[0] * produced[0] + produced[1] * produced[1]:
            e[:2] = e[:2] - (2.0 / self.kv[:2]) * (d[:2] - produced[:2])
        if (s_z > 0.0 and e[2] >= 0.0) or (s_z < 0.0 and e[2] <= 0.0):
            e[2] = 0.0
        d_new = e - self._e
        # the step's half of (15.3) taken with the corrected error (of its last part, 15.3a);
        # where that part began with a setpoint's arrival, its start too takes this
        # correction instead of the last one (the new demand's deficit holds from then on)
        w = self.ki * (0.5 * h * self._frac) * self.on_last
        dI = w * d_new + (w * (d_new - self._darw) if self._arrived else 0.0)
        self._darw, self._e = d_new, e
        if not np.any(dI):
            return
        self.I = self.I + dI
        self.I[2] = min(max(self.I[2], -GRAVITY), GRAVITY)
        self.c = (self.I - self.kd * self.vd) * self.on_last


def filtered_derivative_step(y, a: float, v_prev, v, h: float):
    """(15.2): v'_f,k = a v'_f,k-1 + (1 - a) (v_k - v_k-1) / h, a = exp(-h / tau_d)."""
    return a * y + (1.0 - a) * (v - v_prev) / h


def filtered_derivative(T: np.ndarray, V: np.ndarray, d_lp_hz: float) -> np.ndarray:
    """(15.2) over rows of samples (T: m, V: m x k) from rest: the velocity's derivative
    low-passed at ``d_lp_hz`` at each sample (0 at the first)."""
    tau = 1.0 / (2.0 * math.pi * d_lp_hz) if d_lp_hz > 0 else 0.0
    out = np.zeros_like(V)
    y = out[0]
    for k in range(1, V.shape[0]):
        h = T[k] - T[k - 1]
        y = out[k] = filtered_derivative_step(y, math.exp(-h / tau) if tau > 0 else 0.0, V[k - 1], V[k], h)
    return out


def constrain_xy(v0x: float, v0y: float, v1x: float, v1y: float, vmax: float) -> tuple:
    """ControlMath::constrainXY (PX4 src/lib/controllib... ControlMath.cpp): |v0 + v1| <=
    vmax with v0 (the position part) prioritised, then as much of v1 as fits."""
    sx, sy = v0x + v1x, v0y + v1y
    if math.hypot(sx, sy) <= vmax:
        return sx, sy
    n0 = math.hypot(v0x, v0y)
    if n0 >= vmax:
        return v0x / n0 * vmax, v0y / n0 * vmax
    if math.hypot(v1x - v0x, v1y - v0y) < 0.001:
        return (v0x / n0 * vmax, v0y / n0 * vmax) if n0 > 0 else (0.0, 0.0)
    n1 = math.hypot(v1x, v1y)
    if n0 < 0.001:
        return v1x / n1 * vmax, v1y / n1 * vmax
    ux, uy = v1x / n1, v1y / n1
    m = ux * v0x + uy * v0y
    c = v0x * v0x + v0y * v0y - vmax * vmax
    s = -m + math.sqrt(m * m - c)
    return v0x + ux * s, v0y + uy * s
