"""A stock ArduCopter 4.5 flight controller in GUIDED mode, for the rigid body.

The modules, one part each (every public name is re-exported here, so
``from sitl_mock.arducopter import ...`` is the import path for all of them):

* ``typemask``: the GCS_Mavlink type_mask rule (``guided_submode``, ``setpoint_submode``);
* ``control``: AP_Math/control.cpp, the sqrt controllers and the kinematic shaping;
* ``attitude``: quaternions and the thrust-vector geometry of AC_AttitudeControl;
* ``pid``: the AC_PID family;
* ``airframe``: ArduPilot SITL's default quad X (``arducopter_airframe``);
* ``params``: the parameters (``PARAMS``) and the firmware constants;
* ``copter``: ``ArduCopterController``, the guided mode, AC_PosControl's and
  AC_AttitudeControl's loops, the motors' throttle filter; ``AIRFRAME``, the airframe
  ``make_plant("arducopter")`` builds (it reads it from the controller's module).

Written from ArduPilot's sources (Copter-4.5 generation; file and function named at
each piece, see docs/mock_arducopter.md for the equations and the parameter table); the
module that holds each piece in brackets:

* [typemask] ArduCopter/GCS_Mavlink.cpp ``handle_message_set_position_target_local_ned``:
  which type_mask combinations are accepted and which ModeGuided call each becomes
  (``guided_submode``).
* [copter] ArduCopter/mode_guided.cpp: ``set_destination`` (Pos), ``set_velaccel`` /
  ``set_velocity`` (VelAccel), ``set_accel`` (Accel), ``set_destination_posvelaccel``
  (PosVelAccel), ``pva_control_start``, ``pos_control_run``, ``velaccel_control_run``,
  ``accel_control_run``, ``posvelaccel_control_run``.
* [copter] libraries/AC_AttitudeControl/AC_PosControl.cpp: ``set_max_speed_accel_xy/z``,
  ``set_correction_speed_accel_xy/z``, ``init_xy_controller``, ``init_z_controller``,
  ``input_pos_xyz``, ``input_vel_accel_xy/z``, ``input_accel_xy/z``,
  ``input_pos_vel_accel_xy/z``, ``update_xy_controller``, ``update_z_controller``,
  ``get_lean_angle_max_cd``, ``get_thrust_vector``, ``calculate_yaw_and_rate_yaw``,
  ``calculate_overspeed_gain``.
* [control] libraries/AP_Math/control.cpp: ``update_pos_vel_accel(_xy)``, ``shape_accel(_xy)``,
  ``shape_vel_accel(_xy)``, ``shape_pos_vel_accel(_xy)``, ``limit_accel_xy``,
  ``sqrt_controller``, ``inv_sqrt_controller``, ``kinematic_limit``.
* [pid; the two AC_P in copter] libraries/AC_PID: ``AC_P_1D`` / ``AC_P_2D`` (position sqrt
  controllers), ``AC_PID_2D`` (PSC_VELXY), ``AC_PID_Basic`` (PSC_VELZ), ``AC_PID``
  (PSC_ACCZ, ATC_RAT_*).
* [attitude: ``attitude_from_thrust_vector``, ``thrust_vector_rotation_angles``; the rest
  copter] libraries/AC_AttitudeControl/AC_AttitudeControl.cpp: ``input_thrust_vector_heading``,
  ``attitude_from_thrust_vector``, ``input_shaping_angle``, ``input_shaping_ang_vel``,
  ``update_attitude_target``, ``attitude_controller_run_quat``,
  ``thrust_vector_rotation_angles``, ``thrust_heading_rotation_angles``,
  ``update_ang_vel_target_from_att_error``, ``ang_vel_limit``, ``get_throttle_boosted``;
  AC_AttitudeControl_Multi.cpp: ``rate_controller_run``, ``set_throttle_out``,
  ``update_althold_lean_angle_max``.
* [copter; the default MOT_THST_HOVER in airframe] libraries/AP_Motors/AP_MotorsMulticopter.cpp:
  the throttle low-pass filter (``update_throttle_filter``, cutoff
  POSCONTROL_THROTTLE_CUTOFF_FREQ_HZ = 2 Hz) and MOT_THST_HOVER.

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

This package never imports mavguard nor pymavlink.
"""

from __future__ import annotations

from .airframe import (MOT_THST_HOVER_DEFAULT, PROP_MOMENT_CONSTANT, SITL_QUAD_DIAGONAL, SITL_QUAD_MASS,
                       arducopter_airframe)
from .attitude import (attitude_from_thrust_vector, q_from_axis_angle, q_from_euler, q_inv, q_mul, q_norm, q_rot,
                       q_to_axis_angle, q_to_euler, thrust_vector_rotation_angles)
from .control import (Vec3, inv_sqrt_controller, kinematic_limit, limit_accel_xy, shape_accel, shape_accel_xy,
                      shape_pos_vel_accel, shape_pos_vel_accel_xy, shape_vel_accel, shape_vel_accel_xy,
                      sqrt_controller, sqrt_controller_2d, update_pos_vel_accel, update_pos_vel_accel_xy)
from .copter import AIRFRAME, GRAVITY_MSS_100, ArduCopterController
from .params import (AC_ATTITUDE_ACCEL_RP_CONTROLLER_MAX_RADSS, AC_ATTITUDE_ACCEL_RP_CONTROLLER_MIN_RADSS,
                     AC_ATTITUDE_ACCEL_Y_CONTROLLER_MAX_RADSS, AC_ATTITUDE_ACCEL_Y_CONTROLLER_MIN_RADSS,
                     AC_ATTITUDE_CONTROL_ANGLE_LIMIT_MIN, AC_ATTITUDE_CONTROL_ANGLE_LIMIT_THROTTLE_MAX,
                     AC_ATTITUDE_THRUST_ERROR_ANGLE, GRAVITY_CMSS, I8, I16, I32, PARAMS,
                     POSCONTROL_ACCEL_Z_DOWN_MAX, POSCONTROL_OVERSPEED_GAIN_Z, POSCONTROL_THROTTLE_CUTOFF_FREQ_HZ,
                     R32)
from .typemask import (MASK_ACC_IGNORE, MASK_FORCE_SET, MASK_POS_IGNORE, MASK_VEL_IGNORE, SUBMODE_CALLS,
                       guided_submode, setpoint_submode)

__all__ = [
    # typemask
    "MASK_POS_IGNORE", "MASK_VEL_IGNORE", "MASK_ACC_IGNORE", "MASK_FORCE_SET", "SUBMODE_CALLS",
    "guided_submode", "setpoint_submode",
    # airframe
    "SITL_QUAD_MASS", "SITL_QUAD_DIAGONAL", "PROP_MOMENT_CONSTANT", "MOT_THST_HOVER_DEFAULT",
    "arducopter_airframe",
    # control
    "Vec3", "sqrt_controller", "sqrt_controller_2d", "inv_sqrt_controller", "shape_accel", "shape_accel_xy",
    "shape_vel_accel", "shape_vel_accel_xy", "shape_pos_vel_accel", "shape_pos_vel_accel_xy",
    "update_pos_vel_accel", "update_pos_vel_accel_xy", "limit_accel_xy", "kinematic_limit",
    # attitude
    "q_mul", "q_inv", "q_norm", "q_rot", "q_from_axis_angle", "q_to_axis_angle", "q_from_euler", "q_to_euler",
    "attitude_from_thrust_vector", "thrust_vector_rotation_angles",
    # params
    "R32", "I8", "I16", "I32", "GRAVITY_CMSS", "POSCONTROL_THROTTLE_CUTOFF_FREQ_HZ", "POSCONTROL_OVERSPEED_GAIN_Z",
    "POSCONTROL_ACCEL_Z_DOWN_MAX", "AC_ATTITUDE_THRUST_ERROR_ANGLE", "AC_ATTITUDE_ACCEL_RP_CONTROLLER_MIN_RADSS",
    "AC_ATTITUDE_ACCEL_RP_CONTROLLER_MAX_RADSS", "AC_ATTITUDE_ACCEL_Y_CONTROLLER_MIN_RADSS",
    "AC_ATTITUDE_ACCEL_Y_CONTROLLER_MAX_RADSS", "AC_ATTITUDE_CONTROL_ANGLE_LIMIT_MIN",
    "AC_ATTITUDE_CONTROL_ANGLE_LIMIT_THROTTLE_MAX", "PARAMS",
    # copter
    "ArduCopterController", "GRAVITY_MSS_100", "AIRFRAME",
]
