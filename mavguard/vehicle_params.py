"""The autopilot parameters the guard's vehicle model needs, and how they become model values.

One table per autopilot: each row is one parameter the guard reads from the vehicle
(PARAM_REQUEST_READ by name), the [vehicle] key of the guard configuration it feeds,
how, and where the firmware defines and uses it.  ``model_values`` turns the values a
vehicle reported into model values; it is pure (no I/O) and is what the proxy's
params stage (``proxy/params.py``) and the tests call.

A model key is derived from the vehicle only when every parameter it needs was
reported (kp needs the position and the velocity P gains of both axes); otherwise it
is absent from the result and the configuration or the built-in default stays in
force for it.  ``missing`` says which names a key still waits for.

Units: PX4 gives SI units already.  ArduPilot's position controller is in cm, cm/s
and cm/s/s and its angles in centidegrees; its gains are ratios of like units (the P
of cm/s per cm is the P of m/s per m), so only the limits are converted.

Conventions of the model (mavguard/estimation/model.py): accelerations NED (z down);
kp = P_pos * P_vel and kv = P_vel per axis (Eq. 5 from the cascade
v_sp = P_pos (p_sp - p) + v_ff, a = P_vel (v_sp - v) + a_ff); x and y share the
horizontal gains; vel_max = (horizontal, up, down).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import Callable

__all__ = ["G", "ParamRow", "TABLES", "AUTOPILOTS", "MODEL_KEYS", "names", "model_values", "missing",
           "sources", "float32", "param_float", "autopilot_name"]

G = 9.80665  # standard gravity, as PX4's CONSTANTS_ONE_G and the model use

# MAVLink MAV_AUTOPILOT values (common.xml)
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_PX4 = 12

AUTOPILOTS = ("px4", "ardupilot")


def autopilot_name(mav_autopilot) -> str:
    """The structure a HEARTBEAT's autopilot field implies: "px4", "ardupilot" or "paper"."""
    return {MAV_AUTOPILOT_PX4: "px4", MAV_AUTOPILOT_ARDUPILOTMEGA: "ardupilot"}.get(mav_autopilot, "paper")


@dataclass(frozen=True)
class ParamRow:
    name: str  # the autopilot's parameter name (PARAM_VALUE.param_id)
    key: str  # the guard's [vehicle] key it feeds
    transform: str  # how, in words (the functions below do it)
    source: str  # where the firmware defines / uses it


# -- PX4 ---------------------------------------------------------------------------------
_PX4_GAINS = ("PX4-Autopilot src/modules/mc_pos_control/multicopter_position_control_gain_params.yaml; "
              "used in MulticopterPositionControl::parameters_update (setPositionGains, setVelocityGains) "
              "and PositionControl::_positionControl / _velocityControl")
_PX4_LIMITS = ("PX4-Autopilot src/modules/mc_pos_control/multicopter_position_control_limits_params.yaml; "
               "MulticopterPositionControl::parameters_update (setVelocityLimits, setThrustLimits, setTiltLimit)")
_PX4_THRUST = ("PositionControl::_accelerationControl: collective thrust = a_z hover / g - hover, i.e. "
               "a_z = g (1 - thrust / hover), thrust clamped to [MPC_THR_MIN, MPC_THR_MAX] in _velocityControl")
_PX4_HOVER = ("PX4-Autopilot src/modules/mc_pos_control/multicopter_position_control_params.yaml (MPC_THR_HOVER); "
              + _PX4_THRUST)
_PX4_ATT = "PX4-Autopilot src/modules/mc_att_control/mc_att_control_params.yaml (AttitudeControl::setProportionalGain)"

PX4 = (
    ParamRow("MPC_XY_P", "kp", "kp_x = kp_y = MPC_XY_P * MPC_XY_VEL_P_ACC", _PX4_GAINS),
    ParamRow("MPC_XY_VEL_P_ACC", "kp", "(with MPC_XY_P) and kv_x = kv_y = MPC_XY_VEL_P_ACC", _PX4_GAINS),
    ParamRow("MPC_XY_VEL_I_ACC", "ki", "ki_x = ki_y", _PX4_GAINS),
    ParamRow("MPC_XY_VEL_D_ACC", "kd", "kd_x = kd_y (on the velocity's derivative)", _PX4_GAINS),
    ParamRow("MPC_Z_P", "kp", "kp_z = MPC_Z_P * MPC_Z_VEL_P_ACC", _PX4_GAINS),
    ParamRow("MPC_Z_VEL_P_ACC", "kp", "(with MPC_Z_P) and kv_z = MPC_Z_VEL_P_ACC", _PX4_GAINS),
    ParamRow("MPC_Z_VEL_I_ACC", "ki", "ki_z", _PX4_GAINS),
    ParamRow("MPC_Z_VEL_D_ACC", "kd", "kd_z", _PX4_GAINS),
    ParamRow("MPC_XY_VEL_MAX", "vel_max", "vel_max[0] (horizontal) [m/s]", _PX4_LIMITS),
    ParamRow("MPC_Z_VEL_MAX_UP", "vel_max", "vel_max[1] (up) [m/s]", _PX4_LIMITS),
    ParamRow("MPC_Z_VEL_MAX_DN", "vel_max", "vel_max[2] (down) [m/s]", _PX4_LIMITS),
    ParamRow("MPC_TILTMAX_AIR", "max_tilt_deg", "max_tilt_deg [deg]", _PX4_LIMITS),
    ParamRow("MPC_THR_MIN", "az_max", "az_max = g (1 - MPC_THR_MIN / MPC_THR_HOVER) (NED: most downward)",
             _PX4_LIMITS + "; " + _PX4_THRUST),
    ParamRow("MPC_THR_MAX", "az_min", "az_min = g (1 - MPC_THR_MAX / MPC_THR_HOVER) (NED: most upward)",
             _PX4_LIMITS + "; " + _PX4_THRUST),
    ParamRow("MPC_THR_HOVER", "az_min", "(with MPC_THR_MIN / MPC_THR_MAX) the thrust that gives a_z = 0",
             _PX4_HOVER),
    ParamRow("MC_ROLL_P", "att_p", "att_p[0] (roll angle P, rad/s per rad), raw", _PX4_ATT),
    ParamRow("MC_PITCH_P", "att_p", "att_p[1] (pitch angle P), raw", _PX4_ATT),
)

# -- ArduPilot (ArduCopter) ----------------------------------------------------------------
_AP_PSC = ("ardupilot libraries/AC_AttitudeControl/AC_PosControl.cpp, AC_PosControl::var_info "
           "(AP_SUBGROUPINFO _POSXY_ AC_P_2D, _VELXY_ AC_PID_2D, _POSZ_ AC_P_1D, _VELZ_ AC_PID_Basic, "
           "_ACCZ_ AC_PID; AP_GROUPINFO _JERK_XY in m/s/s/s)")
_AP_WPNAV = ("ardupilot libraries/AC_WPNav/AC_WPNav.cpp, AC_WPNav::var_info (SPEED, SPEED_UP, SPEED_DN in "
             "cm/s, ACCEL, ACCEL_Z in cm/s/s); GUIDED applies them: ArduCopter mode_guided.cpp "
             "ModeGuided::pva_control_start (set_max_speed_accel_xy / _z from wp_nav)")
_AP_ANGLE = "ardupilot ArduCopter/Parameters.cpp, GSCALAR(angle_max, \"ANGLE_MAX\") [centidegrees]"
_AP_ATC = ("ardupilot libraries/AC_AttitudeControl/AC_AttitudeControl.cpp, AC_AttitudeControl::var_info "
           "(AP_SUBGROUPINFO _p_angle_roll \"ANG_RLL_\", _p_angle_pitch \"ANG_PIT_\", AC_P)")
_AP_MOT = ("ardupilot libraries/AP_Motors/AP_MotorsMulticopter.cpp, AP_MotorsMulticopter::var_info "
           "(THST_HOVER: motor thrust to hover, 0..1); full throttle 1.0 gives a_z = g (1 - 1 / hover)")

ARDUPILOT = (
    ParamRow("PSC_POSXY_P", "kp", "kp_x = kp_y = PSC_POSXY_P * PSC_VELXY_P (gains are unit-free ratios)", _AP_PSC),
    ParamRow("PSC_VELXY_P", "kp", "(with PSC_POSXY_P) and kv_x = kv_y = PSC_VELXY_P", _AP_PSC),
    ParamRow("PSC_VELXY_I", "ki", "ki_x = ki_y", _AP_PSC),
    ParamRow("PSC_VELXY_D", "kd", "kd_x = kd_y", _AP_PSC),
    ParamRow("PSC_POSZ_P", "kp", "kp_z = PSC_POSZ_P * PSC_VELZ_P", _AP_PSC),
    ParamRow("PSC_VELZ_P", "kp", "(with PSC_POSZ_P) and kv_z = PSC_VELZ_P", _AP_PSC),
    ParamRow("PSC_VELZ_I", "ki", "ki_z", _AP_PSC),
    ParamRow("PSC_VELZ_D", "kd", "kd_z", _AP_PSC),
    ParamRow("PSC_ACCZ_P", "acc_z_p", "the vertical acceleration -> throttle loop's P, raw", _AP_PSC),
    ParamRow("PSC_ACCZ_I", "acc_z_i", "the vertical acceleration -> throttle loop's I, raw", _AP_PSC),
    ParamRow("PSC_JERK_XY", "jerk_max_xy", "jerk_max_xy [m/s^3] (already SI)", _AP_PSC),
    ParamRow("PSC_JERK_Z", "jerk_max_z", "jerk_max_z [m/s^3] (already SI)", _AP_PSC),
    ParamRow("ANGLE_MAX", "max_tilt_deg", "max_tilt_deg = ANGLE_MAX / 100 [cdeg -> deg]", _AP_ANGLE),
    ParamRow("WPNAV_SPEED", "vel_max", "vel_max[0] = WPNAV_SPEED / 100 [cm/s -> m/s]", _AP_WPNAV),
    ParamRow("WPNAV_SPEED_UP", "vel_max", "vel_max[1] = WPNAV_SPEED_UP / 100", _AP_WPNAV),
    ParamRow("WPNAV_SPEED_DN", "vel_max", "vel_max[2] = WPNAV_SPEED_DN / 100", _AP_WPNAV),
    ParamRow("WPNAV_ACCEL", "accel_max_xy", "accel_max_xy = WPNAV_ACCEL / 100 [cm/s/s -> m/s^2]", _AP_WPNAV),
    ParamRow("WPNAV_ACCEL_Z", "accel_max_z", "accel_max_z = WPNAV_ACCEL_Z / 100 [cm/s/s -> m/s^2]", _AP_WPNAV),
    ParamRow("ATC_ANG_RLL_P", "att_p", "att_p[0] (roll angle P), raw", _AP_ATC),
    ParamRow("ATC_ANG_PIT_P", "att_p", "att_p[1] (pitch angle P), raw", _AP_ATC),
    ParamRow("MOT_THST_HOVER", "az_min", "az_min = g (1 - 1 / MOT_THST_HOVER) (full throttle, NED)", _AP_MOT),
)

TABLES = {"px4": PX4, "ardupilot": ARDUPILOT}


def _px4_thrust(thr: str) -> Callable[[dict], float]:
    return lambda p: G * (1.0 - p[thr] / p["MPC_THR_HOVER"])


# model key -> (the parameters it needs, how to compute it): one entry per key and autopilot
_DERIVE: dict[str, dict[str, tuple[tuple[str, ...], Callable[[dict], object]]]] = {
    "px4": {
        "kp": (("MPC_XY_P", "MPC_XY_VEL_P_ACC", "MPC_Z_P", "MPC_Z_VEL_P_ACC"),
               lambda p: [p["MPC_XY_P"] * p["MPC_XY_VEL_P_ACC"]] * 2 + [p["MPC_Z_P"] * p["MPC_Z_VEL_P_ACC"]]),
        "kv": (("MPC_XY_VEL_P_ACC", "MPC_Z_VEL_P_ACC"),
               lambda p: [p["MPC_XY_VEL_P_ACC"]] * 2 + [p["MPC_Z_VEL_P_ACC"]]),
        "ki": (("MPC_XY_VEL_I_ACC", "MPC_Z_VEL_I_ACC"),
               lambda p: [p["MPC_XY_VEL_I_ACC"]] * 2 + [p["MPC_Z_VEL_I_ACC"]]),
        "kd": (("MPC_XY_VEL_D_ACC", "MPC_Z_VEL_D_ACC"),
               lambda p: [p["MPC_XY_VEL_D_ACC"]] * 2 + [p["MPC_Z_VEL_D_ACC"]]),
        "vel_max": (("MPC_XY_VEL_MAX", "MPC_Z_VEL_MAX_UP", "MPC_Z_VEL_MAX_DN"),
                    lambda p: [p["MPC_XY_VEL_MAX"], p["MPC_Z_VEL_MAX_UP"], p["MPC_Z_VEL_MAX_DN"]]),
        "max_tilt_deg": (("MPC_TILTMAX_AIR",), lambda p: p["MPC_TILTMAX_AIR"]),
        "az_min": (("MPC_THR_MAX", "MPC_THR_HOVER"), _px4_thrust("MPC_THR_MAX")),
        "az_max": (("MPC_THR_MIN", "MPC_THR_HOVER"), _px4_thrust("MPC_THR_MIN")),
        "att_p": (("MC_ROLL_P", "MC_PITCH_P"), lambda p: [p["MC_ROLL_P"], p["MC_PITCH_P"]]),
    },
    "ardupilot": {
        "kp": (("PSC_POSXY_P", "PSC_VELXY_P", "PSC_POSZ_P", "PSC_VELZ_P"),
               lambda p: [p["PSC_POSXY_P"] * p["PSC_VELXY_P"]] * 2 + [p["PSC_POSZ_P"] * p["PSC_VELZ_P"]]),
        "kv": (("PSC_VELXY_P", "PSC_VELZ_P"), lambda p: [p["PSC_VELXY_P"]] * 2 + [p["PSC_VELZ_P"]]),
        "ki": (("PSC_VELXY_I", "PSC_VELZ_I"), lambda p: [p["PSC_VELXY_I"]] * 2 + [p["PSC_VELZ_I"]]),
        "kd": (("PSC_VELXY_D", "PSC_VELZ_D"), lambda p: [p["PSC_VELXY_D"]] * 2 + [p["PSC_VELZ_D"]]),
        "acc_z_p": (("PSC_ACCZ_P",), lambda p: p["PSC_ACCZ_P"]),
        "acc_z_i": (("PSC_ACCZ_I",), lambda p: p["PSC_ACCZ_I"]),
        "vel_max": (("WPNAV_SPEED", "WPNAV_SPEED_UP", "WPNAV_SPEED_DN"),
                    lambda p: [p["WPNAV_SPEED"] / 100.0, p["WPNAV_SPEED_UP"] / 100.0, p["WPNAV_SPEED_DN"] / 100.0]),
        "accel_max_xy": (("WPNAV_ACCEL",), lambda p: p["WPNAV_ACCEL"] / 100.0),
        "jerk_max_xy": (("PSC_JERK_XY",), lambda p: p["PSC_JERK_XY"]),
        "accel_max_z": (("WPNAV_ACCEL_Z",), lambda p: p["WPNAV_ACCEL_Z"] / 100.0),
        "jerk_max_z": (("PSC_JERK_Z",), lambda p: p["PSC_JERK_Z"]),
        "max_tilt_deg": (("ANGLE_MAX",), lambda p: p["ANGLE_MAX"] / 100.0),
        "az_min": (("MOT_THST_HOVER",), lambda p: G * (1.0 - 1.0 / p["MOT_THST_HOVER"])),
        "att_p": (("ATC_ANG_RLL_P", "ATC_ANG_PIT_P"), lambda p: [p["ATC_ANG_RLL_P"], p["ATC_ANG_PIT_P"]]),
    },
}

#: every model key a vehicle can supply, over both autopilots
MODEL_KEYS = tuple(dict.fromkeys(k for d in _DERIVE.values() for k in d))


def _check_tables() -> None:
    # the table and the derivations name the same parameters for the same keys
    for ap, rows in TABLES.items():
        by_key: dict[str, set] = {}
        for r in rows:
            by_key.setdefault(r.key, set()).add(r.name)
        need: dict[str, set] = {}
        for key, (ns, _) in _DERIVE[ap].items():
            for n in ns:
                need.setdefault(n, set()).add(key)
        if set(need) != {r.name for r in rows}:
            raise RuntimeError(f"vehicle_params: the {ap} table and its derivations name different parameters")
        for r in rows:
            if r.key not in need[r.name]:
                raise RuntimeError(f"vehicle_params: {ap} {r.name} does not feed {r.key}")


_check_tables()


def names(autopilot: str) -> tuple[str, ...]:
    """The parameter names the model needs from ``autopilot`` ("px4" | "ardupilot")."""
    return tuple(r.name for r in TABLES[_ap(autopilot)])


def _ap(autopilot: str) -> str:
    if autopilot not in TABLES:
        raise ValueError(f"autopilot must be one of {', '.join(TABLES)}, got {autopilot!r}")
    return autopilot


def float32(x: float) -> float:
    """A PARAM_VALUE's float as the value the user set: the shortest decimal that is the
    same float32 (0.4 is sent as 0.4000000059604645; the model gets 0.4)."""
    f = struct.unpack("<f", struct.pack("<f", x))[0]
    if not math.isfinite(f):
        return f
    for digits in range(6, 10):
        s = float(f"{f:.{digits}g}")
        if struct.unpack("<f", struct.pack("<f", s))[0] == f:
            return s
    return f


MAV_PARAM_TYPE_REAL32 = 9
_INT_TYPES = {1: "<B", 2: "<b", 3: "<H", 4: "<h", 5: "<I", 6: "<i"}  # MAV_PARAM_TYPE_(U)INT8..32


def param_float(autopilot: str, value: float, param_type: int) -> float:
    """A PARAM_VALUE's ``param_value`` as the parameter's value.  Floats as sent (through
    ``float32``); integers as each autopilot encodes them: PX4 puts the integer's bytes in
    the float (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE), ArduPilot casts it
    (PARAM_ENCODE_C_CAST)."""
    fmt = _INT_TYPES.get(param_type)
    if fmt is None:
        return float32(value)
    if autopilot == "px4":
        raw = struct.pack("<f", value)
        size = struct.calcsize(fmt)
        return float(struct.unpack(fmt, raw[:size])[0])
    return float(value)


def model_values(autopilot: str, params: dict) -> dict:
    """Model values (guard [vehicle] keys) from the parameters a vehicle reported.

    ``params``: parameter name -> value as reported (extra names are ignored).  A key
    is in the result only when all the parameters it needs are there and finite; the
    values are plain floats and lists (what the configuration holds).
    """
    out = {}
    for key, (needed, fn) in _DERIVE[_ap(autopilot)].items():
        if all(n in params and math.isfinite(float(params[n])) for n in needed):
            try:
                out[key] = fn({n: float(params[n]) for n in needed})
            except ZeroDivisionError:  # a hover thrust of 0: the vehicle's value is unusable
                continue
    return out


def sources(autopilot: str) -> dict[str, tuple[str, ...]]:
    """model key -> the parameter names it is derived from."""
    return {k: ns for k, (ns, _) in _DERIVE[_ap(autopilot)].items()}


def missing(autopilot: str, params: dict) -> dict[str, list[str]]:
    """model key -> the parameter names it still needs (keys complete are left out)."""
    out = {}
    for key, (needed, _) in _DERIVE[_ap(autopilot)].items():
        gap = [n for n in needed if n not in params]
        if gap:
            out[key] = gap
    return out
