"""AP_Math/control.cpp (and AP_Math.cpp's ``calc_lowpass_alpha_dt``): the sqrt
controller and its inverse, the jerk-limited shaping of a position, velocity and
acceleration target, the kinematic limits (docs/mock_arducopter.md, section 2).  Pure
functions, in whatever units the caller keeps (the controller: ArduPilot's cm).

This module never imports mavguard nor pymavlink.
"""

from __future__ import annotations

import math


Vec3 = tuple[float, float, float]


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
