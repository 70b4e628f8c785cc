"""A stock ArduCopter 4.5 flight controller in GUIDED mode, for the rigid body.

Written from ArduPilot's sources (Copter-4.5 generation; file and function named at
each piece, see docs/mock_arducopter.md for the equations and the parameter table):

* ArduCopter/GCS_Mavlink.cpp ``handle_message_set_position_target_local_ned``: which
  type_mask combinations are accepted and which ModeGuided call each becomes
  (``guided_submode``).
* ArduCopter/mode_guided.cpp: ``set_destination`` (Pos), ``set_velaccel`` /
  ``set_velocity`` (VelAccel), ``set_accel`` (Accel), ``set_destination_posvelaccel``
  (PosVelAccel), ``pva_control_start``, ``pos_control_run``, ``velaccel_control_run``,
  ``accel_control_run``, ``posvelaccel_control_run``.
* libraries/AC_AttitudeControl/AC_PosControl.cpp: ``set_max_speed_accel_xy/z``,
  ``set_correction_speed_accel_xy/z``, ``init_xy_controller``, ``init_z_controller``,
  ``input_pos_xyz``, ``input_vel_accel_xy/z``, ``input_accel_xy/z``,
  ``input_pos_vel_accel_xy/z``, ``update_xy_controller``, ``update_z_controller``,
  ``get_lean_angle_max_cd``, ``get_thrust_vector``, ``calculate_yaw_and_rate_yaw``,
  ``calculate_overspeed_gain``.
* libraries/AP_Math/control.cpp: ``update_pos_vel_accel(_xy)``, ``shape_accel(_xy)``,
  ``shape_vel_accel(_xy)``, ``shape_pos_vel_accel(_xy)``, ``limit_accel_xy``,
  ``sqrt_controller``, ``inv_sqrt_controller``, ``kinematic_limit``.
* libraries/AC_PID: ``AC_P_1D`` / ``AC_P_2D`` (position sqrt controllers),
  ``AC_PID_2D`` (PSC_VELXY), ``AC_PID_Basic`` (PSC_VELZ), ``AC_PID`` (PSC_ACCZ, ATC_RAT_*).
* libraries/AC_AttitudeControl/AC_AttitudeControl.cpp: ``input_thrust_vector_heading``,
  ``attitude_from_thrust_vector``, ``input_shaping_angle``, ``input_shaping_ang_vel``,
  ``update_attitude_target``, ``attitude_controller_run_quat``,
  ``thrust_vector_rotation_angles``, ``thrust_heading_rotation_angles``,
  ``update_ang_vel_target_from_att_error``, ``ang_vel_limit``, ``get_throttle_boosted``;
  AC_AttitudeControl_Multi.cpp: ``rate_controller_run``, ``set_throttle_out``,
  ``update_althold_lean_angle_max``.
* libraries/AP_Motors/AP_MotorsMulticopter.cpp: the throttle low-pass filter
  (``update_throttle_filter``, cutoff POSCONTROL_THROTTLE_CUTOFF_FREQ_HZ = 2 Hz) and
  MOT_THST_HOVER.

Frames and units: the mock is NED in SI units; ArduPilot's position controller works in
NEU centimetres (z up).  The controller converts on the way in (``_neu_cm``) and out;
everything between is in ArduPilot's units so that the constants read as in the source.
Parameters are served in ArduPilot's units (cm, cm/s, cm/s/s, centidegrees, cdeg/s/s).

Loop rate: ArduCopter runs its rate, attitude and position controllers in the 400 Hz
main loop (SCHED_LOOP_RATE = 400); here they run once per plant step (500 Hz in the
mock vehicle).  Every ArduPilot loop is written with its ``dt`` (filters as
``calc_lowpass_alpha_dt``, integrators as ``x += ... * dt``, shaping with jerk * dt), so
the loops are the same continuous-time design sampled 25% faster; their bandwidths
(rate loop about 24 rad/s on AIRFRAME, position loops 1-5 rad/s) are far below either Nyquist rate.

Not modelled (docs/mock_arducopter.md, "Simplified"): EKF, sensor noise and the gyro/
accel filters (INS_GYRO_FILTER 20 Hz), the notch filters, motor spool states and the
mixer's output saturation priority (outputs are clipped per axis), the PID slew
limiters (ATC_RAT_*_SMAX, PSC_ACCZ_SMAX: default 0, i.e. off), AutoTune, terrain, fence,
avoidance, the WP submode (GUID_OPTIONS bit 3), the Angle submode (SET_ATTITUDE_TARGET),
yaw-rate setpoints, and GUID_TIMEOUT, which the mock vehicle applies itself.

This module never imports mavguard nor pymavlink.
"""

from __future__ import annotations

import math
from typing import Mapping, Optional

from .controller import (GRAVITY, MAV_PARAM_TYPE_INT8, MAV_PARAM_TYPE_INT16, MAV_PARAM_TYPE_INT32,
                         MAV_PARAM_TYPE_REAL32, Airframe, Command, FlightController)

Vec3 = tuple[float, float, float]
R32, I8, I16, I32 = MAV_PARAM_TYPE_REAL32, MAV_PARAM_TYPE_INT8, MAV_PARAM_TYPE_INT16, MAV_PARAM_TYPE_INT32

# ---------------------------------------------------------------------------------------------
# Firmware constants (not parameters), each with its source.
# ---------------------------------------------------------------------------------------------
GRAVITY_CMSS = GRAVITY * 100.0
POSCONTROL_THROTTLE_CUTOFF_FREQ_HZ = 2.0  # AC_PosControl.h: low-pass filter on the throttle
POSCONTROL_OVERSPEED_GAIN_Z = 2.0  # AC_PosControl.h
POSCONTROL_ACCEL_Z_DOWN_MAX = 750.0  # AC_PosControl.cpp input_*_z: -constrain_float(accel_max_z, 0, 750)
AC_ATTITUDE_THRUST_ERROR_ANGLE = math.radians(30.0)  # AC_AttitudeControl.h
AC_ATTITUDE_ACCEL_RP_CONTROLLER_MIN_RADSS = math.radians(40.0)  # AC_AttitudeControl.h
AC_ATTITUDE_ACCEL_RP_CONTROLLER_MAX_RADSS = math.radians(720.0)  # AC_AttitudeControl.h
AC_ATTITUDE_ACCEL_Y_CONTROLLER_MIN_RADSS = math.radians(10.0)  # AC_AttitudeControl.h
AC_ATTITUDE_ACCEL_Y_CONTROLLER_MAX_RADSS = math.radians(120.0)  # AC_AttitudeControl.h
AC_ATTITUDE_CONTROL_ANGLE_LIMIT_MIN = 10.0  # deg, AC_AttitudeControl.cpp (Copter)
AC_ATTITUDE_CONTROL_ANGLE_LIMIT_THROTTLE_MAX = 0.8  # AC_AttitudeControl_Multi.h

# SET_POSITION_TARGET_LOCAL_NED type_mask bits (MAVLink POSITION_TARGET_TYPEMASK), as
# GCS_Mavlink.cpp names them: MAVLINK_SET_POS_TYPE_MASK_{POS,VEL,ACC}_IGNORE are the
# three bits of a group, FORCE_SET bit 9.  (The values are MAVLink's; written here because
# this module must not import pymavlink.)
MASK_POS_IGNORE = 0x007
MASK_VEL_IGNORE = 0x038
MASK_ACC_IGNORE = 0x1C0
MASK_FORCE_SET = 0x200

# The guided sub-modes (ModeGuided::SubMode) and the ModeGuided call that selects each.
SUBMODE_CALLS = {
    "Pos": "set_destination",
    "VelAccel": "set_velaccel",  # set_velocity is set_velaccel with zero acceleration
    "Accel": "set_accel",
    "PosVelAccel": "set_destination_posvelaccel",
}


def guided_submode(type_mask: int) -> Optional[str]:
    """The ModeGuided sub-mode a SET_POSITION_TARGET_LOCAL_NED type_mask selects, or None.

    ArduCopter/GCS_Mavlink.cpp, ``handle_message_set_position_target_local_ned``: a group
    is ignored when *any* of its three bits is set (``type_mask & ..._POS_IGNORE``), and

      force set with acceleration present       -> rejected ("Force inputs are not supported")
      position and velocity present             -> set_destination_posvelaccel ("PosVelAccel";
                                                   acceleration used if present, else zero)
      position ignored, velocity present        -> set_velaccel ("VelAccel")
      position, velocity ignored, accel present -> set_accel ("Accel")
      position present, velocity, accel ignored -> set_destination ("Pos")
      anything else (pos + acc, nothing)        -> rejected

    A rejection is ``copter.mode_guided.init(true)``: "input is not valid so stop"
    (VelAccel with zero targets).  None here means that.  Frames and non-finite values
    are the face's business; this is the type_mask rule alone.
    """
    m = int(type_mask)
    pos_ignore = bool(m & MASK_POS_IGNORE)
    vel_ignore = bool(m & MASK_VEL_IGNORE)
    acc_ignore = bool(m & MASK_ACC_IGNORE)
    if (m & MASK_FORCE_SET) and not acc_ignore:
        return None
    if not pos_ignore and not vel_ignore:
        return "PosVelAccel"
    if pos_ignore and not vel_ignore:
        return "VelAccel"
    if pos_ignore and vel_ignore and not acc_ignore:
        return "Accel"
    if not pos_ignore and vel_ignore and acc_ignore:
        return "Pos"
    return None


def setpoint_submode(sp) -> Optional[str]:
    """The same rule for a ``dynamics.Setpoint`` (None fields are ignored groups)."""
    p, v, a = sp.position is not None, sp.velocity is not None, sp.acceleration is not None
    if p and v:
        return "PosVelAccel"
    if v:
        return "VelAccel"
    if a and not p:
        return "Accel"
    if p:
        return None if a else "Pos"
    return None


# ---------------------------------------------------------------------------------------------
# The airframe: what normalised thrust and torque mean.
# ---------------------------------------------------------------------------------------------
SITL_QUAD_MASS = 3.0  # kg, libraries/SITL/SIM_Frame.h default_model.mass (ArduPilot SITL's "quad")
SITL_QUAD_DIAGONAL = 0.35  # m, SIM_Frame.h default_model.diagonal_size (motor to motor)
PROP_MOMENT_CONSTANT = 0.06  # m, reaction torque / thrust: the Gazebo iris motor model's momentConstant
MOT_THST_HOVER_DEFAULT = 0.35  # AP_MotorsMulticopter.cpp, AP_MOTORS_THST_HOVER_DEFAULT


def arducopter_airframe(mass: float = SITL_QUAD_MASS, inertia: Optional[Vec3] = None, *,
                        diagonal: float = SITL_QUAD_DIAGONAL, hover_throttle: float = MOT_THST_HOVER_DEFAULT,
                        moment_constant: float = PROP_MOMENT_CONSTANT) -> Airframe:
    """A quad X whose motors hover it at ``hover_throttle`` (MOT_THST_HOVER's default).

    Thrust: ArduPilot's motor output is thrust-linearised (MOT_THST_EXPO), so normalised
    throttle is proportional to thrust; ``max_thrust`` = m g / hover_throttle, i.e. each of
    the four motors gives m g / (4 hover_throttle) at full output.
    Torque: AP_MotorsMatrix normalises a quad X's roll/pitch/yaw factors to +-0.5
    (``normalise_rpy_factors``), so roll = 1 drives the four motors at +-0.5 of full thrust
    T_m on arms at L/sqrt(2) (L = diagonal/2) from the axis:
    tau_roll = 4 * 0.5 * T_m * L / sqrt(2) = sqrt(2) T_m L (pitch the same); yaw = 1 gives
    reaction torques 4 * 0.5 * T_m * k_q = 2 k_q T_m, k_q = ``moment_constant``.
    ``inertia`` defaults to the four motors as point masses carrying half the mass on the
    arms (Izz = 0.5 m L^2, Ixx = Iyy = Izz / 2) plus a 0.1 m solid sphere of the other half.
    """
    t_motor = mass * GRAVITY / (4.0 * hover_throttle)
    arm = 0.5 * diagonal
    if inertia is None:
        core = 0.4 * (0.5 * mass) * 0.1 ** 2
        izz = 0.5 * mass * arm ** 2 + core
        inertia = (0.5 * 0.5 * mass * arm ** 2 + core, 0.5 * 0.5 * mass * arm ** 2 + core, izz)
    tau_rp = math.sqrt(2.0) * t_motor * arm
    tau_y = 2.0 * moment_constant * t_motor
    return Airframe(mass=float(mass), inertia=tuple(float(c) for c in inertia), max_thrust=4.0 * t_motor,
                    max_torque=(tau_rp, tau_rp, tau_y), name="ArduPilot SITL quad X (SIM_Frame default_model)")


# ---------------------------------------------------------------------------------------------
# AP_Math/control.cpp
# ---------------------------------------------------------------------------------------------
def _constrain(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x


def _wrap_pi(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def _alpha(dt: float, hz: float) -> float:
    """calc_lowpass_alpha_dt (AP_Math/AP_Math.cpp): 1 when the filter is off."""
    if hz <= 0.0 or dt <= 0.0:
        return 1.0
    rc = 1.0 / (2.0 * math.pi * hz)
    return dt / (dt + rc)


def sqrt_controller(error: float, p: float, second_ord_lim: float, dt: float) -> float:
    """control.cpp ``sqrt_controller``: P near zero, sqrt(2 a e) far out, no overshoot in dt."""
    if second_ord_lim <= 0.0:
        rate = error * p
    elif p == 0.0:
        rate = math.copysign(math.sqrt(2.0 * second_ord_lim * abs(error)), error) if error else 0.0
    else:
        linear_dist = second_ord_lim / (p * p)
        if error > linear_dist:
            rate = math.sqrt(2.0 * second_ord_lim * (error - linear_dist / 2.0))
        elif error < -linear_dist:
            rate = -math.sqrt(2.0 * second_ord_lim * (-error - linear_dist / 2.0))
        else:
            rate = error * p
    if dt > 0.0:
        lim = abs(error) / dt
        return _constrain(rate, -lim, lim)
    return rate


def sqrt_controller_2d(ex: float, ey: float, p: float, second_ord_lim: float, dt: float) -> tuple[float, float]:
    n = math.hypot(ex, ey)
    if n <= 0.0:
        return 0.0, 0.0
    c = sqrt_controller(n, p, second_ord_lim, dt) / n
    return ex * c, ey * c


def inv_sqrt_controller(output: float, p: float, d_max: float) -> float:
    """control.cpp ``inv_sqrt_controller``: the error that gives ``output``."""
    if d_max > 0.0 and p == 0.0:
        return output * output / (2.0 * d_max)
    if d_max <= 0.0 and p != 0.0:
        return output / p
    if d_max <= 0.0 and p == 0.0:
        return 0.0
    if abs(output) < d_max / p:
        return output / p
    stop = d_max / (p * p) * 0.5 + output * output / (2.0 * d_max)
    return stop if output > 0 else -stop


def _limit_length(x: float, y: float, lim: float) -> tuple[float, float, bool]:
    n = math.hypot(x, y)
    if lim > 0.0 and n > lim:
        return x * lim / n, y * lim / n, True
    return x, y, False


def shape_accel(accel_in: float, accel: float, jerk_max: float, dt: float) -> float:
    """control.cpp ``shape_accel``: slew ``accel`` towards ``accel_in`` at most jerk_max."""
    if dt > 0.0:
        return accel + _constrain(accel_in - accel, -jerk_max * dt, jerk_max * dt)
    return accel


def shape_accel_xy(ax_in: float, ay_in: float, ax: float, ay: float, jerk_max: float, dt: float):
    if dt > 0.0:
        dx, dy, _ = _limit_length(ax_in - ax, ay_in - ay, jerk_max * dt)
        return ax + dx, ay + dy
    return ax, ay


def shape_vel_accel(vel_in: float, accel_in: float, vel: float, accel: float, accel_min: float,
                    accel_max: float, jerk_max: float, dt: float, limit_total: bool) -> float:
    """control.cpp ``shape_vel_accel``."""
    vel_error = vel_in - vel
    kpa = jerk_max / accel_max if vel_error > 0.0 else jerk_max / (-accel_min)
    accel_target = sqrt_controller(vel_error, kpa, jerk_max, dt)
    accel_target = _constrain(accel_target, accel_min, accel_max)
    accel_target += accel_in
    if limit_total:
        accel_target = _constrain(accel_target, accel_min, accel_max)
    return shape_accel(accel_target, accel, jerk_max, dt)


def shape_vel_accel_xy(vx_in, vy_in, ax_in, ay_in, vx, vy, ax, ay, accel_max, jerk_max, dt, limit_total):
    """control.cpp ``shape_vel_accel_xy`` (Copter-4.5: the 1/sqrt(2) cross-track reserve)."""
    kpa = jerk_max / accel_max
    tx, ty = sqrt_controller_2d(vx_in - vx, vy_in - vy, kpa, jerk_max, dt)
    n_in = math.hypot(vx_in, vy_in)
    if n_in == 0.0:
        tx, ty, _ = _limit_length(tx, ty, accel_max)
    else:
        ux, uy = vx_in / n_in, vy_in / n_in
        a_dir = ux * tx + uy * ty
        cx, cy = tx - ux * a_dir, ty - uy * a_dir
        if a_dir * a_dir <= cx * cx + cy * cy:
            tx, ty, _ = _limit_length(tx, ty, accel_max)
        else:
            cx, cy, _ = _limit_length(cx, cy, accel_max / math.sqrt(2.0))
            a_max_dir = math.sqrt(max(0.0, accel_max * accel_max - (cx * cx + cy * cy)))
            a_dir = _constrain(a_dir, -a_max_dir, a_max_dir)
            tx, ty = cx + ux * a_dir, cy + uy * a_dir
    tx += ax_in
    ty += ay_in
    if limit_total:
        tx, ty, _ = _limit_length(tx, ty, accel_max)
    return shape_accel_xy(tx, ty, ax, ay, jerk_max, dt)


def shape_pos_vel_accel(pos_in, vel_in, accel_in, pos, vel, accel, vel_min, vel_max, accel_min, accel_max,
                        jerk_max, dt, limit_total):
    """control.cpp ``shape_pos_vel_accel`` (Copter-4.5: half the acceleration for the sqrt stage)."""
    pos_error = pos_in - pos
    if pos_error > 0.0:
        accel_tc_max = -0.5 * accel_min
        kpv = 0.5 * jerk_max / (-accel_min)
    else:
        accel_tc_max = 0.5 * accel_max
        kpv = 0.5 * jerk_max / accel_max
    vel_target = sqrt_controller(pos_error, kpv, accel_tc_max, dt)
    if vel_min < 0.0 or vel_max > 0.0:
        vel_target = _constrain(vel_target, vel_min, vel_max)
    vel_target += vel_in
    if limit_total:
        vel_target = _constrain(vel_target, vel_min, vel_max)
    return shape_vel_accel(vel_target, accel_in, vel, accel, accel_min, accel_max, jerk_max, dt, limit_total)


def shape_pos_vel_accel_xy(px_in, py_in, vx_in, vy_in, ax_in, ay_in, px, py, vx, vy, ax, ay,
                           vel_max, accel_max, jerk_max, dt, limit_total):
    """control.cpp ``shape_pos_vel_accel_xy``."""
    kpv = 0.5 * jerk_max / accel_max
    accel_tc_max = 0.5 * accel_max
    tvx, tvy = sqrt_controller_2d(px_in - px, py_in - py, kpv, accel_tc_max, dt)
    if vel_max > 0.0:
        tvx, tvy, _ = _limit_length(tvx, tvy, vel_max)
    tvx += vx_in
    tvy += vy_in
    if limit_total:
        tvx, tvy, _ = _limit_length(tvx, tvy, vel_max)
    return shape_vel_accel_xy(tvx, tvy, ax_in, ay_in, vx, vy, ax, ay, accel_max, jerk_max, dt, limit_total)


def update_pos_vel_accel(pos, vel, accel, dt, limit, pos_error, vel_error):
    """control.cpp ``update_pos_vel_accel``: move the kinematic target on by dt, unless limited."""
    dpos = vel * dt + accel * 0.5 * dt * dt
    if dpos * limit > 0.0 and pos_error * limit > 0.0:
        dpos = 0.0
    pos += dpos
    dvel = accel * dt
    if dvel * limit > 0.0 and vel_error * limit > 0.0:
        dvel = _constrain(dvel, -abs(vel), abs(vel)) if vel * limit < 0.0 else 0.0
    return pos, vel + dvel


def update_pos_vel_accel_xy(p, v, a, dt, limit, pos_error, vel_error):
    """control.cpp ``update_pos_vel_accel_xy`` (p, v, a, limit, errors are 2-lists)."""
    dpx = v[0] * dt + a[0] * 0.5 * dt * dt
    dpy = v[1] * dt + a[1] * 0.5 * dt * dt
    if limit[0] or limit[1]:
        if (dpx * limit[0] + dpy * limit[1]) > 0.0 and (pos_error[0] * limit[0] + pos_error[1] * limit[1]) > 0.0:
            dpx = dpy = 0.0
    p[0] += dpx
    p[1] += dpy
    dvx, dvy = a[0] * dt, a[1] * dt
    if (limit[0] or limit[1]) and (dvx or dvy):
        if ((dvx * limit[0] + dvy * limit[1]) > 0.0 and (vel_error[0] * limit[0] + vel_error[1] * limit[1]) > 0.0
                and not (v[0] * limit[0] + v[1] * limit[1]) < 0.0):
            dvx = dvy = 0.0
    v[0] += dvx
    v[1] += dvy


def limit_accel_xy(vx, vy, ax, ay, accel_max):
    """control.cpp ``limit_accel_xy``: limit |a|, keeping the cross-track part first.

    Returns (ax, ay, limited)."""
    if accel_max <= 0.0 or ax * ax + ay * ay <= accel_max * accel_max:
        return ax, ay, False
    n = math.hypot(vx, vy)
    if n == 0.0:
        ax, ay, _ = _limit_length(ax, ay, accel_max)
        return ax, ay, True
    ux, uy = vx / n, vy / n
    a_dir = ux * ax + uy * ay
    cx, cy, lim = _limit_length(ax - ux * a_dir, ay - uy * a_dir, accel_max)
    if lim:
        a_dir = 0.0
    else:
        a_max_dir = math.sqrt(max(0.0, accel_max * accel_max - (cx * cx + cy * cy)))
        a_dir = _constrain(a_dir, -a_max_dir, a_max_dir)
    return cx + ux * a_dir, cy + uy * a_dir, True


def kinematic_limit(direction: Vec3, max_xy: float, max_z_pos: float, max_z_neg: float) -> float:
    """control.cpp ``kinematic_limit``: the speed along ``direction`` within xy/up/down limits."""
    n = math.sqrt(sum(c * c for c in direction))
    if n == 0.0 or max_xy == 0.0 or max_z_pos == 0.0 or max_z_neg == 0.0:
        return 0.0
    max_xy, max_z_pos, max_z_neg = abs(max_xy), abs(max_z_pos), abs(max_z_neg)
    dx, dy, dz = (c / n for c in direction)
    xy = math.hypot(dx, dy)
    if xy == 0.0:
        return max_z_pos if dz > 0.0 else max_z_neg
    if dz == 0.0:
        return max_xy
    slope = dz / xy
    if slope > 0.0:
        return max_xy / xy if abs(slope) < max_z_pos / max_xy else abs(max_z_pos / dz)
    return max_xy / xy if abs(slope) < max_z_neg / max_xy else abs(max_z_neg / dz)


# ---------------------------------------------------------------------------------------------
# Quaternions (AP_Math/quaternion.cpp): (w, x, y, z), passive body -> NED rotation.
# ---------------------------------------------------------------------------------------------
def q_mul(a, b):
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


def q_inv(q):
    return (q[0], -q[1], -q[2], -q[3])


def q_norm(q):
    n = math.sqrt(sum(c * c for c in q))
    return tuple(c / n for c in q) if n > 0.0 else (1.0, 0.0, 0.0, 0.0)


def q_rot(q, v):
    """q * v: a body vector expressed in NED."""
    w, x, y, z = q
    vx, vy, vz = v
    tx = 2.0 * (y * vz - z * vy)
    ty = 2.0 * (z * vx - x * vz)
    tz = 2.0 * (x * vy - y * vx)
    return (vx + w * tx + (y * tz - z * ty), vy + w * ty + (z * tx - x * tz), vz + w * tz + (x * ty - y * tx))


def q_from_axis_angle(v):
    th = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    if th == 0.0:
        return (1.0, 0.0, 0.0, 0.0)
    s = math.sin(0.5 * th) / th
    return (math.cos(0.5 * th), v[0] * s, v[1] * s, v[2] * s)


def q_to_axis_angle(q):
    w, x, y, z = q
    n = math.sqrt(x * x + y * y + z * z)
    if n == 0.0:
        return (0.0, 0.0, 0.0)
    a = _wrap_pi(2.0 * math.atan2(n, w)) / n
    return (x * a, y * a, z * a)


def q_from_euler(roll, pitch, yaw):
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)


def q_to_euler(q):
    w, x, y, z = q
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = math.asin(_constrain(2.0 * (w * y - z * x), -1.0, 1.0))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


_UP = (0.0, 0.0, -1.0)  # thrust direction in any body-fixed frame


def attitude_from_thrust_vector(thrust, heading):
    """AC_AttitudeControl.cpp ``attitude_from_thrust_vector``."""
    n = math.sqrt(_dot(thrust, thrust))
    t = _UP if n == 0.0 else tuple(c / n for c in thrust)
    cross = _cross(_UP, t)
    angle = math.acos(_constrain(_dot(_UP, t), -1.0, 1.0))
    cl = math.sqrt(_dot(cross, cross))
    axis = _UP if (cl == 0.0 or angle == 0.0) else tuple(c / cl for c in cross)
    tq = q_from_axis_angle(tuple(c * angle for c in axis))
    return q_mul(tq, q_from_axis_angle((0.0, 0.0, heading)))


def thrust_vector_rotation_angles(att_target, att_body):
    """AC_AttitudeControl.cpp ``thrust_vector_rotation_angles``.

    Returns (thrust_correction_quat, attitude_error (x, y, z), thrust_angle, thrust_error_angle)."""
    tgt = q_rot(att_target, _UP)
    body = q_rot(att_body, _UP)
    thrust_angle = math.acos(_constrain(_dot(_UP, body), -1.0, 1.0))
    cross = _cross(body, tgt)
    err_angle = math.acos(_constrain(_dot(body, tgt), -1.0, 1.0))
    cl = math.sqrt(_dot(cross, cross))
    axis = _UP if (cl == 0.0 or err_angle == 0.0) else tuple(c / cl for c in cross)
    axis = q_rot(q_inv(att_body), axis)
    corr = q_from_axis_angle(tuple(c * err_angle for c in axis))
    rx, ry, _ = q_to_axis_angle(corr)
    heading = q_mul(q_mul(q_inv(corr), q_inv(att_body)), att_target)
    rz = q_to_axis_angle(heading)[2]
    return corr, (rx, ry, rz), thrust_angle, err_angle


# ---------------------------------------------------------------------------------------------
# AC_PID family
# ---------------------------------------------------------------------------------------------
class _PID:
    """AC_PID (libraries/AC_PID/AC_PID.cpp ``update_all``, ``update_i``): filtered target
    (FLTT), error (FLTE) and derivative (FLTD); the integrator only unwinds while limited."""

    def __init__(self):
        self.kp = self.ki = self.kd = self.ff = 0.0
        self.imax = 0.0
        self.flt_t = self.flt_e = self.flt_d = 0.0
        self.reset()

    def reset(self):
        self.reset_filter = True
        self.target = self.error = self.derivative = 0.0
        self.integrator = 0.0

    def update_all(self, target, measurement, dt, limit):
        if self.reset_filter:
            self.reset_filter = False
            self.target = target
            self.error = target - measurement
            self.derivative = 0.0
        else:
            last = self.error
            self.target += _alpha(dt, self.flt_t) * (target - self.target)
            self.error += _alpha(dt, self.flt_e) * ((self.target - measurement) - self.error)
            if dt > 0.0:
                self.derivative += _alpha(dt, self.flt_d) * ((self.error - last) / dt - self.derivative)
        if self.ki != 0.0 and dt > 0.0:
            if not limit or (self.integrator > 0.0 > self.error) or (self.integrator < 0.0 < self.error):
                self.integrator = _constrain(self.integrator + self.error * self.ki * dt, -self.imax, self.imax)
        else:
            self.integrator = 0.0
        return self.error * self.kp + self.integrator + self.derivative * self.kd

    def get_ff(self):
        return self.target * self.ff


class _PIDBasic:
    """AC_PID_Basic (``update_all``, ``update_i``): PSC_VELZ."""

    def __init__(self):
        self.kp = self.ki = self.kd = self.ff = 0.0
        self.imax = 0.0
        self.flt_e = self.flt_d = 0.0
        self.reset()

    def reset(self):
        self.reset_filter = True
        self.target = self.error = self.derivative = self.integrator = 0.0

    def update_all(self, target, measurement, dt, limit_neg, limit_pos):
        if self.reset_filter:
            self.reset_filter = False
            self.target = target
            self.error = target - measurement
            self.derivative = 0.0
        else:
            last = self.error
            self.target = target
            self.error += _alpha(dt, self.flt_e) * ((target - measurement) - self.error)
            if dt > 0.0:
                self.derivative += _alpha(dt, self.flt_d) * ((self.error - last) / dt - self.derivative)
        if self.ki != 0.0:
            if not ((limit_neg and self.error < 0.0) or (limit_pos and self.error > 0.0)):
                self.integrator = _constrain(self.integrator + self.error * self.ki * dt, -self.imax, self.imax)
        else:
            self.integrator = 0.0
        return self.error * self.kp + self.integrator + self.derivative * self.kd + self.target * self.ff


class _PID2D:
    """AC_PID_2D (``update_all``, ``update_i``): PSC_VELXY, error and derivative filters;
    the integrator does not grow along the direction the output is limited in."""

    def __init__(self):
        self.kp = self.ki = self.kd = self.ff = 0.0
        self.imax = 0.0
        self.flt_e = self.flt_d = 0.0
        self.reset()

    def reset(self):
        self.reset_filter = True
        self.error = [0.0, 0.0]
        self.derivative = [0.0, 0.0]
        self.integrator = [0.0, 0.0]
        self.target = [0.0, 0.0]

    def update_all(self, tx, ty, mx, my, dt, limit):
        if self.reset_filter:
            self.reset_filter = False
            self.error = [tx - mx, ty - my]
            self.derivative = [0.0, 0.0]
        else:
            lx, ly = self.error
            ae, ad = _alpha(dt, self.flt_e), _alpha(dt, self.flt_d)
            self.error = [lx + ae * ((tx - mx) - lx), ly + ae * ((ty - my) - ly)]
            if dt > 0.0:
                self.derivative = [self.derivative[0] + ad * ((self.error[0] - lx) / dt - self.derivative[0]),
                                   self.derivative[1] + ad * ((self.error[1] - ly) / dt - self.derivative[1])]
        self.target = [tx, ty]
        dix, diy = self.error[0] * self.ki * dt, self.error[1] * self.ki * dt
        if (limit[0] or limit[1]) and (dix * limit[0] + diy * limit[1]) > 0.0:
            dix = diy = 0.0
        ix, iy, _ = _limit_length(self.integrator[0] + dix, self.integrator[1] + diy, self.imax)
        self.integrator = [ix, iy]
        return (self.error[0] * self.kp + ix + self.derivative[0] * self.kd + tx * self.ff,
                self.error[1] * self.kp + iy + self.derivative[1] * self.kd + ty * self.ff)


# ---------------------------------------------------------------------------------------------
# Parameters: name -> (ArduCopter 4.5 default, MAV_PARAM_TYPE, doc with source)
# ---------------------------------------------------------------------------------------------
_PSC = "AC_PosControl.cpp var_info"
_ATC = "AC_AttitudeControl.cpp var_info"
_RAT = "AC_AttitudeControl_Multi.cpp/.h (AC_ATC_MULTI_RATE_*)"
_WPN = "AC_WPNav.cpp var_info"

PARAMS: dict[str, tuple[float, int, str]] = {
    # position controller (AC_PosControl, Copter defaults POSCONTROL_*)
    "PSC_POSXY_P": (1.0, R32, f"horizontal position P [1/s]; POSCONTROL_POS_XY_P, {_PSC}"),
    "PSC_VELXY_P": (2.0, R32, f"horizontal velocity P [1/s]; POSCONTROL_VEL_XY_P, {_PSC}"),
    "PSC_VELXY_I": (1.0, R32, f"horizontal velocity I [1/s^2]; POSCONTROL_VEL_XY_I, {_PSC}"),
    "PSC_VELXY_D": (0.5, R32, f"horizontal velocity D [-]; POSCONTROL_VEL_XY_D, {_PSC}"),
    "PSC_VELXY_IMAX": (1000.0, R32, f"horizontal velocity I limit [cm/s/s]; POSCONTROL_VEL_XY_IMAX, {_PSC}"),
    "PSC_VELXY_FLTE": (5.0, R32, f"horizontal velocity error filter [Hz]; POSCONTROL_VEL_XY_FILT_HZ, {_PSC}"),
    "PSC_VELXY_FLTD": (5.0, R32, f"horizontal velocity D filter [Hz]; POSCONTROL_VEL_XY_FILT_D_HZ, {_PSC}"),
    "PSC_VELXY_FF": (0.0, R32, f"horizontal velocity feed-forward [1/s]; {_PSC}"),
    "PSC_POSZ_P": (1.0, R32, f"vertical position P [1/s]; POSCONTROL_POS_Z_P, {_PSC}"),
    "PSC_VELZ_P": (5.0, R32, f"vertical velocity P [1/s]; POSCONTROL_VEL_Z_P, {_PSC}"),
    "PSC_VELZ_I": (0.0, R32, f"vertical velocity I; {_PSC} (AC_PID_Basic, 0)"),
    "PSC_VELZ_D": (0.0, R32, f"vertical velocity D; {_PSC} (AC_PID_Basic, 0)"),
    "PSC_VELZ_IMAX": (1000.0, R32, f"vertical velocity I limit [cm/s/s]; POSCONTROL_VEL_Z_IMAX, {_PSC}"),
    "PSC_VELZ_FLTE": (5.0, R32, f"vertical velocity error filter [Hz]; POSCONTROL_VEL_Z_FILT_HZ, {_PSC}"),
    "PSC_VELZ_FLTD": (5.0, R32, f"vertical velocity D filter [Hz]; POSCONTROL_VEL_Z_FILT_D_HZ, {_PSC}"),
    "PSC_VELZ_FF": (0.0, R32, f"vertical velocity feed-forward; {_PSC}"),
    "PSC_ACCZ_P": (0.5, R32, f"vertical accel P [throttle per 1000 cm/s/s]; POSCONTROL_ACC_Z_P, {_PSC}"),
    "PSC_ACCZ_I": (1.0, R32, f"vertical accel I; POSCONTROL_ACC_Z_I, {_PSC}"),
    "PSC_ACCZ_D": (0.0, R32, f"vertical accel D; POSCONTROL_ACC_Z_D, {_PSC}"),
    "PSC_ACCZ_IMAX": (800.0, R32, f"vertical accel I limit [d%]; POSCONTROL_ACC_Z_IMAX, {_PSC}"),
    "PSC_ACCZ_FF": (0.0, R32, f"vertical accel feed-forward; {_PSC}"),
    "PSC_ACCZ_FLTT": (0.0, R32, f"vertical accel target filter [Hz] (0 off); {_PSC} constructor"),
    "PSC_ACCZ_FLTE": (20.0, R32, f"vertical accel error filter [Hz]; POSCONTROL_ACC_Z_FILT_HZ, {_PSC}"),
    "PSC_ACCZ_FLTD": (0.0, R32, f"vertical accel D filter [Hz] (0 off); {_PSC} constructor"),
    "PSC_ANGLE_MAX": (0.0, R32, f"lean angle limit of the position controller [deg], 0: ANGLE_MAX; {_PSC}"),
    "PSC_JERK_XY": (5.0, R32, f"horizontal shaping jerk [m/s/s/s]; POSCONTROL_JERK_XY, {_PSC}"),
    "PSC_JERK_Z": (5.0, R32, f"vertical shaping jerk [m/s/s/s]; POSCONTROL_JERK_Z, {_PSC}"),
    # waypoint navigation limits guided uses (pva_control_start)
    "WPNAV_SPEED": (1000.0, R32, f"horizontal speed limit [cm/s]; WPNAV_WP_SPEED, {_WPN}"),
    "WPNAV_SPEED_UP": (250.0, R32, f"climb speed limit [cm/s]; WPNAV_WP_SPEED_UP, {_WPN}"),
    "WPNAV_SPEED_DN": (150.0, R32, f"descent speed limit [cm/s]; WPNAV_WP_SPEED_DOWN, {_WPN}"),
    "WPNAV_ACCEL": (250.0, R32, f"horizontal acceleration limit [cm/s/s]; WPNAV_ACCELERATION, {_WPN}"),
    "WPNAV_ACCEL_Z": (100.0, R32, f"vertical acceleration limit [cm/s/s]; WPNAV_WP_ACCEL_Z_DEFAULT, {_WPN}"),
    "PILOT_ACCEL_Z": (250.0, I16, "pilot vertical acceleration [cm/s/s]; ArduCopter Parameters.cpp; "
                                  "not used by GUIDED (served because the vehicle has it)"),
    "WP_YAW_BEHAVIOR": (2.0, I8, "auto yaw without a yaw setpoint: 0 hold, 1-3 face the direction of "
                                 "travel; ArduCopter Parameters.cpp (WP_YAW_BEHAVIOR_DEFAULT)"),
    # attitude controller
    "ANGLE_MAX": (3000.0, I16, "lean angle limit [cdeg]; DEFAULT_ANGLE_MAX, ArduCopter Parameters.cpp"),
    "ATC_ANG_RLL_P": (4.5, R32, f"roll angle P [1/s]; AC_ATTITUDE_CONTROL_ANGLE_P, {_ATC}"),
    "ATC_ANG_PIT_P": (4.5, R32, f"pitch angle P [1/s]; AC_ATTITUDE_CONTROL_ANGLE_P, {_ATC}"),
    "ATC_ANG_YAW_P": (4.5, R32, f"yaw angle P [1/s]; AC_ATTITUDE_CONTROL_ANGLE_P, {_ATC}"),
    "ATC_ACCEL_R_MAX": (110000.0, R32, f"roll accel limit [cdeg/s/s]; AC_ATTITUDE_CONTROL_ACCEL_RP_MAX_DEFAULT_CDSS, {_ATC}"),
    "ATC_ACCEL_P_MAX": (110000.0, R32, f"pitch accel limit [cdeg/s/s]; AC_ATTITUDE_CONTROL_ACCEL_RP_MAX_DEFAULT_CDSS, {_ATC}"),
    "ATC_ACCEL_Y_MAX": (27000.0, R32, f"yaw accel limit [cdeg/s/s]; AC_ATTITUDE_CONTROL_ACCEL_Y_MAX_DEFAULT_CDSS, {_ATC}"),
    "ATC_RATE_R_MAX": (0.0, R32, f"roll rate limit [deg/s], 0 off; {_ATC}"),
    "ATC_RATE_P_MAX": (0.0, R32, f"pitch rate limit [deg/s], 0 off; {_ATC}"),
    "ATC_RATE_Y_MAX": (0.0, R32, f"yaw rate limit [deg/s], 0 off; {_ATC}"),
    "ATC_SLEW_YAW": (6000.0, R32, f"yaw target slew limit [cdeg/s]; AC_ATTITUDE_CONTROL_SLEW_YAW_DEFAULT_CDS, {_ATC}"),
    "ATC_INPUT_TC": (0.15, R32, f"attitude input time constant [s]; AC_ATTITUDE_CONTROL_INPUT_TC_DEFAULT, {_ATC}"),
    "ATC_RATE_FF_ENAB": (1.0, I8, f"body-frame rate feed-forward and input shaping; AC_ATTITUDE_CONTROL_RATE_BF_FF_DEFAULT, {_ATC}"),
    "ATC_ANGLE_BOOST": (1.0, I8, f"throttle boost with lean angle; {_ATC}"),
    "ATC_ANG_LIM_TC": (1.0, R32, f"altitude-hold lean limit time constant [s]; AC_ATTITUDE_CONTROL_ANGLE_LIMIT_TC_DEFAULT, {_ATC}"),
    "MOT_THST_HOVER": (MOT_THST_HOVER_DEFAULT, R32, "hover throttle [0-1]; AP_MOTORS_THST_HOVER_DEFAULT, AP_MotorsMulticopter.cpp"),
}
for _ax, _p, _i, _d, _fltt, _flte, _fltd in (("RLL", 0.135, 0.135, 0.0036, 20.0, 0.0, 20.0),
                                             ("PIT", 0.135, 0.135, 0.0036, 20.0, 0.0, 20.0),
                                             ("YAW", 0.180, 0.018, 0.0, 20.0, 2.5, 0.0)):
    PARAMS.update({
        f"ATC_RAT_{_ax}_P": (_p, R32, f"{_ax} rate P [1/(rad/s)]; {_RAT}"),
        f"ATC_RAT_{_ax}_I": (_i, R32, f"{_ax} rate I; {_RAT}"),
        f"ATC_RAT_{_ax}_D": (_d, R32, f"{_ax} rate D; {_RAT}"),
        f"ATC_RAT_{_ax}_IMAX": (0.5, R32, f"{_ax} rate I limit [normalised]; {_RAT}"),
        f"ATC_RAT_{_ax}_FF": (0.0, R32, f"{_ax} rate feed-forward; {_RAT}"),
        f"ATC_RAT_{_ax}_FLTT": (_fltt, R32, f"{_ax} rate target filter [Hz]; {_RAT}"),
        f"ATC_RAT_{_ax}_FLTE": (_flte, R32, f"{_ax} rate error filter [Hz]; {_RAT}"),
        f"ATC_RAT_{_ax}_FLTD": (_fltd, R32, f"{_ax} rate D filter [Hz]; {_RAT}"),
    })
del _ax, _p, _i, _d, _fltt, _flte, _fltd


def _neu_cm(v: Vec3) -> list[float]:
    return [v[0] * 100.0, v[1] * 100.0, -v[2] * 100.0]


def _ned_m(v) -> Vec3:
    return (v[0] * 0.01, v[1] * 0.01, -v[2] * 0.01)


class ArduCopterController(FlightController):
    """ArduCopter 4.5 GUIDED: position/velocity/acceleration shaping, PSC loops, ATC loops.

    The setpoint's fields select the sub-mode as GCS_Mavlink.cpp does (``setpoint_submode``);
    a change of sub-mode is ``pva_control_start`` (the position controller re-initialised
    to the current state, as ModeGuided::*_control_start does), a new setpoint in the same
    sub-mode only replaces the guided targets.  A setpoint ArduCopter would reject
    (position with acceleration and no velocity, or none at all) is ``init(true)``:
    VelAccel with zero targets (stop, then hold where it stopped).
    """

    name = "arducopter"
    PARAMS = PARAMS

    def __init__(self, params: Optional[Mapping[str, float]] = None, *, airframe: Optional[Airframe] = None,
                 yaw: float = 0.0):
        self._p_velxy = _PID2D()
        self._pid_velz = _PIDBasic()
        self._pid_accz = _PID()
        self._pid_rate = (_PID(), _PID(), _PID())
        super().__init__(params, airframe=airframe or arducopter_airframe(), yaw=yaw)
        self.submode: Optional[str] = None
        self._init_state(None)

    # parameters -----------------------------------------------------------------------------
    def _apply(self, name: str, value: float) -> None:
        g = self._values.get
        if name.startswith("PSC_VELXY_"):
            pid = self._p_velxy
            pid.kp, pid.ki, pid.kd, pid.ff = g("PSC_VELXY_P", 0), g("PSC_VELXY_I", 0), g("PSC_VELXY_D", 0), g("PSC_VELXY_FF", 0)
            pid.imax, pid.flt_e, pid.flt_d = g("PSC_VELXY_IMAX", 0), g("PSC_VELXY_FLTE", 0), g("PSC_VELXY_FLTD", 0)
        elif name.startswith("PSC_VELZ_"):
            pid = self._pid_velz
            pid.kp, pid.ki, pid.kd, pid.ff = g("PSC_VELZ_P", 0), g("PSC_VELZ_I", 0), g("PSC_VELZ_D", 0), g("PSC_VELZ_FF", 0)
            pid.imax, pid.flt_e, pid.flt_d = g("PSC_VELZ_IMAX", 0), g("PSC_VELZ_FLTE", 0), g("PSC_VELZ_FLTD", 0)
        elif name.startswith("PSC_ACCZ_"):
            pid = self._pid_accz
            pid.kp, pid.ki, pid.kd, pid.ff = g("PSC_ACCZ_P", 0), g("PSC_ACCZ_I", 0), g("PSC_ACCZ_D", 0), g("PSC_ACCZ_FF", 0)
            pid.imax = g("PSC_ACCZ_IMAX", 0)
            pid.flt_t, pid.flt_e, pid.flt_d = g("PSC_ACCZ_FLTT", 0), g("PSC_ACCZ_FLTE", 0), g("PSC_ACCZ_FLTD", 0)
        elif name.startswith("ATC_RAT_"):
            for pid, ax in zip(self._pid_rate, ("RLL", "PIT", "YAW")):
                k = f"ATC_RAT_{ax}_"
                pid.kp, pid.ki, pid.kd, pid.ff = g(k + "P", 0), g(k + "I", 0), g(k + "D", 0), g(k + "FF", 0)
                pid.imax, pid.flt_t, pid.flt_e, pid.flt_d = g(k + "IMAX", 0), g(k + "FLTT", 0), g(k + "FLTE", 0), g(k + "FLTD", 0)

    def _limits(self):
        """ModeGuided::pva_control_start -> set_max_speed_accel_xy/z, set_correction_speed_accel_xy/z
        (AC_PosControl.cpp), read live so that a PARAM_SET takes effect at the next step."""
        g = self._values
        speed_xy, accel_xy = g["WPNAV_SPEED"], g["WPNAV_ACCEL"]
        # set_max_speed_accel_xy: the jerk limit, capped by what the attitude loop can do.
        jerk_xy = g["PSC_JERK_XY"] * 100.0
        ff = g["ATC_RATE_FF_ENAB"] >= 0.5
        rate_max = min(g["ATC_RATE_R_MAX"], g["ATC_RATE_P_MAX"])
        if rate_max > 0.0 and ff:
            jerk_xy = min(jerk_xy, math.radians(rate_max) * GRAVITY_MSS_100)
        snap = min(math.radians(g["ATC_ACCEL_R_MAX"] * 0.01), math.radians(g["ATC_ACCEL_P_MAX"] * 0.01)) * GRAVITY_MSS_100
        if snap > 0.0 and ff:
            jerk_xy = min(0.5 * math.sqrt(accel_xy * snap), jerk_xy)
        # set_max_speed_accel_z: speed_down negative; jerk capped by the ACCZ PID's filters.
        down, up, accel_z = -abs(g["WPNAV_SPEED_DN"]), g["WPNAV_SPEED_UP"], g["WPNAV_ACCEL_Z"]
        jerk_z = g["PSC_JERK_Z"] * 100.0
        for hz in (g["PSC_ACCZ_FLTT"], g["PSC_ACCZ_FLTE"]):
            if hz > 0.0:
                jerk_z = min(jerk_z, min(GRAVITY_CMSS, accel_z) * (2.0 * math.pi * hz) / 5.0)
        return speed_xy, accel_xy, jerk_xy, down, up, accel_z, jerk_z

    # state ------------------------------------------------------------------------------------
    def _init_state(self, st) -> None:
        """AC_PosControl::init_xy_controller + init_z_controller and
        AC_AttitudeControl::relax_attitude_controllers, from the true state ``st``."""
        if st is None:
            pos, vel, att, rates, acc = (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, self.yaw0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
        else:
            pos, vel, att, rates, acc = st.position, st.velocity, st.attitude, st.rates, st.acceleration
        p, v = _neu_cm(pos), _neu_cm(vel)
        self._pos_target = list(p)
        self._vel_desired = list(v)
        self._vel_target = list(v)
        self._accel_desired = [0.0, 0.0, 0.0]
        self._accel_target = [0.0, 0.0, 0.0]
        self._limit_vector = [0.0, 0.0, 0.0]
        # init_z_controller: _accel_desired.z = constrain(measured, +-accel_max_z)
        accel_z = self._values["WPNAV_ACCEL_Z"]
        self._accel_desired[2] = _constrain(-acc[2] * 100.0, -accel_z, accel_z)
        self._accel_target[2] = self._accel_desired[2]
        self._p_velxy.reset()
        self._pid_velz.reset()
        self._pid_accz.reset()
        for pid in self._pid_rate:
            pid.reset()
        # xy I term from the current lean (init_xy_controller: set_integrator(_accel_target)),
        # here the lean of a body at rest: zero; throttle: the hover throttle (I term zero).
        self._throttle_in = self._values["MOT_THST_HOVER"]
        self._throttle_filt = self._throttle_in
        self._att_target = q_from_euler(*att)
        self._ang_vel_target = [0.0, 0.0, 0.0]
        self._ang_vel_body = list(rates)
        self._thrust_angle = 0.0
        self._thrust_error_angle = 0.0
        self._althold_lean_angle_max = math.pi / 2  # acos(0): the value it rests at on the ground
        self._yaw_target_cd = math.degrees(att[2]) * 100.0
        self._limit = {"roll": False, "pitch": False, "yaw": False, "thr_lo": False, "thr_hi": False}
        self._guided_pos = list(p)
        self._guided_vel = [0.0, 0.0, 0.0]
        self._guided_acc = [0.0, 0.0, 0.0]
        self._last_sp = None
        self._pos_err_xy, self._pos_err_z = (0.0, 0.0), 0.0
        self._pos_yaw_cd = None
        self._cos_tilt = math.cos(att[0]) * math.cos(att[1])
        self._dt = 0.0

    def _init_xy_from_lean(self, st) -> None:
        """init_xy_controller: _accel_target from the attitude target's lean
        (lean_angles_to_accel_xy), limited by the lean limit, and the velocity I term set to it."""
        r, p, _ = q_to_euler(self._att_target)
        y = st.attitude[2] if st is not None else self.yaw0
        c = max(math.cos(r) * math.cos(p), 0.1)
        ax = GRAVITY_CMSS * (-math.cos(y) * math.sin(p) * math.cos(r) - math.sin(y) * math.sin(r)) / c
        ay = GRAVITY_CMSS * (-math.sin(y) * math.sin(p) * math.cos(r) + math.cos(y) * math.sin(r)) / c
        angle_max = min(self._althold_lean_angle_max_cd(), self._lean_angle_max_cd())
        ax, ay, _ = _limit_length(ax, ay, GRAVITY_CMSS * math.tan(math.radians(angle_max * 0.01)))
        self._accel_target[0], self._accel_target[1] = ax, ay
        self._p_velxy.integrator = [ax, ay]

    def reset(self, state) -> None:
        self._init_state(state)
        self.yaw0 = state.attitude[2]
        self.submode = None

    @property
    def target(self) -> dict:
        """The position controller's kinematic target in NED SI: pos_target, vel_desired,
        accel_desired (the shaped path), vel_target and accel_target (after the loops)."""
        return {"position": _ned_m(self._pos_target), "velocity": _ned_m(self._vel_desired),
                "acceleration": _ned_m(self._accel_desired), "vel_target": _ned_m(self._vel_target),
                "accel_target": _ned_m(self._accel_target)}

    # the guided mode ----------------------------------------------------------------------------
    def _take_setpoint(self, sp, st) -> None:
        """The ModeGuided set_* call the setpoint's fields stand for (GCS_Mavlink.cpp)."""
        if sp is self._last_sp:
            return
        self._last_sp = sp
        sub = setpoint_submode(sp)
        if sub is None:  # init(true): velaccel_control_start with zero targets
            sub, pos, vel, acc = "VelAccel", None, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
        else:
            pos, vel, acc = sp.position, sp.velocity or (0.0, 0.0, 0.0), sp.acceleration or (0.0, 0.0, 0.0)
        if sub != self.submode:  # *_control_start -> pva_control_start
            keep = (self._throttle_in, self._throttle_filt, self._att_target, self._ang_vel_target,
                    self._althold_lean_angle_max, self._yaw_target_cd, [pid.integrator for pid in self._pid_rate],
                    self._pid_accz.integrator)
            self._init_state(st)
            (self._throttle_in, self._throttle_filt, self._att_target, self._ang_vel_target,
             self._althold_lean_angle_max, self._yaw_target_cd, ints, iz) = keep
            for pid, i in zip(self._pid_rate, ints):
                pid.integrator = i
            self._init_xy_from_lean(st)
            # init_z_controller: the accel I term continues the current throttle.
            self._pid_accz.integrator = (self._throttle_in - self._values["MOT_THST_HOVER"]) * 1000.0
            self._last_sp = sp
            self.submode = sub
        self._guided_pos = _neu_cm(pos) if pos is not None else [0.0, 0.0, 0.0]
        self._guided_vel = _neu_cm(vel) if sub in ("VelAccel", "PosVelAccel") else [0.0, 0.0, 0.0]
        self._guided_acc = _neu_cm(acc) if sub != "Pos" else [0.0, 0.0, 0.0]

    def _overspeed_gain(self, down, up) -> float:
        """AC_PosControl::calculate_overspeed_gain."""
        vz = self._vel_desired[2]
        if vz < down and down != 0.0:
            return POSCONTROL_OVERSPEED_GAIN_Z * vz / down
        if vz > up and up != 0.0:
            return POSCONTROL_OVERSPEED_GAIN_Z * vz / up
        return 1.0

    def _run_guided(self, dt, speed_xy, accel_xy, jerk_xy, down, up, accel_z, jerk_z) -> None:
        """ModeGuided::{pos,velaccel,accel,posvelaccel}_control_run: the input_* shaping step."""
        pt, vd, ad, lim = self._pos_target, self._vel_desired, self._accel_desired, self._limit_vector
        gp, gv, ga = self._guided_pos, self._guided_vel, self._guided_acc
        over = self._overspeed_gain(down, up)
        acc_max_z = accel_z * over
        jerk_max_z = jerk_z * over
        acc_min_z = -_constrain(acc_max_z, 0.0, POSCONTROL_ACCEL_Z_DOWN_MAX)
        pe_xy, ve_xy = self._pos_err_xy, self._p_velxy.error
        # update_pos_vel_accel_xy / update_pos_vel_accel: move the target on (all input_* do)
        pxy, vxy = [pt[0], pt[1]], [vd[0], vd[1]]
        update_pos_vel_accel_xy(pxy, vxy, ad, dt, lim, pe_xy, ve_xy)
        pt[0], pt[1], vd[0], vd[1] = pxy[0], pxy[1], vxy[0], vxy[1]
        pt[2], vd[2] = update_pos_vel_accel(pt[2], vd[2], ad[2], dt, lim[2], self._pos_err_z, self._pid_velz.error)
        sub = self.submode
        if sub == "Pos":  # AC_PosControl::input_pos_xyz
            d = (gp[0] - pt[0], gp[1] - pt[1], gp[2] - pt[2])
            vmax_xy = vmax_z = 0.0
            n = math.sqrt(_dot(d, d))
            if n > 0.0:
                u = tuple(c / n for c in d)
                vmax = kinematic_limit(u, speed_xy, up, down)
                vmax_xy = vmax * math.hypot(u[0], u[1])
                vmax_z = abs(vmax * u[2])
            ad[0], ad[1] = shape_pos_vel_accel_xy(gp[0], gp[1], 0.0, 0.0, 0.0, 0.0, pt[0], pt[1], vd[0], vd[1],
                                                  ad[0], ad[1], vmax_xy, accel_xy, jerk_xy, dt, False)
            ad[2] = shape_pos_vel_accel(gp[2], 0.0, 0.0, pt[2], vd[2], ad[2], -vmax_z, vmax_z, acc_min_z,
                                        acc_max_z, jerk_max_z, dt, False)
        elif sub == "PosVelAccel":  # input_pos_vel_accel_xy / _z (the guided target moves on too)
            ad[0], ad[1] = shape_pos_vel_accel_xy(gp[0], gp[1], gv[0], gv[1], ga[0], ga[1], pt[0], pt[1],
                                                  vd[0], vd[1], ad[0], ad[1], speed_xy, accel_xy, jerk_xy, dt, False)
            ad[2] = shape_pos_vel_accel(gp[2], gv[2], ga[2], pt[2], vd[2], ad[2], down, up, acc_min_z, acc_max_z,
                                        jerk_max_z, dt, False)
            gxy, gvxy = [gp[0], gp[1]], [gv[0], gv[1]]
            update_pos_vel_accel_xy(gxy, gvxy, ga, dt, (0.0, 0.0), (0.0, 0.0), (0.0, 0.0))
            gp[0], gp[1], gv[0], gv[1] = gxy[0], gxy[1], gvxy[0], gvxy[1]
            gp[2], gv[2] = update_pos_vel_accel(gp[2], gv[2], ga[2], dt, 0.0, 0.0, 0.0)
        elif sub == "VelAccel":  # input_vel_accel_xy / input_vel_accel_z
            ad[0], ad[1] = shape_vel_accel_xy(gv[0], gv[1], ga[0], ga[1], vd[0], vd[1], ad[0], ad[1],
                                              accel_xy, jerk_xy, dt, False)
            ad[2] = shape_vel_accel(gv[2], ga[2], vd[2], ad[2], acc_min_z, acc_max_z, jerk_max_z, dt, False)
            gv[0] += ga[0] * dt
            gv[1] += ga[1] * dt
            gv[2] += ga[2] * dt
        elif sub == "Accel":  # input_accel_xy / input_accel_z
            ad[0], ad[1] = shape_accel_xy(ga[0], ga[1], ad[0], ad[1], jerk_xy, dt)
            ad[2] = shape_accel(ga[2], ad[2], jerk_max_z, dt)

    # the position controller --------------------------------------------------------------------
    def _update_xy(self, dt, st, speed_xy, accel_xy) -> None:
        """AC_PosControl::update_xy_controller."""
        g = self._values
        pos, vel = _neu_cm(st.position), _neu_cm(st.velocity)
        pt, vd, ad = self._pos_target, self._vel_desired, self._accel_desired
        # AC_P_2D::update_all with set_limits(speed, accel): error limited, target moved with it
        kp = g["PSC_POSXY_P"]
        err_max = inv_sqrt_controller(speed_xy, kp, accel_xy)
        ex, ey, lim = _limit_length(pt[0] - pos[0], pt[1] - pos[1], err_max)
        if lim:
            pt[0], pt[1] = pos[0] + ex, pos[1] + ey
        self._pos_err_xy = (ex, ey)
        vx, vy = sqrt_controller_2d(ex, ey, kp, accel_xy, dt)
        self._vel_target[0], self._vel_target[1] = vx + vd[0], vy + vd[1]
        ax, ay = self._p_velxy.update_all(self._vel_target[0], self._vel_target[1], vel[0], vel[1], dt,
                                          self._limit_vector)
        ax += ad[0]
        ay += ad[1]
        # acceleration limit from the lean angle limits
        angle_max = min(self._althold_lean_angle_max_cd(), self._lean_angle_max_cd())
        accel_max = GRAVITY_CMSS * math.tan(math.radians(angle_max * 0.01))
        self._limit_vector[0], self._limit_vector[1] = ax, ay
        ax, ay, limited = limit_accel_xy(vd[0], vd[1], ax, ay, accel_max)
        if not limited:
            self._limit_vector[0] = self._limit_vector[1] = 0.0
        self._accel_target[0], self._accel_target[1] = ax, ay
        self._calculate_yaw(speed_xy)

    def _calculate_yaw(self, speed_xy) -> None:
        """AC_PosControl::calculate_yaw_and_rate_yaw: heading of the desired velocity (the
        yaw AutoYaw's LOOK_AT_NEXT_WP flies in guided), when faster than 5% of the limit."""
        vx, vy = self._vel_desired[0], self._vel_desired[1]
        if math.hypot(vx, vy) > speed_xy * 0.05:
            self._pos_yaw_cd = math.degrees(math.atan2(vy, vx)) * 100.0
        else:
            self._pos_yaw_cd = None

    def _update_z(self, dt, st, down, up, accel_z) -> None:
        """AC_PosControl::update_z_controller: position sqrt P, velocity PID, accel PID -> throttle."""
        g = self._values
        pos, vel = _neu_cm(st.position), _neu_cm(st.velocity)
        pt = self._pos_target
        kp = g["PSC_POSZ_P"]
        # AC_P_1D::update_all with set_limits(-speed_down, speed_up, accel)
        err = pt[2] - pos[2]
        emin, emax = inv_sqrt_controller(down, kp, accel_z), inv_sqrt_controller(up, kp, accel_z)
        if emin < 0.0 and err < emin:
            err = emin
            pt[2] = pos[2] + err
        elif emax > 0.0 and err > emax:
            err = emax
            pt[2] = pos[2] + err
        self._pos_err_z = err
        self._vel_target[2] = sqrt_controller(err, kp, accel_z, dt) + self._vel_desired[2]
        lim = self._limit
        self._accel_target[2] = self._pid_velz.update_all(self._vel_target[2], vel[2], dt, lim["thr_lo"], lim["thr_hi"])
        self._accel_target[2] += self._accel_desired[2]
        z_accel_meas = -st.acceleration[2] * 100.0
        hover = g["MOT_THST_HOVER"]
        pid = self._pid_accz
        if hover * 1000.0 > pid.imax:  # "ensure imax is always large enough to overpower hover throttle"
            pid.imax = hover * 1000.0
        thr = pid.update_all(self._accel_target[2], z_accel_meas, dt, lim["thr_lo"] or lim["thr_hi"]) * 0.001
        thr += pid.get_ff() * 0.001
        thr += hover
        self._set_throttle_out(dt, thr)
        self._limit_vector[2] = 1.0 if lim["thr_hi"] else -1.0 if lim["thr_lo"] else 0.0

    def _lean_angle_max_cd(self) -> float:
        """AC_PosControl::get_lean_angle_max_cd: PSC_ANGLE_MAX [deg] if set, else ANGLE_MAX [cdeg]."""
        if self._values["PSC_ANGLE_MAX"] > 0.0:
            return self._values["PSC_ANGLE_MAX"] * 100.0
        return self._values["ANGLE_MAX"]

    def _althold_lean_angle_max_cd(self) -> float:
        """AC_AttitudeControl::get_althold_lean_angle_max_cd."""
        return max(math.degrees(self._althold_lean_angle_max), AC_ATTITUDE_CONTROL_ANGLE_LIMIT_MIN) * 100.0

    def _set_throttle_out(self, dt, throttle_in) -> None:
        """AC_AttitudeControl_Multi::set_throttle_out (with angle boost) and the motors'
        throttle low-pass filter (AP_MotorsMulticopter::update_throttle_filter, 2 Hz)."""
        g = self._values
        self._throttle_in = throttle_in
        # update_althold_lean_angle_max (get_throttle_thrust_max() = 1: no battery sag modelled)
        target = math.acos(_constrain(throttle_in / AC_ATTITUDE_CONTROL_ANGLE_LIMIT_THROTTLE_MAX, 0.0, 1.0))
        self._althold_lean_angle_max += (dt / (dt + g["ATC_ANG_LIM_TC"])) * (target - self._althold_lean_angle_max)
        out = throttle_in
        if g["ATC_ANGLE_BOOST"] >= 0.5:  # get_throttle_boosted
            inverted = _constrain(10.0 * self._cos_tilt, 0.0, 1.0)
            boost = 1.0 / _constrain(math.cos(self._thrust_angle), 0.1, 1.0)
            out = throttle_in * inverted * boost
        self._throttle_filt += _alpha(dt, POSCONTROL_THROTTLE_CUTOFF_FREQ_HZ) * (out - self._throttle_filt)
        self._throttle_filt = _constrain(self._throttle_filt, 0.0, 1.0)

    # the attitude controller --------------------------------------------------------------------
    def _input_thrust_vector_heading(self, dt, thrust, heading, heading_rate) -> None:
        """AC_AttitudeControl::input_thrust_vector_heading (rate feed-forward enabled path)."""
        g = self._values
        slew = g["ATC_SLEW_YAW"] * 0.01
        if g["ATC_RATE_Y_MAX"] > 0.0:
            slew = min(g["ATC_RATE_Y_MAX"], slew)
        slew_rads = math.radians(slew)
        heading_rate = _constrain(heading_rate, -slew_rads, slew_rads)
        # update_attitude_target: integrate the target angular velocity
        self._att_target = q_norm(q_mul(self._att_target, q_from_axis_angle(tuple(c * dt for c in self._ang_vel_target))))
        desired = attitude_from_thrust_vector(thrust, heading)
        if g["ATC_RATE_FF_ENAB"] >= 0.5:
            _, err, _, _ = thrust_vector_rotation_angles(desired, self._att_target)
            tc = g["ATC_INPUT_TC"]
            acc = (math.radians(g["ATC_ACCEL_R_MAX"] * 0.01), math.radians(g["ATC_ACCEL_P_MAX"] * 0.01),
                   math.radians(g["ATC_ACCEL_Y_MAX"] * 0.01))
            w = self._ang_vel_target
            w[0] = self._input_shaping_angle(err[0], tc, acc[0], w[0], 0.0, 0.0, dt)
            w[1] = self._input_shaping_angle(err[1], tc, acc[1], w[1], 0.0, 0.0, dt)
            w[2] = self._input_shaping_angle(err[2], tc, acc[2], w[2], heading_rate, slew_rads, dt)
            self._ang_vel_limit(w, g["ATC_RATE_R_MAX"], g["ATC_RATE_P_MAX"], slew)
        else:
            self._att_target = desired
            self._ang_vel_target = [0.0, 0.0, 0.0]

    @staticmethod
    def _input_shaping_angle(error, input_tc, accel_max, target_ang_vel, desired_ang_vel, max_ang_vel, dt):
        """AC_AttitudeControl::input_shaping_angle -> input_shaping_ang_vel (input_tc 0)."""
        desired_ang_vel += sqrt_controller(error, 1.0 / max(input_tc, 0.01), accel_max, dt)
        if max_ang_vel > 0.0:
            desired_ang_vel = _constrain(desired_ang_vel, -max_ang_vel, max_ang_vel)
        if accel_max > 0.0:
            d = accel_max * dt
            return _constrain(desired_ang_vel, target_ang_vel - d, target_ang_vel + d)
        return desired_ang_vel

    @staticmethod
    def _ang_vel_limit(w, r_max_deg, p_max_deg, y_max_deg) -> None:
        """AC_AttitudeControl::ang_vel_limit (0: no limit on that axis)."""
        if r_max_deg > 0.0 or p_max_deg > 0.0:
            if r_max_deg > 0.0 and p_max_deg > 0.0:  # the ellipse of the roll/pitch limits
                r, p = math.radians(r_max_deg), math.radians(p_max_deg)
                s = math.hypot(w[0] / r, w[1] / p)
                if s > 1.0:
                    w[0] /= s
                    w[1] /= s
            elif r_max_deg > 0.0:
                w[0] = _constrain(w[0], -math.radians(r_max_deg), math.radians(r_max_deg))
            else:
                w[1] = _constrain(w[1], -math.radians(p_max_deg), math.radians(p_max_deg))
        if y_max_deg > 0.0:
            w[2] = _constrain(w[2], -math.radians(y_max_deg), math.radians(y_max_deg))

    def _attitude_controller_run_quat(self, st) -> None:
        """AC_AttitudeControl::attitude_controller_run_quat + update_ang_vel_target_from_att_error."""
        g = self._values
        body = q_from_euler(*st.attitude)
        corr, err, self._thrust_angle, self._thrust_error_angle = thrust_vector_rotation_angles(self._att_target, body)
        err = list(err)
        # thrust_heading_rotation_angles: limit the yaw error to what the yaw P can use linearly
        kpy = g["ATC_ANG_YAW_P"]
        if kpy != 0.0 and abs(err[2]) > AC_ATTITUDE_ACCEL_Y_CONTROLLER_MAX_RADSS / kpy:
            lim = AC_ATTITUDE_ACCEL_Y_CONTROLLER_MAX_RADSS / kpy
            err[2] = _constrain(_wrap_pi(err[2]), -lim, lim)
            self._att_target = q_mul(q_mul(body, corr), q_from_axis_angle((0.0, 0.0, err[2])))
        # update_ang_vel_target_from_att_error (sqrt controllers with half the accel limits)
        rate = [0.0, 0.0, 0.0]
        for i, (kp_name, acc_name, lo, hi) in enumerate((
                ("ATC_ANG_RLL_P", "ATC_ACCEL_R_MAX", AC_ATTITUDE_ACCEL_RP_CONTROLLER_MIN_RADSS, AC_ATTITUDE_ACCEL_RP_CONTROLLER_MAX_RADSS),
                ("ATC_ANG_PIT_P", "ATC_ACCEL_P_MAX", AC_ATTITUDE_ACCEL_RP_CONTROLLER_MIN_RADSS, AC_ATTITUDE_ACCEL_RP_CONTROLLER_MAX_RADSS),
                ("ATC_ANG_YAW_P", "ATC_ACCEL_Y_MAX", AC_ATTITUDE_ACCEL_Y_CONTROLLER_MIN_RADSS, AC_ATTITUDE_ACCEL_Y_CONTROLLER_MAX_RADSS))):
            kp = g[kp_name]
            acc = math.radians(g[acc_name] * 0.01)
            if acc != 0.0:
                rate[i] = sqrt_controller(err[i], kp, _constrain(acc / 2.0, lo, hi), self._dt)
            else:
                rate[i] = kp * err[i]
        self._ang_vel_limit(rate, g["ATC_RATE_R_MAX"], g["ATC_RATE_P_MAX"], g["ATC_RATE_Y_MAX"])
        # feed-forward of the target angular velocity, rotated into the body frame
        ff = q_rot(q_mul(q_inv(body), self._att_target), self._ang_vel_target)
        gyro_z = st.rates[2]
        te = self._thrust_error_angle
        if te > AC_ATTITUDE_THRUST_ERROR_ANGLE * 2.0:
            rate[2] = gyro_z
        elif te > AC_ATTITUDE_THRUST_ERROR_ANGLE:
            k = 1.0 - (te - AC_ATTITUDE_THRUST_ERROR_ANGLE) / AC_ATTITUDE_THRUST_ERROR_ANGLE
            rate[0] += ff[0] * k
            rate[1] += ff[1] * k
            rate[2] += ff[2]
            rate[2] = gyro_z * (1.0 - k) + rate[2] * k
        else:
            rate = [rate[i] + ff[i] for i in range(3)]
        self._ang_vel_body = rate

    def _rate_controller_run(self, dt, st) -> list[float]:
        """AC_AttitudeControl_Multi::rate_controller_run: three AC_PIDs, outputs normalised."""
        lim = self._limit
        out = []
        for i, key in enumerate(("roll", "pitch", "yaw")):
            pid = self._pid_rate[i]
            u = pid.update_all(self._ang_vel_body[i], st.rates[i], dt, lim[key]) + pid.get_ff()
            out.append(u)
        return out

    # one step -----------------------------------------------------------------------------------
    def update(self, dt, sp, st) -> Command:
        self._dt = dt
        ph, th, _ = st.attitude
        self._cos_tilt = math.cos(ph) * math.cos(th)
        self._take_setpoint(sp, st)
        speed_xy, accel_xy, jerk_xy, down, up, accel_z, jerk_z = self._limits()
        self._run_guided(dt, speed_xy, accel_xy, jerk_xy, down, up, accel_z, jerk_z)
        self._update_xy(dt, st, speed_xy, accel_xy)
        self._update_z(dt, st, down, up, accel_z)
        # heading: a yaw setpoint is a fixed heading (set_yaw_state); without one, AutoYaw's
        # default in guided (WP_YAW_BEHAVIOR) looks along the path, else holds.
        if sp.yaw is not None:
            self._yaw_target_cd = math.degrees(sp.yaw) * 100.0
        elif self._values["WP_YAW_BEHAVIOR"] >= 1 and self._pos_yaw_cd is not None:
            self._yaw_target_cd = self._pos_yaw_cd
        # get_thrust_vector: horizontal accel target, vertical = -g (NED), in cm/s/s
        thrust_vec = (self._accel_target[0], self._accel_target[1], -GRAVITY_CMSS)
        self._input_thrust_vector_heading(dt, thrust_vec, math.radians(self._yaw_target_cd * 0.01), 0.0)
        self._attitude_controller_run_quat(st)
        u = self._rate_controller_run(dt, st)
        # motors: per-axis clipping, limit flags for the integrators (AP_Motors limit.*)
        un = tuple(_constrain(c, -1.0, 1.0) for c in u)
        self._limit["roll"], self._limit["pitch"], self._limit["yaw"] = (abs(c) >= 1.0 for c in u)
        thr = self._throttle_filt
        self._limit["thr_hi"] = thr >= 1.0
        self._limit["thr_lo"] = thr <= 0.0
        af = self.airframe
        thrust = thr * af.max_thrust
        torque = (un[0] * af.max_torque[0], un[1] * af.max_torque[1], un[2] * af.max_torque[2])
        a = self._accel_target
        return Command(thrust, torque, (a[0] * 0.01, a[1] * 0.01, -a[2] * 0.01), q_to_euler(self._att_target),
                       _ned_m(self._vel_target), thr, un)


GRAVITY_MSS_100 = GRAVITY * 100.0  # GRAVITY_MSS * 100.0 in set_max_speed_accel_xy
AIRFRAME = arducopter_airframe()  # what make_plant("arducopter") builds the rigid body of
