"""Quaternions (AP_Math/quaternion.cpp) and AC_AttitudeControl.cpp's thrust-vector
geometry, ``attitude_from_thrust_vector`` and ``thrust_vector_rotation_angles``
(docs/mock_arducopter.md, section 4).  The attitude controller's input shaping, attitude
and rate loops keep state: they are ``ArduCopterController``'s methods (copter.py).

This module never imports mavguard nor pymavlink.
"""

from __future__ import annotations

import math

from .control import _constrain, _wrap_pi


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
