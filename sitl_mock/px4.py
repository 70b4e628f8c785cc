"""PX4 v1.14's multicopter controller: position, velocity, attitude and rate loops.

Written from PX4-Autopilot's sources (v1.14 structure; file and function cited at each
step, and in docs/mock_px4.md):

1. ``mavlink_receiver.cpp`` ``handle_message_set_position_target_local_ned``: every
   field whose type_mask bit is set becomes NaN in the trajectory_setpoint.  Here an
   absent ``Setpoint`` field (None) is that NaN.
2. ``mc_pos_control/PositionControl/PositionControl.cpp`` ``_positionControl``:
   vel_sp = MPC_XY_P/MPC_Z_P (p_sp - p) + v_ff (NaN parts drop out,
   ``_addIfNotNanVector``); horizontal limit MPC_XY_VEL_MAX by
   ``ControlMath::constrainXY`` (the position part has priority over the feed-forward),
   vertical limits -MPC_Z_VEL_MAX_UP .. MPC_Z_VEL_MAX_DN.
3. ``_velocityControl``: acc_sp = P (vel_sp - v) + I_int - D v' (+ acceleration
   feed-forward; NaN terms drop out), then ``_accelerationControl``; vertical
   anti-windup (freeze when the thrust is at MPC_THR_MIN/MPC_THR_MAX and the error
   would push further), vertical-thrust priority keeping MPC_THR_XY_MARG for the
   horizontal, horizontal saturation to sqrt(T_max^2 - T_z^2), tracking anti-windup
   (gain 2 / MPC_XY_VEL_P_ACC) on the horizontal integrator, |I_z| <= g.
4. ``_accelerationControl``: body_z from (-a_x, -a_y, g), tilt-limited to
   MPC_TILTMAX_AIR by ``ControlMath::limitTilt``; collective thrust
   (a_z MPC_THR_HOVER / g - MPC_THR_HOVER) / cos(tilt), at most -MPC_THR_MIN.
5. ``MulticopterPositionControl.cpp`` ``Run``: the xy integrator is reset while
   neither an xy position nor an xy velocity is commanded; an input with an axis that
   has no setpoint at all (``PositionControl::_inputValid``) is replaced by the
   failsafe setpoint (``generateFailsafeSetpoint``: zero velocity).  The velocity
   derivative v' is the derivative of the velocity low-passed at MPC_VELD_LP.
6. ``ControlMath::thrustToAttitude`` / ``bodyzToAttitude``: attitude setpoint from the
   thrust vector and the yaw setpoint (NaN: the current heading, ``PositionControl::update``).
7. ``mc_att_control/AttitudeControl/AttitudeControl.cpp`` ``update``: reduced
   (tilt-only) attitude first, yaw mixed in with MC_YAW_WEIGHT, quaternion error
   times (MC_ROLL_P, MC_PITCH_P, MC_YAW_P / MC_YAW_WEIGHT), yaw-rate feed-forward,
   limits MC_ROLLRATE_MAX, MC_PITCHRATE_MAX, MC_YAWRATE_MAX.
8. ``mc_rate_control/RateControl/RateControl.cpp`` ``update`` / ``updateIntegral``:
   torque = K (P e + I_int - D w' + FF w_sp) per axis, the integrator frozen in the
   direction the allocation saturated, the I-factor 1 - (e / 400 deg/s)^2, limits
   MC_RR_INT_LIM, MC_PR_INT_LIM, MC_YR_INT_LIM.  w' is the gyro derivative low-passed
   at IMU_DGYRO_CUTOFF (``sensors/vehicle_angular_velocity``).
9. Allocation (simplified): normalised torque clipped to [-1, 1] per axis and the
   collective thrust to [0, 1]; a clip sets that axis's saturation flag for the next
   step's rate integrator, as ``control_allocator`` reports it.

Rates: PX4 runs the position loop at the estimator rate (~100 Hz, EKF2), the attitude
loop on every attitude estimate and the rate loop at the gyro rate (IMU_GYRO_RATEMAX,
400 Hz).  Here all three run at the plant rate (500 Hz, one ``update`` per plant
step).  Acceptable: the loop bandwidths (position ~1 rad/s, attitude 6.5 rad/s, rate
~25 rad/s) are far below all of those rates, so the difference is a few ms of
sampling delay.  Not modelled: the EKF (the true state is used), the hover-thrust
estimator (MPC_USE_HTE; MPC_THR_HOVER is exact for ``AIRFRAME``), the takeoff ramp and
land detector (the mock vehicle does takeoff/landing), the velocity low-pass/notch
filters (MPC_VEL_LP/NF off), motor dynamics and the mixer's desaturation.

This module never imports mavguard.
"""

from __future__ import annotations

import math
from typing import Mapping, Optional

from .controller import (GRAVITY, MAV_PARAM_TYPE_REAL32 as REAL32, Airframe, Command,
                         FlightController, Vec3)

NAN = float("nan")
_DEG = math.pi / 180.0

# --------------------------------------------------------------------------------------
# The airframe: PX4's Gazebo x500 (PX4-gazebo-models models/x500_base/model.sdf and
# models/x500/model.sdf; airframe ROMFS/px4fmu_common/init.d-posix/airframes/4001_gz_x500)
# --------------------------------------------------------------------------------------
X500_MASS = 2.0  # [kg] base_link <mass>
X500_INERTIA = (0.02166666666666667, 0.02166666666666667, 0.04000000000000001)  # [kg m^2] <ixx> <iyy> <izz>
X500_ARM = 0.174  # [m] rotor <pose> x and y offsets (+-0.174, +-0.174): quad X
X500_KM = 0.016  # [m] <momentConstant>: rotor drag torque = KM x rotor thrust
HOVER_THRUST_DEFAULT = 0.5  # MPC_THR_HOVER default (mc_pos_control params)
# Maximum thrust per motor: chosen so that MPC_THR_HOVER's default holds the mass,
# m g = 4 T_m x 0.5, i.e. T_m = 9.807 N (the gz x500 motors give 8.55 N,
# motorConstant 8.54858e-06 x maxRotVelocity 1000^2; with its non-linear motor map its
# airframe file sets MPC_THR_HOVER 0.60).  Thrust is linear in the command here.
X500_MOTOR_THRUST = X500_MASS * GRAVITY / (4.0 * HOVER_THRUST_DEFAULT)  # [N]
X500_MAX_THRUST = 4.0 * X500_MOTOR_THRUST  # [N] collective thrust at normalised 1
# Normalised torque: PX4's control allocator scales its mixer so that for a symmetric
# quad X a roll/pitch torque of 1 moves every motor by 1/sqrt(2) and a yaw torque of 1
# moves every motor by 1 (ControlAllocationPseudoInverse::updateControlAllocationMatrixScale:
# roll/pitch scale sqrt(max(|col0|^2, |col1|^2) / (n/2)), yaw scale max(col2)).  The
# torque at normalised 1 is therefore 4 T_m l / sqrt(2) (roll, pitch; l = X500_ARM) and
# 4 T_m KM (yaw).  The default rate gains are tuned against this scale.  Where the
# motors can deliver it depends on the collective thrust (at hover 0.5 the roll/pitch
# torque saturates the motors at normalised 1/sqrt(2), yaw at 0.5); the allocator's
# saturation is approximated by the clip of the normalised torque to [-1, 1].
X500_MAX_TORQUE = (4.0 * X500_MOTOR_THRUST * X500_ARM / math.sqrt(2.0),
                   4.0 * X500_MOTOR_THRUST * X500_ARM / math.sqrt(2.0),
                   4.0 * X500_MOTOR_THRUST * X500_KM)  # [N m]

AIRFRAME = Airframe(X500_MASS, X500_INERTIA, X500_MAX_THRUST, X500_MAX_TORQUE, name="PX4 gz x500")

_POS = "mc_pos_control (multicopter_position_control_*_params / mc_pos_control_params.c)"
_ATT = "mc_att_control_params.c"
_RATE = "mc_rate_control_params.c"


def _p(default, doc):
    return (float(default), REAL32, doc)


class Px4Controller(FlightController):
    """PX4 v1.14 multicopter position + attitude + rate control (see the module docstring)."""

    name = "px4"
    PARAMS: dict[str, tuple[float, int, str]] = {
        # position / velocity (mc_pos_control)
        "MPC_XY_P": _p(0.95, f"horizontal position P [1/s]; {_POS}"),
        "MPC_Z_P": _p(1.0, f"vertical position P [1/s]; {_POS}"),
        "MPC_XY_VEL_P_ACC": _p(1.8, f"horizontal velocity P [m/s^2 per m/s]; {_POS}"),
        "MPC_XY_VEL_I_ACC": _p(0.4, f"horizontal velocity I [m/s^2 per m]; {_POS}"),
        "MPC_XY_VEL_D_ACC": _p(0.2, f"horizontal velocity D [m/s^2 per m/s^2]; {_POS}"),
        "MPC_Z_VEL_P_ACC": _p(4.0, f"vertical velocity P [m/s^2 per m/s]; {_POS}"),
        "MPC_Z_VEL_I_ACC": _p(2.0, f"vertical velocity I [m/s^2 per m]; {_POS}"),
        "MPC_Z_VEL_D_ACC": _p(0.0, f"vertical velocity D [m/s^2 per m/s^2]; {_POS}"),
        "MPC_XY_VEL_MAX": _p(12.0, f"maximum horizontal velocity [m/s]; {_POS}"),
        "MPC_Z_VEL_MAX_UP": _p(3.0, f"maximum ascent velocity [m/s]; {_POS}"),
        "MPC_Z_VEL_MAX_DN": _p(1.5, f"maximum descent velocity [m/s]; {_POS}"),
        "MPC_TILTMAX_AIR": _p(45.0, f"maximum tilt in air [deg]; {_POS}"),
        "MPC_THR_HOVER": _p(HOVER_THRUST_DEFAULT, f"hover thrust [norm]; {_POS}"),
        "MPC_THR_MIN": _p(0.12, f"minimum collective thrust [norm]; {_POS}"),
        "MPC_THR_MAX": _p(1.0, f"maximum collective thrust [norm]; {_POS}"),
        "MPC_THR_XY_MARG": _p(0.3, f"horizontal thrust margin kept when vertical thrust saturates [norm]; {_POS}"),
        "MPC_VELD_LP": _p(5.0, f"low-pass cutoff of the velocity derivative (D term) [Hz]; {_POS}"),
        # attitude (mc_att_control)
        "MC_ROLL_P": _p(6.5, f"roll attitude P [1/s]; {_ATT}"),
        "MC_PITCH_P": _p(6.5, f"pitch attitude P [1/s]; {_ATT}"),
        "MC_YAW_P": _p(2.8, f"yaw attitude P [1/s]; {_ATT}"),
        "MC_YAW_WEIGHT": _p(0.4, f"yaw weight against roll/pitch in the attitude error [0..1]; {_ATT}"),
        "MC_ROLLRATE_MAX": _p(220.0, f"maximum roll rate [deg/s]; {_ATT}"),
        "MC_PITCHRATE_MAX": _p(220.0, f"maximum pitch rate [deg/s]; {_ATT}"),
        "MC_YAWRATE_MAX": _p(200.0, f"maximum yaw rate [deg/s]; {_ATT}"),
        # rates (mc_rate_control)
        "MC_ROLLRATE_P": _p(0.15, f"roll rate P [norm torque per rad/s]; {_RATE}"),
        "MC_ROLLRATE_I": _p(0.2, f"roll rate I; {_RATE}"),
        "MC_ROLLRATE_D": _p(0.003, f"roll rate D; {_RATE}"),
        "MC_ROLLRATE_FF": _p(0.0, f"roll rate feed-forward; {_RATE}"),
        "MC_ROLLRATE_K": _p(1.0, f"roll rate controller gain K (scales P, I, D, FF); {_RATE}"),
        "MC_RR_INT_LIM": _p(0.30, f"roll rate integrator limit [norm]; {_RATE}"),
        "MC_PITCHRATE_P": _p(0.15, f"pitch rate P; {_RATE}"),
        "MC_PITCHRATE_I": _p(0.2, f"pitch rate I; {_RATE}"),
        "MC_PITCHRATE_D": _p(0.003, f"pitch rate D; {_RATE}"),
        "MC_PITCHRATE_FF": _p(0.0, f"pitch rate feed-forward; {_RATE}"),
        "MC_PITCHRATE_K": _p(1.0, f"pitch rate controller gain K; {_RATE}"),
        "MC_PR_INT_LIM": _p(0.30, f"pitch rate integrator limit [norm]; {_RATE}"),
        "MC_YAWRATE_P": _p(0.2, f"yaw rate P; {_RATE}"),
        "MC_YAWRATE_I": _p(0.1, f"yaw rate I; {_RATE}"),
        "MC_YAWRATE_D": _p(0.0, f"yaw rate D; {_RATE}"),
        "MC_YAWRATE_FF": _p(0.0, f"yaw rate feed-forward; {_RATE}"),
        "MC_YAWRATE_K": _p(1.0, f"yaw rate controller gain K; {_RATE}"),
        "MC_YR_INT_LIM": _p(0.30, f"yaw rate integrator limit [norm]; {_RATE}"),
        # sensors
        "IMU_DGYRO_CUTOFF": _p(30.0, "low-pass cutoff of the angular acceleration (rate D term) [Hz]; "
                                     "sensors/vehicle_angular_velocity/imu_gyro_parameters.c"),
    }

    def __init__(self, params: Optional[Mapping[str, float]] = None, *, airframe: Airframe = AIRFRAME,
                 yaw: float = 0.0):
        self._vel_int = [0.0, 0.0, 0.0]
        self._rate_int = [0.0, 0.0, 0.0]
        self._sat_pos = [False, False, False]
        self._sat_neg = [False, False, False]
        self._vel_prev: Optional[list] = None
        self._vel_dot = [0.0, 0.0, 0.0]
        self._rates_prev: Optional[list] = None
        self._ang_acc = [0.0, 0.0, 0.0]
        super().__init__(params, airframe=airframe, yaw=yaw)

    # parameters ---------------------------------------------------------------------------
    def _apply(self, name: str, value: float) -> None:
        g = self._values
        if name in ("MPC_THR_HOVER", "MPC_THR_MIN", "MPC_THR_MAX") and "MPC_THR_MAX" in g and "MPC_THR_MIN" in g:
            # MulticopterPositionControl::parameters_update: hover within [min, max]
            g["MPC_THR_HOVER"] = min(max(g["MPC_THR_HOVER"], g["MPC_THR_MIN"]), g["MPC_THR_MAX"])
        if name == "MPC_TILTMAX_AIR":
            g[name] = min(value, 89.0)  # MAX_SAFE_TILT_DEG

    # control ------------------------------------------------------------------------------
    def reset(self, state) -> None:
        """PositionControl::resetIntegral and RateControl::resetIntegral; filters restart."""
        self._vel_int = [0.0, 0.0, 0.0]
        self._rate_int = [0.0, 0.0, 0.0]
        self._sat_pos = [False, False, False]
        self._sat_neg = [False, False, False]
        self._vel_prev = None
        self._vel_dot = [0.0, 0.0, 0.0]
        self._rates_prev = None
        self._ang_acc = [0.0, 0.0, 0.0]

    def update(self, dt: float, sp, st) -> Command:
        g = self._values
        yaw_now = st.attitude[2]
        # -- 1. trajectory_setpoint with NaN for absent fields (mavlink_receiver) --------
        pos_sp = list(sp.position) if sp.position is not None else [NAN, NAN, NAN]
        vel_sp = list(sp.velocity) if sp.velocity is not None else [NAN, NAN, NAN]
        acc_sp = list(sp.acceleration) if sp.acceleration is not None else [NAN, NAN, NAN]
        yaw_sp = sp.yaw if sp.yaw is not None else NAN
        yawspeed_sp = getattr(sp, "yaw_rate", None)
        yawspeed_sp = yawspeed_sp if yawspeed_sp is not None else NAN
        # PositionControl::_inputValid: every axis needs some setpoint; otherwise the
        # failsafe setpoint (generateFailsafeSetpoint with valid velocity): stop.
        if not all(_fin(pos_sp[i]) or _fin(vel_sp[i]) or _fin(acc_sp[i]) for i in range(3)):
            pos_sp, vel_sp, acc_sp = [NAN, NAN, NAN], [0.0, 0.0, 0.0], [NAN, NAN, NAN]
        # MulticopterPositionControl::Run: xy not velocity/position controlled -> resetIntegralXY
        if not (_fin(vel_sp[0]) and _fin(vel_sp[1])) and not (_fin(pos_sp[0]) and _fin(pos_sp[1])):
            self._vel_int[0] = self._vel_int[1] = 0.0
        # -- states: velocity derivative low-passed at MPC_VELD_LP (set_vehicle_states) ---
        v = st.velocity
        if self._vel_prev is not None and dt > 0:
            a = _lp_alpha(dt, g["MPC_VELD_LP"])
            for i in range(3):
                self._vel_dot[i] += a * ((v[i] - self._vel_prev[i]) / dt - self._vel_dot[i])
        self._vel_prev = list(v)
        hover = g["MPC_THR_HOVER"]
        thr_min = max(g["MPC_THR_MIN"], 10e-4)  # PositionControl::setThrustLimits
        thr_max = g["MPC_THR_MAX"]
        tilt_max = g["MPC_TILTMAX_AIR"] * _DEG
        # -- 2. _positionControl ----------------------------------------------------------
        kp = (g["MPC_XY_P"], g["MPC_XY_P"], g["MPC_Z_P"])
        p = st.position
        vel_sp_pos = [(pos_sp[i] - p[i]) * kp[i] for i in range(3)]
        for i in range(3):
            vel_sp[i] = _add_if_not_nan(vel_sp[i], vel_sp_pos[i])
        vel_sp_pos = [c if _fin(c) else 0.0 for c in vel_sp_pos]
        vxy = _constrain_xy((vel_sp_pos[0], vel_sp_pos[1]),
                            (vel_sp[0] - vel_sp_pos[0], vel_sp[1] - vel_sp_pos[1]), g["MPC_XY_VEL_MAX"])
        vel_sp[0], vel_sp[1] = vxy
        vel_sp[2] = _constrain(vel_sp[2], -g["MPC_Z_VEL_MAX_UP"], g["MPC_Z_VEL_MAX_DN"])
        # -- 3. _velocityControl ----------------------------------------------------------
        kvp = (g["MPC_XY_VEL_P_ACC"], g["MPC_XY_VEL_P_ACC"], g["MPC_Z_VEL_P_ACC"])
        kvi = (g["MPC_XY_VEL_I_ACC"], g["MPC_XY_VEL_I_ACC"], g["MPC_Z_VEL_I_ACC"])
        kvd = (g["MPC_XY_VEL_D_ACC"], g["MPC_XY_VEL_D_ACC"], g["MPC_Z_VEL_D_ACC"])
        vi = self._vel_int
        vel_err = [vel_sp[i] - v[i] for i in range(3)]
        acc_pid = [vel_err[i] * kvp[i] + vi[i] - self._vel_dot[i] * kvd[i] for i in range(3)]
        for i in range(3):
            acc_sp[i] = _add_if_not_nan(acc_sp[i], acc_pid[i])
        thr = _acceleration_control(acc_sp, hover, thr_min, tilt_max)
        # vertical anti-windup
        if (thr[2] >= -thr_min and vel_err[2] >= 0.0) or (thr[2] <= -thr_max and vel_err[2] <= 0.0):
            vel_err[2] = 0.0
        # prioritise vertical control while keeping a horizontal margin
        txy = math.hypot(thr[0], thr[1])
        tmax2 = thr_max * thr_max
        alloc_xy = min(txy, g["MPC_THR_XY_MARG"])
        thr[2] = max(thr[2], -math.sqrt(max(tmax2 - alloc_xy * alloc_xy, 0.0)))
        txy_max2 = tmax2 - thr[2] * thr[2]
        txy_max = math.sqrt(txy_max2) if txy_max2 > 0.0 else 0.0
        if txy > txy_max:
            thr[0] = thr[0] / txy * txy_max
            thr[1] = thr[1] / txy * txy_max
        # tracking anti-windup on the horizontal integrator (Rundqwist 1990), run only
        # where the produced horizontal acceleration falls short of the demanded one
        # (PositionControl::_velocityControl, acc_limited_xy: "the ARW loop needs to run
        # if the signal is saturated only")
        arw = 2.0 / kvp[0]
        k = GRAVITY / hover
        px, py = thr[0] * k, thr[1] * k
        if acc_sp[0] * acc_sp[0] + acc_sp[1] * acc_sp[1] > px * px + py * py:
            vel_err[0] -= arw * (acc_sp[0] - px)
            vel_err[1] -= arw * (acc_sp[1] - py)
        vel_err = [e if _fin(e) else 0.0 for e in vel_err]  # setZeroIfNanVector3f
        for i in range(3):
            vi[i] += vel_err[i] * kvi[i] * dt
        vi[2] = min(abs(vi[2]), GRAVITY) * math.copysign(1.0, vi[2])
        # PositionControl::update: yaw NaN -> current heading, yawspeed NaN -> 0
        if not _fin(yaw_sp):
            yaw_sp = yaw_now
        if not _fin(yawspeed_sp):
            yawspeed_sp = 0.0
        # -- 6. thrustToAttitude ----------------------------------------------------------
        qd = _bodyz_to_quat((-thr[0], -thr[1], -thr[2]), yaw_sp)
        thrust_n = math.sqrt(thr[0] * thr[0] + thr[1] * thr[1] + thr[2] * thr[2])
        # -- 7. AttitudeControl::update ---------------------------------------------------
        q = _euler_to_quat(*st.attitude)
        rate_sp = self._attitude_control(q, qd, yawspeed_sp)
        # -- 8. RateControl::update -------------------------------------------------------
        w = st.rates
        if self._rates_prev is not None and dt > 0:
            a = _lp_alpha(dt, g["IMU_DGYRO_CUTOFF"])
            for i in range(3):
                self._ang_acc[i] += a * ((w[i] - self._rates_prev[i]) / dt - self._ang_acc[i])
        self._rates_prev = list(w)
        torque_n = self._rate_control(w, rate_sp, dt)
        # -- 9. allocation (simplified): clip and report saturation ----------------------
        tq = []
        for i in range(3):
            c = torque_n[i]
            self._sat_pos[i] = c >= 1.0
            self._sat_neg[i] = c <= -1.0
            tq.append(min(1.0, max(-1.0, c)))
        thrust_n = min(1.0, max(0.0, thrust_n))
        af = self.airframe
        att_target = _quat_to_euler(qd)
        vs = tuple(vel_sp) if all(_fin(c) for c in vel_sp) else None
        return Command(thrust_n * af.max_thrust,
                       (tq[0] * af.max_torque[0], tq[1] * af.max_torque[1], tq[2] * af.max_torque[2]),
                       (acc_sp[0], acc_sp[1], acc_sp[2]), att_target, vs, thrust_n, (tq[0], tq[1], tq[2]))

    def _attitude_control(self, q, qd, yawspeed_sp) -> list:
        """AttitudeControl::update (mc_att_control/AttitudeControl/AttitudeControl.cpp)."""
        g = self._values
        yaw_w = min(max(g["MC_YAW_WEIGHT"], 0.0), 1.0)
        gain = [g["MC_ROLL_P"], g["MC_PITCH_P"], g["MC_YAW_P"]]
        if yaw_w > 1e-4:
            gain[2] /= yaw_w  # AttitudeControl::setProportionalGain
        e_z = _quat_dcm_z(q)
        e_z_d = _quat_dcm_z(qd)
        qd_red = _quat_from_two_vectors(e_z, e_z_d)
        if abs(qd_red[1]) > 1.0 - 1e-5 or abs(qd_red[2]) > 1.0 - 1e-5:
            qd_red = qd
        else:
            qd_red = _qmul(qd_red, q)
        q_mix = _qmul(_qinv(qd_red), qd)
        q_mix = _canonical(q_mix)
        q0 = min(max(q_mix[0], -1.0), 1.0)
        q3 = min(max(q_mix[3], -1.0), 1.0)
        qd = _qmul(qd_red, (math.cos(yaw_w * math.acos(q0)), 0.0, 0.0, math.sin(yaw_w * math.asin(q3))))
        qe = _canonical(_qmul(_qinv(q), qd))
        eq = (2.0 * qe[1], 2.0 * qe[2], 2.0 * qe[3])
        rate_sp = [eq[i] * gain[i] for i in range(3)]
        if _fin(yawspeed_sp):
            zb = _quat_dcm_z(_qinv(q))  # world z in body frame
            for i in range(3):
                rate_sp[i] += zb[i] * yawspeed_sp
        lim = (g["MC_ROLLRATE_MAX"] * _DEG, g["MC_PITCHRATE_MAX"] * _DEG, g["MC_YAWRATE_MAX"] * _DEG)
        return [min(max(rate_sp[i], -lim[i]), lim[i]) for i in range(3)]

    def _rate_control(self, w, rate_sp, dt) -> list:
        """RateControl::update and updateIntegral (mc_rate_control/RateControl/RateControl.cpp)."""
        g = self._values
        out = []
        for i, ax, lim in ((0, "ROLLRATE", "MC_RR_INT_LIM"), (1, "PITCHRATE", "MC_PR_INT_LIM"),
                           (2, "YAWRATE", "MC_YR_INT_LIM")):
            k = g[f"MC_{ax}_K"]
            kp, ki, kd, kff = (k * g[f"MC_{ax}_P"], k * g[f"MC_{ax}_I"], k * g[f"MC_{ax}_D"],
                               k * g[f"MC_{ax}_FF"])
            e = rate_sp[i] - w[i]
            out.append(kp * e + self._rate_int[i] - kd * self._ang_acc[i] + kff * rate_sp[i])
            # updateIntegral (the vehicle is not landed while the plant steps)
            if self._sat_pos[i]:
                e = min(e, 0.0)
            if self._sat_neg[i]:
                e = max(e, 0.0)
            i_factor = e / (400.0 * _DEG)
            i_factor = max(0.0, 1.0 - i_factor * i_factor)
            r = self._rate_int[i] + i_factor * ki * e * dt
            if _fin(r):
                self._rate_int[i] = min(max(r, -g[lim]), g[lim])
        return out

    # introspection for tests and telemetry ------------------------------------------------
    @property
    def velocity_integral(self) -> Vec3:
        return (self._vel_int[0], self._vel_int[1], self._vel_int[2])

    @property
    def rate_integral(self) -> Vec3:
        return (self._rate_int[0], self._rate_int[1], self._rate_int[2])


# --------------------------------------------------------------------------------------
# PositionControl / ControlMath helpers
# --------------------------------------------------------------------------------------

def _fin(x: float) -> bool:
    return x == x and x not in (math.inf, -math.inf)


def _constrain(x: float, lo: float, hi: float) -> float:
    """math::constrain: NaN passes through."""
    return lo if x < lo else (hi if x > hi else x)


def _add_if_not_nan(setpoint: float, addition: float) -> float:
    """ControlMath::addIfNotNan."""
    if _fin(setpoint) and _fin(addition):
        return setpoint + addition
    if not _fin(setpoint):
        return addition
    return setpoint


def _lp_alpha(dt: float, cutoff_hz: float) -> float:
    """AlphaFilter::setCutoffFreq: alpha = dt / (dt + 1 / (2 pi f)); unfiltered if f <= 0."""
    if not cutoff_hz > 0.0:
        return 1.0
    return dt / (dt + 1.0 / (2.0 * math.pi * cutoff_hz))


def _constrain_xy(v0, v1, vmax):
    """ControlMath::constrainXY: |v0 + v1| <= max with v0 (position part) prioritised."""
    sx, sy = v0[0] + v1[0], v0[1] + v1[1]
    if not (_fin(sx) and _fin(sy)):
        return (NAN, NAN)
    if math.hypot(sx, sy) <= vmax:
        return (sx, sy)
    n0 = math.hypot(v0[0], v0[1])
    if n0 >= vmax:
        return (v0[0] / n0 * vmax, v0[1] / n0 * vmax)
    if math.hypot(v1[0] - v0[0], v1[1] - v0[1]) < 0.001:
        return (v0[0] / n0 * vmax, v0[1] / n0 * vmax) if n0 > 0 else (0.0, 0.0)
    n1 = math.hypot(v1[0], v1[1])
    if n0 < 0.001:
        return (v1[0] / n1 * vmax, v1[1] / n1 * vmax)
    u1 = (v1[0] / n1, v1[1] / n1)
    m = u1[0] * v0[0] + u1[1] * v0[1]
    c = v0[0] * v0[0] + v0[1] * v0[1] - vmax * vmax
    s = -m + math.sqrt(m * m - c)
    return (v0[0] + u1[0] * s, v0[1] + u1[1] * s)


def _limit_tilt(body, max_angle):
    """ControlMath::limitTilt against world z = (0, 0, 1)."""
    dot = body[2]
    angle = math.acos(min(1.0, max(-1.0, dot)))
    angle = min(angle, max_angle)
    rx, ry, rz = body[0], body[1], body[2] - dot
    n2 = rx * rx + ry * ry + rz * rz
    if n2 < 1.1920929e-07:  # FLT_EPSILON
        rx, ry, rz, n2 = 1.0, ry, rz, 1.0 + ry * ry + rz * rz
    n = math.sqrt(n2)
    s, c = math.sin(angle), math.cos(angle)
    return [s * rx / n, s * ry / n, c + s * rz / n]


def _acceleration_control(acc_sp, hover, thr_min, tilt_max) -> list:
    """PositionControl::_accelerationControl: the thrust vector for acc_sp (NED, norm)."""
    bx, by, bz = -acc_sp[0], -acc_sp[1], GRAVITY
    n = math.sqrt(bx * bx + by * by + bz * bz)
    body = _limit_tilt([bx / n, by / n, bz / n], tilt_max)
    thrust_ned_z = acc_sp[2] * (hover / GRAVITY) - hover
    collective = min(thrust_ned_z / body[2], -thr_min)
    return [body[0] * collective, body[1] * collective, body[2] * collective]


# --------------------------------------------------------------------------------------
# Quaternions (Hamilton, w x y z, body -> NED), as PX4's matrix library
# --------------------------------------------------------------------------------------

def _qmul(a, b):
    return (a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3],
            a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2],
            a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1],
            a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0])


def _qinv(q):
    n = q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]
    return (q[0] / n, -q[1] / n, -q[2] / n, -q[3] / n)


def _canonical(q):
    """Quaternion::canonical: the representative with a non-negative real part."""
    if q[0] < 0.0 or (q[0] == 0.0 and (q[1], q[2], q[3]) < (0.0, 0.0, 0.0)):
        return (-q[0], -q[1], -q[2], -q[3])
    return q


def _normalize(q):
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def _quat_dcm_z(q):
    """Quaternion::dcm_z: the third column of the rotation matrix (body z in NED)."""
    a, b, c, d = q
    return (2.0 * (a * c + b * d), 2.0 * (c * d - a * b), a * a - b * b - c * c + d * d)


def _quat_from_two_vectors(src, dst, eps=1e-5):
    """Quaternion(src, dst): the shortest rotation taking src to dst (matrix/Quaternion.hpp)."""
    cr = (src[1] * dst[2] - src[2] * dst[1], src[2] * dst[0] - src[0] * dst[2], src[0] * dst[1] - src[1] * dst[0])
    dt = src[0] * dst[0] + src[1] * dst[1] + src[2] * dst[2]
    if math.sqrt(cr[0] ** 2 + cr[1] ** 2 + cr[2] ** 2) < eps and dt < 0:
        a = (abs(src[0]), abs(src[1]), abs(src[2]))
        if a[0] < a[1]:
            cr = (0.0, src[2], -src[1]) if a[0] < a[2] else (src[1], -src[0], 0.0)
        else:
            cr = (-src[2], 0.0, src[0]) if a[1] < a[2] else (src[1], -src[0], 0.0)
        n = math.sqrt(cr[0] ** 2 + cr[1] ** 2 + cr[2] ** 2)
        q = (0.0, cr[0] / n, cr[1] / n, cr[2] / n)
    else:
        q = (dt + math.sqrt((src[0] ** 2 + src[1] ** 2 + src[2] ** 2) * (dst[0] ** 2 + dst[1] ** 2 + dst[2] ** 2)),
             cr[0], cr[1], cr[2])
    return _normalize(q)


def _dcm_to_quat(R):
    """Quaternion(Dcm) as matrix/Quaternion.hpp (Shepperd's method)."""
    tr = R[0][0] + R[1][1] + R[2][2]
    if tr > 0.0:
        s = math.sqrt(tr + 1.0)
        q = (s * 0.5, (R[2][1] - R[1][2]) * 0.5 / s, (R[0][2] - R[2][0]) * 0.5 / s, (R[1][0] - R[0][1]) * 0.5 / s)
    elif R[0][0] >= R[1][1] and R[0][0] >= R[2][2]:
        s = math.sqrt(1.0 + R[0][0] - R[1][1] - R[2][2])
        q = ((R[2][1] - R[1][2]) * 0.5 / s, s * 0.5, (R[0][1] + R[1][0]) * 0.5 / s, (R[2][0] + R[0][2]) * 0.5 / s)
    elif R[1][1] >= R[2][2]:
        s = math.sqrt(1.0 + R[1][1] - R[0][0] - R[2][2])
        q = ((R[0][2] - R[2][0]) * 0.5 / s, (R[0][1] + R[1][0]) * 0.5 / s, s * 0.5, (R[1][2] + R[2][1]) * 0.5 / s)
    else:
        s = math.sqrt(1.0 + R[2][2] - R[0][0] - R[1][1])
        q = ((R[1][0] - R[0][1]) * 0.5 / s, (R[2][0] + R[0][2]) * 0.5 / s, (R[1][2] + R[2][1]) * 0.5 / s, s * 0.5)
    return _normalize(q)


def _bodyz_to_quat(body_z, yaw_sp):
    """ControlMath::bodyzToAttitude: the attitude whose z axis is body_z, heading yaw_sp."""
    bz = list(body_z)
    if bz[0] ** 2 + bz[1] ** 2 + bz[2] ** 2 < 1.1920929e-07:
        bz[2] = 1.0
    n = math.sqrt(bz[0] ** 2 + bz[1] ** 2 + bz[2] ** 2)
    bz = [c / n for c in bz]
    yc = (-math.sin(yaw_sp), math.cos(yaw_sp), 0.0)
    bx = [yc[1] * bz[2] - yc[2] * bz[1], yc[2] * bz[0] - yc[0] * bz[2], yc[0] * bz[1] - yc[1] * bz[0]]
    if bz[2] < 0.0:
        bx = [-c for c in bx]
    if abs(bz[2]) < 0.000001:
        bx = [0.0, 0.0, 1.0]
    n = math.sqrt(bx[0] ** 2 + bx[1] ** 2 + bx[2] ** 2)
    bx = [c / n for c in bx]
    by = [bz[1] * bx[2] - bz[2] * bx[1], bz[2] * bx[0] - bz[0] * bx[2], bz[0] * bx[1] - bz[1] * bx[0]]
    R = [[bx[i], by[i], bz[i]] for i in range(3)]
    return _dcm_to_quat(R)


def _euler_to_quat(roll, pitch, yaw):
    """Quaternion(Euler) ZYX, as matrix/Quaternion.hpp."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)


def _quat_to_euler(q):
    """Euler(Quaternion) ZYX: (roll, pitch, yaw)."""
    a, b, c, d = q
    roll = math.atan2(2.0 * (a * b + c * d), 1.0 - 2.0 * (b * b + c * c))
    pitch = math.asin(max(-1.0, min(1.0, 2.0 * (a * c - d * b))))
    yaw = math.atan2(2.0 * (a * d + b * c), 1.0 - 2.0 * (c * c + d * d))
    return (roll, pitch, yaw)
