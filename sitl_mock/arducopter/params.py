"""The stock controller's parameters: name -> (ArduCopter 4.5 default, MAV_PARAM_TYPE,
doc with source), served by the vehicle's face in ArduPilot's units
(docs/mock_arducopter.md, section 6); and the firmware constants that are not parameters.

This module never imports mavguard nor pymavlink.
"""

from __future__ import annotations

import math

from ..controller import (GRAVITY, MAV_PARAM_TYPE_INT8, MAV_PARAM_TYPE_INT16, MAV_PARAM_TYPE_INT32,
                          MAV_PARAM_TYPE_REAL32)
from .airframe import MOT_THST_HOVER_DEFAULT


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
