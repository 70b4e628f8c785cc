"""ArduCopter GUIDED's kinematic target (AC_PosControl's shaping), as the guard expects it
(docs/theory.md, section 16).

ArduCopter does not run its position and velocity loops on the setpoint it was sent.
ModeGuided hands the setpoint to AC_PosControl's ``input_*`` functions, which move a
kinematic target (pos_target, vel_desired, accel_desired) toward it along a path limited
in speed (WPNAV_SPEED, _UP, _DN), acceleration (WPNAV_ACCEL, WPNAV_ACCEL_Z) and jerk
(PSC_JERK_XY, PSC_JERK_Z): libraries/AP_Math/control.cpp ``shape_pos_vel_accel(_xy)``,
``shape_vel_accel(_xy)``, ``shape_accel(_xy)``, ``update_pos_vel_accel(_xy)`` (the
Copter-4.5 forms).  ``update_xy_controller`` / ``update_z_controller`` then run

    v_t = sqrt_controller(p_t - p, P_pos, a_corr) + v_desired
    a   = P_vel (v_t - v) + I + D + accel_desired

on that target.  The target depends on the setpoints in force and the limits only (and
on its initial state: ``init_xy_controller`` / ``init_z_controller`` set it to the
vehicle's position and velocity at the sub-mode's start), so it is a known input, like
PX4's velocity loop in velloop.py: the command is Eq. 5 on it (kp = P_pos P_vel,
kv = P_vel), plus the sqrt controller's departure from the linear P beyond its linear
range (``correction``), plus the velocity PID's integrator (``c``).

Not used by the engine yet (docs/theory.md section 16): wired into ``Engine.step`` it
matches the vehicle's command, but the legit suite on the mock's ArduCopter then raises
more false flags with the shipped configuration, not fewer, because the response lag
from the command to the achieved acceleration (the attitude loop, and vertically the
ACCZ PI loop and the 2 Hz throttle filter) is not the configured one, and Eq. 5's large
transient on the raw setpoint had been covering that through section 13's allowance.

Frames: the model's NED, SI units.  ArduPilot's z is up; here the vertical state is kept
as "up" (-z_ned) so that the code reads as AC_PosControl's (vel_min is the descent
limit, the downward acceleration is capped at 7.5 m/s^2).  What is not modelled: the
limit vector (the target stops moving along an axis whose output saturates, which
depends on the vehicle's controller), the velocity PID's D term, its error and D
filters and IMAX, terrain offsets and EKF resets.
"""

from __future__ import annotations

import math
from typing import Optional

import numpy as np

from .model import Reference

ACCEL_Z_DOWN_MAX = 7.5  # AC_PosControl.cpp input_*_z: -constrain_float(accel_max_z_cmss, 0, 750) [m/s^2]
OVERSPEED_GAIN_Z = 2.0  # AC_PosControl.h POSCONTROL_OVERSPEED_GAIN_Z (calculate_overspeed_gain)
CORNER_ACCEL_RATIO = 1.0 / math.sqrt(2.0)  # control.cpp CORNER_ACCELERATION_RATIO (shape_vel_accel_xy)
RATE_HZ = 400.0  # ArduCopter's main loop (the position controller's rate): the shaping's step


# -- control.cpp, scalar forms ------------------------------------------------------------------
def _clamp(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x


def sqrt_controller(error: float, p: float, d_max: float, dt: float) -> float:
    """control.cpp ``sqrt_controller``: p e within |e| <= d_max / p^2, sqrt(2 d_max (|e| -
    d_max / (2 p^2))) beyond, never more than |e| / dt."""
    if d_max <= 0.0:
        rate = error * p
    elif p == 0.0:
        rate = math.copysign(math.sqrt(2.0 * d_max * abs(error)), error) if error != 0.0 else 0.0
    else:
        lin = d_max / (p * p)
        if error > lin:
            rate = math.sqrt(2.0 * d_max * (error - 0.5 * lin))
        elif error < -lin:
            rate = -math.sqrt(2.0 * d_max * (-error - 0.5 * lin))
        else:
            rate = error * p
    if dt > 0.0:
        m = abs(error) / dt
        return _clamp(rate, -m, m)
    return rate


def sqrt_controller_xy(ex: float, ey: float, p: float, d_max: float, dt: float) -> tuple:
    """control.cpp ``sqrt_controller`` (Vector2f): the scalar one on the error's length."""
    n = math.hypot(ex, ey)
    if not n > 0.0:
        return 0.0, 0.0
    k = sqrt_controller(n, p, d_max, dt) / n
    return ex * k, ey * k


def inv_sqrt_controller(out: float, p: float, d_max: float) -> float:
    """control.cpp ``inv_sqrt_controller``: the error for which the sqrt controller gives ``out``."""
    if d_max > 0.0 and p == 0.0:
        return out * out / (2.0 * d_max)
    if d_max <= 0.0:
        return out / p if p != 0.0 else 0.0
    if abs(out) < d_max / p:
        return out / p
    stop = 0.5 * d_max / (p * p) + out * out / (2.0 * d_max)
    return stop if out > 0.0 else -stop


def _limit(x: float, y: float, m: float) -> tuple:
    """Vector2f::limit_length."""
    n = math.hypot(x, y)
    if m > 0.0 and n > m:
        return x * m / n, y * m / n
    return x, y


def shape_accel(a_in: float, a: float, j_max: float, dt: float) -> float:
    """control.cpp ``shape_accel``: a moves toward a_in by at most j_max dt."""
    return a + _clamp(a_in - a, -j_max * dt, j_max * dt)


def shape_accel_xy(ax_in, ay_in, ax, ay, j_max, dt) -> tuple:
    """control.cpp ``shape_accel_xy``."""
    dx, dy = _limit(ax_in - ax, ay_in - ay, j_max * dt)
    return ax + dx, ay + dy


def shape_vel_accel(v_in, a_in, v, a, a_min, a_max, j_max, dt) -> float:
    """control.cpp ``shape_vel_accel`` (limit_total_accel false, as GUIDED calls it)."""
    e = v_in - v
    kpa = j_max / a_max if e > 0.0 else j_max / (-a_min)
    at = _clamp(sqrt_controller(e, kpa, j_max, dt), a_min, a_max) + a_in
    return shape_accel(at, a, j_max, dt)


def shape_vel_accel_xy(vx_in, vy_in, ax_in, ay_in, vx, vy, ax, ay, a_max, j_max, dt) -> tuple:
    """control.cpp ``shape_vel_accel_xy`` (limit_total_accel false): the correction limited to
    a_max, with 1/sqrt(2) of it kept for the part across the input velocity."""
    tx, ty = sqrt_controller_xy(vx_in - vx, vy_in - vy, j_max / a_max, j_max, dt)
    n = math.hypot(vx_in, vy_in)
    if n == 0.0:
        tx, ty = _limit(tx, ty, a_max)
    else:
        ux, uy = vx_in / n, vy_in / n
        ad = ux * tx + uy * ty
        cx, cy = tx - ux * ad, ty - uy * ad
        if ad * ad <= cx * cx + cy * cy:
            tx, ty = _limit(tx, ty, a_max)
        else:
            cx, cy = _limit(cx, cy, CORNER_ACCEL_RATIO * a_max)
            am = math.sqrt(max(0.0, a_max * a_max - (cx * cx + cy * cy)))
            ad = _clamp(ad, -am, am)
            tx, ty = cx + ux * ad, cy + uy * ad
    return shape_accel_xy(tx + ax_in, ty + ay_in, ax, ay, j_max, dt)


def shape_pos_vel_accel(p_in, v_in, a_in, p, v, a, v_min, v_max, a_min, a_max, j_max, dt) -> float:
    """control.cpp ``shape_pos_vel_accel`` (limit_total false): the velocity correction is a
    sqrt controller with gain j / (2 a) and limit a / 2 (the braking side's a)."""
    e = p_in - p
    if e > 0.0:
        d, k = -0.5 * a_min, 0.5 * j_max / (-a_min)
    else:
        d, k = 0.5 * a_max, 0.5 * j_max / a_max
    vt = sqrt_controller(e, k, d, dt)
    if v_min < 0.0 or v_max > 0.0:
        vt = _clamp(vt, v_min, v_max)
    return shape_vel_accel(vt + v_in, a_in, v, a, a_min, a_max, j_max, dt)


def shape_pos_vel_accel_xy(px_in, py_in, vx_in, vy_in, ax_in, ay_in, px, py, vx, vy, ax, ay,
                           v_max, a_max, j_max, dt) -> tuple:
    """control.cpp ``shape_pos_vel_accel_xy`` (limit_total false)."""
    tx, ty = sqrt_controller_xy(px_in - px, py_in - py, 0.5 * j_max / a_max, 0.5 * a_max, dt)
    if v_max > 0.0:
        tx, ty = _limit(tx, ty, v_max)
    return shape_vel_accel_xy(tx + vx_in, ty + vy_in, ax_in, ay_in, vx, vy, ax, ay, a_max, j_max, dt)


def kinematic_limit(dx: float, dy: float, dz: float, max_xy: float, max_up: float, max_dn: float) -> float:
    """control.cpp ``kinematic_limit``: the largest speed along (dx, dy, dz) (z up) within
    the horizontal, up and down limits."""
    n = math.sqrt(dx * dx + dy * dy + dz * dz)
    if n == 0.0 or max_xy == 0.0 or max_up == 0.0 or max_dn == 0.0:
        return 0.0
    dx, dy, dz = dx / n, dy / n, dz / n
    xy = math.hypot(dx, dy)
    if xy == 0.0:
        return max_up if dz > 0.0 else max_dn
    if dz == 0.0:
        return max_xy
    slope = dz / xy
    lim = max_up if slope > 0.0 else max_dn
    return max_xy / xy if abs(slope) < lim / max_xy else abs(lim / dz)


# -- the guided sub-modes -------------------------------------------------------------------------
POS, PVA, VA, ACC = "Pos", "PosVelAccel", "VelAccel", "Accel"


def submode(ref: Optional[Reference]) -> str:
    """ModeGuided's sub-mode for a setpoint (ArduCopter GCS_Mavlink.cpp
    ``handle_message_set_position_target_local_ned``): position and velocity ->
    set_destination_posvelaccel; velocity -> set_velaccel; acceleration alone -> set_accel;
    position alone -> set_destination; anything else is rejected, ``init(true)``: a
    velocity of zero."""
    if ref is None:
        return VA
    p, v, a = ref.position is not None, ref.velocity is not None, ref.acceleration is not None
    if p and v:
        return PVA
    if v:
        return VA
    if a and not p:
        return ACC
    if p and not a:
        return POS
    return VA


class GuidedShaper:
    """AC_PosControl's kinematic target under ArduCopter GUIDED, stepped at RATE_HZ."""

    def __init__(self, model):
        kv = np.asarray(model.kv, float)
        self.kv = kv
        self.P = np.asarray(model.kp, float) / kv  # PSC_POSXY_P, PSC_POSZ_P
        vm = np.asarray(model.vel_max, float)
        self.v_xy, self.v_up, self.v_dn = float(vm[0]), float(vm[1]), float(vm[2])
        self.a_xy, self.j_xy = float(model.accel_max_xy), float(model.jerk_max_xy)
        self.a_z, self.j_z = float(model.accel_max_z), float(model.jerk_max_z)
        # AC_P_2D / AC_P_1D set_limits (set_correction_speed_accel_xy / _z): the position
        # error is limited to what the sqrt controller maps to the speed limit
        self.e_xy = inv_sqrt_controller(self.v_xy, self.P[0], self.a_xy)
        self.e_up = inv_sqrt_controller(self.v_up, self.P[2], self.a_z)
        self.e_dn = inv_sqrt_controller(self.v_dn, self.P[2], self.a_z)
        self.ki = np.asarray(model.ki, float)  # PSC_VELXY_I, PSC_VELZ_I
        self.I = np.zeros(3)  # the velocity PID's integrator (NED), AC_PID_2D / AC_PID_Basic
        self._e = np.zeros(3)  # the velocity error at the last sample
        self.dt_max = 1.0 / RATE_HZ
        self.mode: Optional[str] = None
        self._ref: Optional[Reference] = None
        # the target's acceleration still to be set from the measured one over the next step:
        # "all" after a start, "z" after a sub-mode change (init_z_controller), None
        self._fresh: Optional[str] = None
        self.start_ref: Optional[Reference] = None  # the target at the step's start, where it was set
        self.start_c: Optional[np.ndarray] = None  # and the integrator there
        self.pt = [0.0, 0.0, 0.0]  # pos_target (x, y, up)
        self.vd = [0.0, 0.0, 0.0]  # vel_desired
        self.ad = [0.0, 0.0, 0.0]  # accel_desired
        self.gp = [0.0, 0.0, 0.0]  # ModeGuided's targets (guided_pos_target_cm ...), moved on in PosVelAccel
        self.gv = [0.0, 0.0, 0.0]
        self.ga = [0.0, 0.0, 0.0]

    @classmethod
    def of(cls, model) -> Optional["GuidedShaper"]:
        """The shaping of ``model``, or None where the guard evaluates Eq. 5 on the setpoint
        (a structure other than "ardupilot", or a limit the vehicle did not report)."""
        if model.structure != "ardupilot":
            return None
        lims = (model.accel_max_xy, model.jerk_max_xy, model.accel_max_z, model.jerk_max_z, *model.vel_max)
        if not all(math.isfinite(v) and v > 0 for v in lims):
            return None
        return cls(model)

    # -- state -------------------------------------------------------------------------------
    def init(self, x: np.ndarray) -> None:
        """init_xy_controller + init_z_controller: the target at the vehicle's position and
        velocity, accel_desired zero until ``advance`` sets it from the measured acceleration
        (``_measured_accel``)."""
        self.pt = [float(x[0]), float(x[1]), -float(x[2])]
        self.vd = [float(x[3]), float(x[4]), -float(x[5])]
        self.ad = [0.0, 0.0, 0.0]
        self._e = np.zeros(3)  # the target at the state: no error

    def set(self, ref: Optional[Reference], x: np.ndarray) -> None:
        """The setpoint in force (ModeGuided set_*): a change of sub-mode starts it again from
        the vehicle's state ``x`` (``*_control_start`` -> ``pva_control_start``)."""
        if ref is self._ref and self.mode is not None:
            return
        self._ref = ref
        mode = submode(ref)
        if mode != self.mode:
            if self.mode is not None:  # the vehicle's own restart (a start is ``start``'s)
                self._fresh = "z"
            self.mode = mode
            self.init(x)
        z3 = (0.0, 0.0, 0.0)
        if ref is None or mode == VA and ref.velocity is None:  # rejected: init(true), stop
            p, v, a = z3, z3, z3
        else:
            p = ref.position if ref.position is not None else z3
            v = ref.velocity if ref.velocity is not None else z3
            a = ref.acceleration if ref.acceleration is not None and mode != POS else z3
        self.gp = [float(p[0]), float(p[1]), -float(p[2])]
        self.gv = [float(v[0]), float(v[1]), -float(v[2])] if mode in (PVA, VA) else [0.0, 0.0, 0.0]
        self.ga = [float(a[0]), float(a[1]), -float(a[2])]

    def start(self, x: np.ndarray, ref: Optional[Reference]) -> None:
        """The first sample, or the first after the engine restarted: the target at the
        vehicle's state (what the guard knows of it)."""
        self.mode = None
        self.I = np.zeros(3)
        self.set(ref, x)
        self._fresh = "all"

    def advance(self, h: float, ref: Optional[Reference], x_start: np.ndarray, x_end: np.ndarray) -> None:
        """Move the target on over a step of ``h`` with ``ref`` in force (a new sub-mode starts
        from ``x_start``, the state at the step's start), at ArduCopter's loop rate; at the
        step's end the position error's limit of update_xy/z_controller drags the target
        along where it is further than the limit from ``x_end``."""
        self.set(ref, x_start)
        self.start_ref = None
        if self._fresh is not None and h > 0.0:
            self._measured_accel(self._fresh, (x_end[3:] - x_start[3:]) / h)
            self._fresh = None
            self.start_ref, self.start_c = self.reference(), self.I
        if h > 0.0:
            n = max(1, int(math.ceil(h / self.dt_max - 1e-9)))
            dt = h / n
            for _ in range(n):
                self._run(dt)
        self._drag(x_end)
        # the velocity PID's integrator, I' = ki e with e = v_t - v (update_xy/z_controller:
        # AC_PID_2D / AC_PID_Basic update_all), by the trapezoid over the step (16.4)
        e = self.velocity_error(x_end)
        if h > 0.0:
            self.I = self.I + self.ki * (0.5 * h) * (self._e + e)
        self._e = e

    def velocity_error(self, x: np.ndarray) -> np.ndarray:
        """e = v_t - v (NED): v_t = sqrt_controller(p_t - p) + v_desired (AC_P_2D / AC_P_1D)."""
        pt, vd = self.pt, self.vd
        ex, ey, ez = pt[0] - x[0], pt[1] - x[1], -pt[2] - x[2]
        vx, vy = sqrt_controller_xy(ex, ey, self.P[0], self.a_xy, 0.0)
        vz = sqrt_controller(ez, self.P[2], self.a_z, 0.0)
        return np.array((vx + vd[0] - x[3], vy + vd[1] - x[4], vz - vd[2] - x[5]))

    @property
    def c(self) -> np.ndarray:
        """The PID's terms beyond Eq. 5 at the last sample: its integrator."""
        return self.I

    def _measured_accel(self, axes: str, a_ned: np.ndarray) -> None:
        """accel_desired from the vehicle's measured acceleration (the step's mean), within the
        limits: init_z_controller does this vertically (``get_z_accel_cmss``, constrained to
        +-WPNAV_ACCEL_Z); after the guard's own start the vehicle's target went on from where
        it was, which the vehicle's acceleration shows best (it tracks its target)."""
        self.ad[2] = _clamp(-float(a_ned[2]), -self.a_z, self.a_z)
        if axes == "all":
            self.ad[0], self.ad[1] = _limit(float(a_ned[0]), float(a_ned[1]), self.a_xy)
        else:
            # init_xy_controller: the velocity PID's integrator set to the acceleration of the
            # current lean (lean_angles_to_accel_xy, _pid_vel_xy.set_integrator(_accel_target)),
            # which the vehicle's measured acceleration is; the vertical one reset (init_z_controller)
            self.I = np.array((float(a_ned[0]), float(a_ned[1]), 0.0))

    def _drag(self, x: np.ndarray) -> None:
        """AC_P_2D / AC_P_1D ``update_all``: the error limited, the target moved with it."""
        pt = self.pt
        ex, ey = pt[0] - x[0], pt[1] - x[1]
        n = math.hypot(ex, ey)
        if self.e_xy > 0.0 and n > self.e_xy:
            pt[0], pt[1] = x[0] + ex * self.e_xy / n, x[1] + ey * self.e_xy / n
        ez = pt[2] + x[2]  # up: pt_up - (-z)
        if ez > self.e_up:
            pt[2] = -x[2] + self.e_up
        elif ez < -self.e_dn:
            pt[2] = -x[2] - self.e_dn

    def _run(self, dt: float) -> None:
        """ModeGuided ``*_control_run``: AC_PosControl ``input_pos_xyz`` (Pos),
        ``input_pos_vel_accel_xy`` / ``_z`` (PosVelAccel), ``input_vel_accel_xy`` / ``_z``
        (VelAccel), ``input_accel_xy`` / ``_z`` (Accel)."""
        pt, vd, ad, gp, gv, ga = self.pt, self.vd, self.ad, self.gp, self.gv, self.ga
        # calculate_overspeed_gain: more vertical acceleration and jerk when over the limit
        over = 1.0
        if vd[2] < -self.v_dn:
            over = OVERSPEED_GAIN_Z * vd[2] / -self.v_dn
        elif vd[2] > self.v_up:
            over = OVERSPEED_GAIN_Z * vd[2] / self.v_up
        a_max_z, j_z = self.a_z * over, self.j_z * over
        a_min_z = -_clamp(a_max_z, 0.0, ACCEL_Z_DOWN_MAX)
        # update_pos_vel_accel(_xy): every input_* first moves the target on (no limit vector)
        for i in range(3):
            pt[i] += vd[i] * dt + 0.5 * ad[i] * dt * dt
            vd[i] += ad[i] * dt
        mode = self.mode
        if mode == POS:
            d = (gp[0] - pt[0], gp[1] - pt[1], gp[2] - pt[2])
            n = math.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
            vxy = vz = 0.0
            if n > 0.0:
                vm = kinematic_limit(d[0], d[1], d[2], self.v_xy, self.v_up, self.v_dn)
                vxy, vz = vm * math.hypot(d[0], d[1]) / n, abs(vm * d[2] / n)
            ad[0], ad[1] = shape_pos_vel_accel_xy(gp[0], gp[1], 0.0, 0.0, 0.0, 0.0, pt[0], pt[1], vd[0], vd[1],
                                                  ad[0], ad[1], vxy, self.a_xy, self.j_xy, dt)
            ad[2] = shape_pos_vel_accel(gp[2], 0.0, 0.0, pt[2], vd[2], ad[2], -vz, vz, a_min_z, a_max_z, j_z, dt)
        elif mode == PVA:
            ad[0], ad[1] = shape_pos_vel_accel_xy(gp[0], gp[1], gv[0], gv[1], ga[0], ga[1], pt[0], pt[1],
                                                  vd[0], vd[1], ad[0], ad[1], self.v_xy, self.a_xy, self.j_xy, dt)
            ad[2] = shape_pos_vel_accel(gp[2], gv[2], ga[2], pt[2], vd[2], ad[2], -self.v_dn, self.v_up,
                                        a_min_z, a_max_z, j_z, dt)
            for i in range(3):  # the guided target moves on (update_pos_vel_accel on the input)
                gp[i] += gv[i] * dt + 0.5 * ga[i] * dt * dt
                gv[i] += ga[i] * dt
        elif mode == VA:
            ad[0], ad[1] = shape_vel_accel_xy(gv[0], gv[1], ga[0], ga[1], vd[0], vd[1], ad[0], ad[1],
                                              self.a_xy, self.j_xy, dt)
            ad[2] = shape_vel_accel(gv[2], ga[2], vd[2], ad[2], a_min_z, a_max_z, j_z, dt)
            for i in range(3):  # update_vel_accel on the input
                gv[i] += ga[i] * dt
        else:
            ad[0], ad[1] = shape_accel_xy(ga[0], ga[1], ad[0], ad[1], self.j_xy, dt)
            ad[2] = shape_accel(ga[2], ad[2], j_z, dt)

    # -- the target as the model's setpoint ------------------------------------------------------
    def target(self) -> tuple:
        """(position, velocity, acceleration) of the target, NED."""
        pt, vd, ad = self.pt, self.vd, self.ad
        return (np.array((pt[0], pt[1], -pt[2])), np.array((vd[0], vd[1], -vd[2])),
                np.array((ad[0], ad[1], -ad[2])))

    def reference(self) -> Reference:
        """The target as a full setpoint: Eq. 5 on it is update_xy/z_controller's P cascade."""
        p, v, a = self.target()
        return Reference.trusted(p, v, a)

    def correction(self, x: np.ndarray, terms: tuple) -> Optional[np.ndarray]:
        """What update_xy_controller's and update_z_controller's sqrt controller on the position
        error (AC_P_2D / AC_P_1D ``update_all``: limit a_corr = WPNAV_ACCEL, WPNAV_ACCEL_Z) adds
        to Eq. 5's linear P beyond its linear range |e| <= a_corr / P^2: kv (sqrt(e) - P e);
        None inside it.  ``terms``: the target's (Eq. 5's terms of ``reference``)."""
        p_t = terms[1]
        ex, ey, ez = p_t[0] - x[0], p_t[1] - x[1], p_t[2] - x[2]
        P = self.P
        out = None
        n = math.hypot(ex, ey)
        if n > self.a_xy / (P[0] * P[0]):
            k = sqrt_controller(n, P[0], self.a_xy, 0.0) / n - P[0]
            out = np.array((self.kv[0] * k * ex, self.kv[1] * k * ey, 0.0))
        if abs(ez) > self.a_z / (P[2] * P[2]):
            dz = self.kv[2] * (sqrt_controller(ez, P[2], self.a_z, 0.0) - P[2] * ez)
            out = np.array((0.0, 0.0, dz)) if out is None else out + np.array((0.0, 0.0, dz))
        return out
