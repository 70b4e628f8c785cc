"""``ArduCopterController``: ArduCopter 4.5 GUIDED (mode_guided.cpp) with AC_PosControl's
shaping and loops, AC_AttitudeControl's input shaping, attitude and rate loops and the
motors' throttle filter, converting NED SI to ArduPilot's NEU cm and back
(docs/mock_arducopter.md; the package's docstring lists the sources piece by piece).
``AIRFRAME`` is defined here because ``dynamics.make_plant`` reads a controller's airframe
from the controller's own module.

This module never imports mavguard nor pymavlink.
"""

from __future__ import annotations

import math
from typing import Mapping, Optional

from ..controller import GRAVITY, Airframe, Command, FlightController
from .airframe import arducopter_airframe
from .attitude import (_dot, attitude_from_thrust_vector, q_from_axis_angle, q_from_euler, q_inv, q_mul, q_norm,
                       q_rot, q_to_euler, thrust_vector_rotation_angles)
from .control import (Vec3, _alpha, _constrain, _limit_length, _wrap_pi, inv_sqrt_controller, kinematic_limit,
                      limit_accel_xy, shape_accel, shape_accel_xy, shape_pos_vel_accel, shape_pos_vel_accel_xy,
                      shape_vel_accel, shape_vel_accel_xy, sqrt_controller, sqrt_controller_2d,
                      update_pos_vel_accel, update_pos_vel_accel_xy)
from .params import (AC_ATTITUDE_ACCEL_RP_CONTROLLER_MAX_RADSS, AC_ATTITUDE_ACCEL_RP_CONTROLLER_MIN_RADSS,
                     AC_ATTITUDE_ACCEL_Y_CONTROLLER_MAX_RADSS, AC_ATTITUDE_ACCEL_Y_CONTROLLER_MIN_RADSS,
                     AC_ATTITUDE_CONTROL_ANGLE_LIMIT_MIN, AC_ATTITUDE_CONTROL_ANGLE_LIMIT_THROTTLE_MAX,
                     AC_ATTITUDE_THRUST_ERROR_ANGLE, GRAVITY_CMSS, PARAMS, POSCONTROL_ACCEL_Z_DOWN_MAX,
                     POSCONTROL_OVERSPEED_GAIN_Z, POSCONTROL_THROTTLE_CUTOFF_FREQ_HZ)
from .pid import _PID, _PID2D, _PIDBasic
from .typemask import setpoint_submode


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
