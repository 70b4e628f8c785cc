"""The mock vehicle's MAVLink faces on top of the plant (``dynamics``).

Two layers, as in h11:

* ``Vehicle`` is sans-I/O.  ``receive(datagram)`` feeds it the bytes of one UDP
  datagram, ``step()`` advances the plant by one 2 ms step of the vehicle clock and
  emits whatever telemetry falls due, ``take_outbox()`` hands back the datagrams to
  send.  Tests drive it with byte strings.
* ``serve()`` is the I/O loop: one ``links.Link``, wall time mapped onto the vehicle
  clock by ``speed``.

The faces (``Px4Face``, ``ArduPilotFace``) hold what differs between autopilots: the
HEARTBEAT identity and mode numbering, parameter names and encoding, which
SET_POSITION_TARGET_LOCAL_NED type_masks are honoured and in which modes, the
setpoint-loss rule, and the telemetry stream configuration.  ``docs/sitl_mock.md``
lists the behaviour each face models and where it departs from the real autopilot.

Vehicle clock: starts at 0 at boot and advances in integer steps of ``STEP_US``; every
timestamp sent (time_boot_ms, time_usec) is on it, and streams are sampled exactly on
it, at multiples of their interval.  Telemetry noise (``dynamics.Noise``) is applied to
the reported states only; the controller always uses the true state.  The noise of
the sample at vehicle time t depends only on (seed, t), so it does not change with
which streams a client asked for or when.

This module never imports mavguard: it is the other side of the wire.
"""

from __future__ import annotations

import hashlib
import json
import math
import select
import struct
import sys
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Callable, Optional, Sequence

from pymavlink.dialects.v20 import ardupilotmega as M

from .attacks import DisturbanceSchedule
from .dynamics import GRAVITY, HOLD, Noise, Params, Setpoint, State, Vec3, make_plant, position_control

STEP_US = 2000  # plant step: 500 Hz on the vehicle clock
SLOW_TICK_STEPS = 5  # mode logic, timeouts and moving targets at 100 Hz

# SET_POSITION_TARGET_LOCAL_NED type_mask bits (POSITION_TARGET_TYPEMASK)
POS_BITS = 0x007
VEL_BITS = 0x038
ACC_BITS = 0x1C0
FORCE_BIT = 0x200
YAW_BIT = 0x400
YAW_RATE_BIT = 0x800

FRAME_LOCAL_NED = M.MAV_FRAME_LOCAL_NED  # 1
FRAME_LOCAL_OFFSET_NED = M.MAV_FRAME_LOCAL_OFFSET_NED  # 7
FRAME_BODY_NED = M.MAV_FRAME_BODY_NED  # 8
FRAME_BODY_OFFSET_NED = M.MAV_FRAME_BODY_OFFSET_NED  # 9
LOCAL_FRAMES = (FRAME_LOCAL_NED, FRAME_LOCAL_OFFSET_NED, FRAME_BODY_NED, FRAME_BODY_OFFSET_NED)

EARTH_RADIUS = 6378137.0
# MAVLink 2 signing timestamps: units of 10 us since 2015-01-01T00:00:00Z.
SIGNING_EPOCH = 1420070400


def signing_timestamp_now() -> int:
    return int((time.time() - SIGNING_EPOCH) * 100_000)


def parse_signing_key(text: str) -> bytes:
    """A MAVLink 2 signing key as 64 hex digits (32 bytes)."""
    try:
        key = bytes.fromhex(text.strip())
    except ValueError:
        raise ValueError("signing key must be 64 hex digits") from None
    if len(key) != 32:
        raise ValueError(f"signing key must be 32 bytes (64 hex digits), got {len(key)} bytes")
    return key


# --------------------------------------------------------------------------------------
# Wire: tolerant decoding of whole datagrams, packing with our identity
# --------------------------------------------------------------------------------------

DECODE_COUNTERS = ("datagrams", "frames", "bad_prefix", "bad_crc", "malformed", "truncated",
                   "unknown", "unsigned", "bad_signature")


class _VerifyingMAVLink(M.MAVLink):
    """pymavlink's parser, but a frame's signature is checked before its timestamp is stored.

    pymavlink records a stream's signing timestamp before it compares the signature, so
    one forged frame with a future timestamp would make the genuine sender's next frames
    look like replays.  Here only a verified frame moves the stream's timestamp on.
    """

    def check_signature(self, msgbuf, srcSystem, srcComponent):
        h = hashlib.sha256()
        h.update(self.signing.secret_key)
        h.update(msgbuf[:-6])
        if h.digest()[:6] != bytes(msgbuf[-6:]):
            return False
        return super().check_signature(msgbuf, srcSystem, srcComponent)


class Decoder:
    """Decode one UDP datagram at a time with pymavlink's robust parser.

    Garbage is counted, never raised: bytes before a frame marker (``bad_prefix``),
    frames whose CRC does not match (``bad_crc``), frames whose length or flags are
    inconsistent or that pymavlink cannot unpack (``malformed``), a frame cut off by
    the end of the datagram (``truncated``: UDP carries whole frames, so the parser is
    reset between datagrams), message ids the dialect does not know (``unknown``).
    With a signing key, unsigned frames (``unsigned``) and frames whose signature or
    timestamp does not verify (``bad_signature``) are rejected.
    """

    def __init__(self, signing_key: Optional[bytes] = None):
        self.mav = _VerifyingMAVLink(None)
        self.mav.robust_parsing = True
        if signing_key is not None:
            self.mav.signing.secret_key = signing_key
            self.mav.signing.timestamp = signing_timestamp_now()
        self.counters = dict.fromkeys(DECODE_COUNTERS, 0)

    def _reset(self) -> None:
        mav = self.mav
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = M.HEADER_LEN_V1 + 2
        mav.have_prefix_error = False

    def decode(self, data: bytes) -> list:
        c = self.counters
        c["datagrams"] += 1
        self._reset()
        try:
            msgs = self.mav.parse_buffer(data) or []
        except Exception:  # pymavlink should not raise with robust_parsing; never trust it
            c["malformed"] += 1
            self._reset()
            return []
        if self.mav.buf_len() > 0:
            c["truncated"] += 1
        self._reset()
        out = []
        for m in msgs:
            if isinstance(m, M.MAVLink_bad_data):
                reason = str(getattr(m, "reason", ""))
                if reason.startswith("Bad prefix"):
                    c["bad_prefix"] += 1
                elif "CRC" in reason:
                    c["bad_crc"] += 1
                elif "signature" in reason:
                    raw = bytes(m.data)
                    signed = len(raw) > 2 and raw[0] == M.PROTOCOL_MARKER_V2 and raw[2] & M.MAVLINK_IFLAG_SIGNED
                    c["bad_signature" if signed else "unsigned"] += 1
                else:
                    c["malformed"] += 1
            elif isinstance(m, M.MAVLink_unknown):
                c["unknown"] += 1
            else:
                c["frames"] += 1
                out.append(m)
        return out

    @property
    def errors(self) -> int:
        c = self.counters
        return c["bad_prefix"] + c["bad_crc"] + c["malformed"] + c["truncated"] + c["unsigned"] + c["bad_signature"]


class Encoder:
    """Pack messages as MAVLink 2 frames from (sysid, compid), signed if given a key."""

    def __init__(self, sysid: int, compid: int, signing_key: Optional[bytes] = None):
        self.mav = M.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        if signing_key is not None:
            self.mav.signing.secret_key = signing_key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.link_id = 0
            self.mav.signing.timestamp = signing_timestamp_now()

    def pack(self, msg) -> bytes:
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        return buf


def _text(value) -> str:
    if isinstance(value, (bytes, bytearray)):
        value = bytes(value).decode("ascii", errors="replace")
    return str(value).split("\x00", 1)[0]


def _f32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


# --------------------------------------------------------------------------------------
# Parameters
# --------------------------------------------------------------------------------------

REAL32 = M.MAV_PARAM_TYPE_REAL32
INT32 = M.MAV_PARAM_TYPE_INT32
INT16 = M.MAV_PARAM_TYPE_INT16
INT8 = M.MAV_PARAM_TYPE_INT8


@dataclass
class Param:
    name: str
    value: float
    type: int = REAL32
    on_set: Optional[Callable[[float], None]] = None


class ParamTable:
    """An ordered parameter table with a value encoding (PX4 bytewise, ArduPilot C cast)."""

    def __init__(self, bytewise: bool):
        self.bytewise = bytewise
        self._params: dict[str, Param] = {}
        self._order: list[str] = []

    def add(self, name: str, value: float, ptype: int = REAL32, on_set=None) -> None:
        if len(name) > 16:
            raise ValueError(f"parameter name {name!r} is longer than 16 characters")
        if name not in self._params:
            self._order.append(name)
        self._params[name] = Param(name, float(value), ptype, on_set)

    def __contains__(self, name: str) -> bool:
        return name in self._params

    def __len__(self) -> int:
        return len(self._order)

    def get(self, name: str) -> float:
        return self._params[name].value

    def index(self, name: str) -> int:
        return self._order.index(name)

    def by_index(self, i: int) -> Optional[Param]:
        return self._params[self._order[i]] if 0 <= i < len(self._order) else None

    def lookup(self, name: str) -> Optional[Param]:
        return self._params.get(name)

    def names(self) -> list[str]:
        return list(self._order)

    def set(self, name: str, value: float) -> Param:
        p = self._params[name]
        value = float(value)
        if not math.isfinite(value):
            raise ValueError(f"{name} must be finite")
        if p.type != REAL32:
            value = float(int(round(value)))
        p.value = value
        if p.on_set is not None:
            p.on_set(value)
        return p

    def encode(self, p: Param) -> float:
        """The float that goes into PARAM_VALUE.param_value."""
        if p.type == REAL32:
            return p.value
        if self.bytewise:
            return struct.unpack("<f", struct.pack("<i", int(p.value)))[0]
        return float(int(p.value))

    def decode(self, p: Param, wire: float, wire_type: int) -> float:
        """The value a PARAM_SET carries, per this table's encoding."""
        if p.type == REAL32 or wire_type == REAL32:
            return float(wire)
        if self.bytewise:
            return float(struct.unpack("<i", struct.pack("<f", wire))[0])
        return float(wire)


# --------------------------------------------------------------------------------------
# Moving targets (takeoff, land, return): a point travelling at a bounded speed
# --------------------------------------------------------------------------------------

class Ramp:
    """A straight-line target from ``start`` to ``goal``: a trapezoidal speed profile.

    It accelerates at ``accel`` to ``speed``, cruises and decelerates to stop at the
    goal, and hands the controller position, velocity and acceleration feed-forward,
    as an autopilot's trajectory generator does (no overshoot from a velocity step).
    """

    def __init__(self, start: Sequence[float], goal: Sequence[float], speed: float, t0: float,
                 accel: float = 2.0):
        self.start = tuple(start)
        self.goal = tuple(goal)
        d = [g - s for g, s in zip(goal, start)]
        self.dist = math.sqrt(sum(c * c for c in d))
        self.dir = tuple(c / self.dist for c in d) if self.dist > 1e-9 else (0.0, 0.0, 0.0)
        self.accel = a = max(1e-3, float(accel))
        vmax = max(1e-3, float(speed))
        t_a = vmax / a
        if a * t_a * t_a > self.dist:  # never reaches cruise speed
            vmax = math.sqrt(a * self.dist)
            t_a = vmax / a
        self.vmax, self.t_a = vmax, t_a
        self.t_c = max(0.0, (self.dist - a * t_a * t_a) / vmax)
        self.T = 2 * t_a + self.t_c
        self.t0 = t0

    def profile(self, tau: float) -> tuple[float, float, float]:
        """(distance, speed, acceleration) along the line at ``tau`` after the start."""
        a, t_a, t_c, vmax = self.accel, self.t_a, self.t_c, self.vmax
        if tau <= 0:
            return 0.0, 0.0, 0.0
        if tau < t_a:
            return 0.5 * a * tau * tau, a * tau, a
        if tau < t_a + t_c:
            return 0.5 * a * t_a * t_a + vmax * (tau - t_a), vmax, 0.0
        if tau < self.T:
            r = self.T - tau
            return self.dist - 0.5 * a * r * r, a * r, -a
        return self.dist, 0.0, 0.0

    def at(self, t: float) -> tuple[Vec3, Vec3, Vec3]:
        s, v, a = self.profile(t - self.t0)
        e = self.dir
        return (tuple(self.start[i] + e[i] * s for i in range(3)), tuple(e[i] * v for i in range(3)),
                tuple(e[i] * a for i in range(3)))

    def done(self, t: float) -> bool:
        return t - self.t0 >= self.T


# --------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------

@dataclass
class VehicleConfig:
    autopilot: str = "px4"
    sysid: int = 1
    compid: int = 1
    plant: str = "rigid-body"
    params: Params = field(default_factory=Params)
    disturbances: DisturbanceSchedule = field(default_factory=DisturbanceSchedule)
    sigma_p: float = 0.0
    sigma_v: float = 0.0
    sigma_att: float = 0.0
    seed: int = 0
    airborne: bool = False
    initial_position: Optional[Vec3] = None  # NED; default (0,0,0) on the ground, (0,0,-5) airborne
    initial_yaw: float = 0.0
    ground_z: Optional[float] = 0.0  # NED z of the ground plane; None: no ground (the paper's plant)
    speed: float = 1.0  # only used to keep HEARTBEAT >= 1 Hz of wall time when slowed down
    signing_key: Optional[bytes] = None
    param_overrides: dict = field(default_factory=dict)
    home_lat: float = 47.397742  # PX4 SITL's default home (Zurich)
    home_lon: float = 8.545594
    home_alt: float = 488.0  # AMSL [m]
    setpoint_log: Optional[Callable[[dict], None]] = None
    initial_mode: Optional[str] = None  # a face mode name; default per face and start

    def __post_init__(self):
        if self.autopilot not in FACES:
            raise ValueError(f"autopilot must be one of {', '.join(FACES)}, got {self.autopilot!r}")
        for name in ("sysid", "compid"):
            v = getattr(self, name)
            if not 1 <= int(v) <= 255:
                raise ValueError(f"{name} must be 1..255, got {v}")
        if not self.speed > 0:
            raise ValueError("speed must be positive")


# --------------------------------------------------------------------------------------
# Faces
# --------------------------------------------------------------------------------------

class Face(ABC):
    """What differs between autopilots.  Behaviours: hold, external, takeoff, land, rtl."""

    name = "generic"
    mav_autopilot = M.MAV_AUTOPILOT_GENERIC
    bytewise_params = True
    default_streams: dict[int, float] = {}

    def __init__(self, vehicle: "Vehicle"):
        self.v = vehicle

    # modes ------------------------------------------------------------------------------
    def mode_names(self) -> list[str]:
        return list(self.MODES)

    @abstractmethod
    def custom_mode(self, mode: str) -> int:
        """HEARTBEAT custom_mode of ``mode``."""

    def behaviour(self, mode: str) -> str:
        return self.MODES[mode][1]


class Px4Face(Face):
    """PX4 v1.14-like: custom_mode = main << 16 | sub << 24, OFFBOARD, COM_OF_LOSS_T."""

    name = "px4"
    mav_autopilot = M.MAV_AUTOPILOT_PX4
    bytewise_params = True
    # (main, sub) -> behaviour.  Manual modes have no RC here: they hold position.
    MODES = {
        "manual": ((1, 0), "hold"),
        "altctl": ((2, 0), "hold"),
        "posctl": ((3, 0), "hold"),
        "hold": ((4, 3), "hold"),  # AUTO_LOITER
        "takeoff": ((4, 2), "takeoff"),
        "land": ((4, 6), "land"),
        "rtl": ((4, 5), "rtl"),
        "offboard": ((6, 0), "external"),
        "stabilized": ((7, 0), "hold"),
    }
    # PX4's "normal" MAVLink mode (a GCS link): LOCAL_POSITION_NED at only 1 Hz.
    default_streams = {
        M.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
        M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
        M.MAVLINK_MSG_ID_ATTITUDE: 15.0,
        M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 0.0,
        M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 5.0,
        M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 1.0,
        M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: 1.0,
        M.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
        M.MAVLINK_MSG_ID_VFR_HUD: 4.0,
        M.MAVLINK_MSG_ID_GPS_RAW_INT: 1.0,
        M.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
    }

    def initial_mode(self) -> str:
        return "hold"

    def custom_mode(self, mode: str) -> int:
        main, sub = self.MODES[mode][0]
        return (main << 16) | (sub << 24)

    def mode_from_custom(self, main: int, sub: int) -> Optional[str]:
        if main == 4 and sub in (0, 1):  # AUTO / AUTO_READY: treated as loiter
            return "hold"
        for name, ((mm, ss), _) in self.MODES.items():
            if mm == main and (main != 4 or ss == sub):
                return name
        return None  # e.g. AUTO_MISSION, ACRO: not modelled

    def base_mode_flags(self, mode: str) -> int:
        b = self.MODES[mode][1]
        if mode in ("manual", "stabilized", "altctl", "posctl"):
            return M.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED | M.MAV_MODE_FLAG_STABILIZE_ENABLED
        if b in ("hold", "takeoff", "land", "rtl", "external"):
            return M.MAV_MODE_FLAG_AUTO_ENABLED | M.MAV_MODE_FLAG_GUIDED_ENABLED | M.MAV_MODE_FLAG_STABILIZE_ENABLED
        return 0

    def setup_params(self, t: ParamTable, prm: Params, sysid: int, compid: int) -> None:
        v = self.v
        t.add("MPC_XY_P", prm.kp[0] / prm.kv[0], REAL32, lambda _: v.update_gains())
        t.add("MPC_XY_VEL_P_ACC", prm.kv[0], REAL32, lambda _: v.update_gains())
        t.add("MPC_Z_P", prm.kp[2] / prm.kv[2], REAL32, lambda _: v.update_gains())
        t.add("MPC_Z_VEL_P_ACC", prm.kv[2], REAL32, lambda _: v.update_gains())
        t.add("MPC_TKO_SPEED", 1.5)
        t.add("MPC_LAND_SPEED", 0.7)
        t.add("MPC_XY_VEL_MAX", 12.0)
        t.add("MPC_TILTMAX_AIR", math.degrees(prm.max_tilt) if prm.max_tilt else 45.0)
        t.add("MIS_TAKEOFF_ALT", 2.5)
        t.add("COM_OF_LOSS_T", 1.0)
        t.add("COM_OBL_RC_ACT", 0, INT32)
        t.add("COM_DISARM_LAND", 2.0)
        t.add("COM_DISARM_PRFLT", 10.0)
        t.add("RTL_RETURN_ALT", 60.0)
        t.add("NAV_DLL_ACT", 0, INT32)
        t.add("COM_RC_IN_MODE", 1, INT32)
        t.add("MAV_SYS_ID", sysid, INT32)
        t.add("MAV_COMP_ID", compid, INT32)
        t.add("SYS_AUTOSTART", 10016, INT32)
        t.add("SYS_HITL", 0, INT32)
        t.add("CAL_ACC0_ID", 1310988, INT32)
        t.add("CAL_GYRO0_ID", 1310988, INT32)
        t.add("CAL_MAG0_ID", 197388, INT32)

    def gains(self, t: ParamTable) -> tuple[Vec3, Vec3]:
        kv_xy, kv_z = t.get("MPC_XY_VEL_P_ACC"), t.get("MPC_Z_VEL_P_ACC")
        kp_xy, kp_z = t.get("MPC_XY_P") * kv_xy, t.get("MPC_Z_P") * kv_z
        return (kp_xy, kp_xy, kp_z), (kv_xy, kv_xy, kv_z)

    def takeoff_speed(self) -> float:
        return self.v.params.get("MPC_TKO_SPEED")

    def land_speed(self) -> float:
        return self.v.params.get("MPC_LAND_SPEED")

    def flight_sw_version(self) -> int:
        return (1 << 24) | (14 << 16) | (0 << 8) | 255  # v1.14.0, official release

    def capabilities(self) -> int:
        return (M.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
                | M.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2)


class ArduPilotFace(Face):
    """ArduCopter 4.5-like: copter mode numbers, GUIDED, GUID_TIMEOUT, SRx streams."""

    name = "ardupilot"
    mav_autopilot = M.MAV_AUTOPILOT_ARDUPILOTMEGA
    bytewise_params = False
    MODES = {
        "stabilize": (0, "hold"),
        "althold": (2, "hold"),
        "auto": (3, "hold"),
        "guided": (4, "external"),
        "loiter": (5, "hold"),
        "rtl": (6, "rtl"),
        "land": (9, "land"),
        "poshold": (16, "hold"),
        "brake": (17, "hold"),
    }
    # Stream groups (REQUEST_DATA_STREAM ids and SRx_ names) -> the messages the mock makes.
    GROUPS = {
        "RAW_SENS": (M.MAV_DATA_STREAM_RAW_SENSORS, ()),
        "EXT_STAT": (M.MAV_DATA_STREAM_EXTENDED_STATUS,
                     (M.MAVLINK_MSG_ID_SYS_STATUS, M.MAVLINK_MSG_ID_GPS_RAW_INT,
                      M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED)),
        "RC_CHAN": (M.MAV_DATA_STREAM_RC_CHANNELS, ()),
        "RAW_CTRL": (M.MAV_DATA_STREAM_RAW_CONTROLLER, ()),
        "POSITION": (M.MAV_DATA_STREAM_POSITION,
                     (M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED)),
        "EXTRA1": (M.MAV_DATA_STREAM_EXTRA1, (M.MAVLINK_MSG_ID_ATTITUDE,)),
        "EXTRA2": (M.MAV_DATA_STREAM_EXTRA2, (M.MAVLINK_MSG_ID_VFR_HUD,)),
        "EXTRA3": (M.MAV_DATA_STREAM_EXTRA3, (M.MAVLINK_MSG_ID_SYSTEM_TIME,)),
        "PARAMS": (None, ()),
        "ADSB": (None, ()),
    }
    GROUP_DEFAULTS = {"RAW_SENS": 0, "EXT_STAT": 2, "RC_CHAN": 0, "RAW_CTRL": 0, "POSITION": 2,
                      "EXTRA1": 4, "EXTRA2": 4, "EXTRA3": 2, "PARAMS": 0, "ADSB": 0}

    def initial_mode(self) -> str:
        return "guided" if self.v.airborne_start else "stabilize"

    def custom_mode(self, mode: str) -> int:
        return self.MODES[mode][0]

    def mode_from_custom(self, number: int, _sub: int = 0) -> Optional[str]:
        for name, (n, _) in self.MODES.items():
            if n == number:
                return name
        return None

    def base_mode_flags(self, mode: str) -> int:
        flags = M.MAV_MODE_FLAG_STABILIZE_ENABLED
        if mode in ("guided", "auto", "rtl", "land"):
            flags |= M.MAV_MODE_FLAG_GUIDED_ENABLED
        if mode == "auto":
            flags |= M.MAV_MODE_FLAG_AUTO_ENABLED
        if mode in ("stabilize", "althold", "loiter", "poshold"):
            flags |= M.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        return flags

    def setup_params(self, t: ParamTable, prm: Params, sysid: int, compid: int) -> None:
        v = self.v
        t.add("PSC_POSXY_P", prm.kp[0] / prm.kv[0], REAL32, lambda _: v.update_gains())
        t.add("PSC_VELXY_P", prm.kv[0], REAL32, lambda _: v.update_gains())
        t.add("PSC_POSZ_P", prm.kp[2] / prm.kv[2], REAL32, lambda _: v.update_gains())
        t.add("PSC_VELZ_P", prm.kv[2], REAL32, lambda _: v.update_gains())
        t.add("GUID_TIMEOUT", 3.0)
        t.add("WPNAV_SPEED_UP", 250.0)
        t.add("WPNAV_SPEED_DN", 150.0)
        t.add("LAND_SPEED", 50.0)
        t.add("PILOT_TKOFF_ALT", 0.0)
        t.add("RTL_ALT", 1500, INT32)
        t.add("ANGLE_MAX", int(math.degrees(prm.max_tilt) * 100) if prm.max_tilt else 3000, INT16)
        t.add("DISARM_DELAY", 10, INT8)
        t.add("SYSID_THISMAV", sysid, INT16)
        t.add("SYSID_MYGCS", 255, INT16)
        t.add("FRAME_CLASS", 1, INT8)
        t.add("FRAME_TYPE", 1, INT8)
        for axis, val in zip("XYZ", (0.001, -0.002, 0.0015)):
            t.add(f"INS_GYROFFS_{axis}", val)
            t.add(f"INS_ACCOFFS_{axis}", val * 10)
        for axis, val in zip("XYZ", (12, -35, 40)):
            t.add(f"COMPASS_OFS_{axis}", val)
        for port in range(3):
            for g in self.GROUPS:
                t.add(f"SR{port}_{g}", self.GROUP_DEFAULTS[g], INT16,
                      (lambda _, p=port: v.update_stream_rates()) if port == 0 else None)

    def gains(self, t: ParamTable) -> tuple[Vec3, Vec3]:
        kv_xy, kv_z = t.get("PSC_VELXY_P"), t.get("PSC_VELZ_P")
        kp_xy, kp_z = t.get("PSC_POSXY_P") * kv_xy, t.get("PSC_POSZ_P") * kv_z
        return (kp_xy, kp_xy, kp_z), (kv_xy, kv_xy, kv_z)

    def group_rates(self, t: ParamTable) -> dict[int, float]:
        """Message id -> Hz from the SR0_* parameters (the link is SERIAL0)."""
        out = {}
        for g, (_, msgs) in self.GROUPS.items():
            rate = t.get(f"SR0_{g}")
            for mid in msgs:
                out[mid] = max(out.get(mid, 0.0), rate)
        return out

    def group_for_stream_id(self, stream_id: int) -> list[str]:
        if stream_id == M.MAV_DATA_STREAM_ALL:
            return [g for g, (sid, _) in self.GROUPS.items() if sid is not None]
        return [g for g, (sid, _) in self.GROUPS.items() if sid == stream_id]

    def takeoff_speed(self) -> float:
        return self.v.params.get("WPNAV_SPEED_UP") / 100.0

    def land_speed(self) -> float:
        return self.v.params.get("LAND_SPEED") / 100.0

    def flight_sw_version(self) -> int:
        return (4 << 24) | (5 << 16) | (0 << 8) | 255  # 4.5.0, official

    def capabilities(self) -> int:
        return (M.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
                | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | M.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                | M.MAV_PROTOCOL_CAPABILITY_FLIGHT_TERMINATION
                | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2)


FACES = {"px4": Px4Face, "ardupilot": ArduPilotFace}

STREAMABLE = (
    M.MAVLINK_MSG_ID_HEARTBEAT, M.MAVLINK_MSG_ID_SYS_STATUS, M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
    M.MAVLINK_MSG_ID_ATTITUDE, M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED,
    M.MAVLINK_MSG_ID_HOME_POSITION, M.MAVLINK_MSG_ID_VFR_HUD, M.MAVLINK_MSG_ID_GPS_RAW_INT,
    M.MAVLINK_MSG_ID_SYSTEM_TIME,
)

SENSORS = (M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL | M.MAV_SYS_STATUS_SENSOR_3D_MAG
           | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | M.MAV_SYS_STATUS_SENSOR_GPS
           | M.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL | M.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
           | M.MAV_SYS_STATUS_SENSOR_YAW_POSITION | M.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
           | M.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
           | M.MAV_SYS_STATUS_AHRS | M.MAV_SYS_STATUS_PREARM_CHECK)

FORCE_MAGIC = 21196
# Setpoints beyond these are refused as out of range (a quadrotor, not a rocket).
SANE_POSITION = 1.0e5  # m
SANE_VELOCITY = 100.0  # m/s
SANE_ACCEL = 100.0  # m/s^2  # MAV_CMD_COMPONENT_ARM_DISARM param2: force (disarm in flight)


class _Stream:
    __slots__ = ("interval_us", "next_us")

    def __init__(self, interval_us: int, now_us: int):
        self.interval_us = interval_us
        self.next_us = _align(now_us + 1, interval_us)  # the first sample after now


def _align(now_us: int, interval_us: int) -> int:
    """The next multiple of the interval at or after now (streams sample on the clock)."""
    if interval_us <= 0:
        return 1 << 62
    return -(-now_us // interval_us) * interval_us


# --------------------------------------------------------------------------------------
# The vehicle
# --------------------------------------------------------------------------------------

class Vehicle:
    """A sans-I/O MAVLink vehicle: bytes in, ``step()``, bytes out."""

    def __init__(self, config: VehicleConfig):
        self.config = config
        self.face: Face = FACES[config.autopilot](self)
        self.sysid, self.compid = int(config.sysid), int(config.compid)
        self.decoder = Decoder(config.signing_key)
        self.encoder = Encoder(self.sysid, self.compid, config.signing_key)
        self.t_us = 0
        self.steps = 0
        self.outbox: list[bytes] = []
        self.counters = {"commands": 0, "commands_unsupported": 0,
                         "setpoints": 0, "setpoints_rejected": 0, "setpoints_ignored": 0,
                         "params_unknown": 0, "messages_ignored": 0, "not_for_us": 0,
                         "tx_messages": 0, "clock_slips": 0, "diverged": 0}
        prm = config.params
        self.model_params = prm
        ground = config.ground_z
        airborne = config.airborne or ground is None  # without a ground the vehicle can only hover
        if config.initial_position is not None:
            p0 = tuple(float(c) for c in config.initial_position)
        elif airborne:
            p0 = (0.0, 0.0, (ground if ground is not None else 0.0) - 5.0)
        else:
            p0 = (0.0, 0.0, ground if ground is not None else 0.0)
        if ground is not None and p0[2] > ground + 1e-9:
            raise ValueError(f"initial position z={p0[2]} is below the ground (z={ground}); NED z is down")
        self.ground_z = ground
        self.plant = make_plant(config.plant, prm, position=p0, yaw=config.initial_yaw)
        self.disturbances = config.disturbances
        self._dd: Vec3 = (0.0, 0.0, 0.0)
        if not airborne and abs(p0[2] - ground) > 1e-6:
            raise ValueError(f"a start on the ground needs z = {ground} (the ground); use --airborne to start in the air")
        self.on_ground = not airborne
        self.airborne_start = airborne
        self.home: Vec3 = (p0[0], p0[1], ground if ground is not None else 0.0)
        self.armed = airborne
        self.has_flown = airborne
        self.armed_at = 0.0
        self.landed_since: Optional[float] = 0.0 if self.on_ground else None
        # parameters
        self.params = ParamTable(self.face.bytewise_params)
        self.face.setup_params(self.params, prm, self.sysid, self.compid)
        for name, value in config.param_overrides.items():
            if name not in self.params:
                raise ValueError(f"unknown parameter {name!r} for the {self.face.name} face")
            self.params.set(name, value)
        # streams
        self._interval_override: dict[int, int] = {}
        self._streams: dict[int, _Stream] = {}
        self._next_due = 1 << 62
        self.update_stream_rates()
        # modes and setpoints
        self.mode = config.initial_mode or self.face.initial_mode()
        if self.mode not in self.face.MODES:
            raise ValueError(f"unknown initial mode {self.mode!r} for the {self.face.name} face; "
                             f"choose one of {', '.join(self.face.MODES)}")
        self.external: Optional[Setpoint] = None  # the last accepted offboard/guided setpoint
        self.external_kind = "none"
        self.last_external_t: Optional[float] = None  # vehicle time of the last valid setpoint
        self.hold_position: Vec3 = p0
        self.hold_yaw: Optional[float] = None
        self.ramp: Optional[Ramp] = None
        self.rtl_phase = ""
        self.takeoff_goal: Optional[Vec3] = None
        self._stopped_by_timeout = False
        self._enter_mode(self.mode, announce=False)
        if self.face.behaviour(self.mode) == "external":
            self.last_external_t = 0.0  # booted in OFFBOARD: setpoints due within COM_OF_LOSS_T
        self._sp_cache: Optional[Setpoint] = None
        self._noise_cache: tuple[int, Optional[State]] = (-1, None)
        self._boot_wall = time.time()
        self._send(self._build(M.MAVLINK_MSG_ID_HEARTBEAT))  # announce at boot, then at 1 Hz
        self.statustext("%s mock ready" % ("PX4" if self.face.name == "px4" else "ArduCopter"),
                        M.MAV_SEVERITY_INFO)

    # ----------------------------------------------------------------------------------
    # time and state
    # ----------------------------------------------------------------------------------
    @property
    def t(self) -> float:
        return self.t_us * 1e-6

    @property
    def true_state(self) -> State:
        s = self.plant.state
        if self.on_ground:
            p = s.position
            return State((p[0], p[1], self.ground_z), (0.0, 0.0, 0.0), (0.0, 0.0, s.attitude[2]),
                         (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), s.attitude_target, 0.0, (0.0, 0.0, 0.0))
        return s

    def reported_state(self) -> State:
        """The state as telemetry reports it (noise per vehicle-time sample)."""
        k, cached = self._noise_cache
        if k == self.t_us and cached is not None:
            return cached
        s = self.true_state
        c = self.config
        if c.sigma_p or c.sigma_v or c.sigma_att:
            s = Noise(c.sigma_p, c.sigma_v, c.sigma_att, seed=(c.seed * 1_000_003 + self.t_us // STEP_US)).apply(s)
        self._noise_cache = (self.t_us, s)
        return s

    @property
    def yaw(self) -> float:
        return self.plant.state.attitude[2]

    def update_gains(self) -> None:
        kp, kv = self.face.gains(self.params)
        self.model_params.kp = kp
        self.model_params.kv = kv

    def update_stream_rates(self) -> None:
        if isinstance(self.face, ArduPilotFace):
            rates = self.face.group_rates(self.params)
        else:
            rates = dict(self.face.default_streams)
        hb = int(1e6 * min(1.0, self.config.speed))
        wanted: dict[int, int] = {M.MAVLINK_MSG_ID_HEARTBEAT: hb}
        for mid, hz in rates.items():
            wanted[mid] = int(round(1e6 / hz)) if hz > 0 else 0
        wanted.update(self._interval_override)
        for mid, iv in wanted.items():
            iv = max(STEP_US, iv) if iv > 0 else 0
            st = self._streams.get(mid)
            if iv <= 0:
                self._streams.pop(mid, None)
            elif st is None or st.interval_us != iv:
                self._streams[mid] = _Stream(iv, self.t_us)
        for mid in list(self._streams):
            if mid not in wanted:
                del self._streams[mid]
        self._next_due = min((s.next_us for s in self._streams.values()), default=1 << 62)

    def stream_interval_us(self, msgid: int) -> int:
        st = self._streams.get(msgid)
        return st.interval_us if st else -1

    # ----------------------------------------------------------------------------------
    # stepping
    # ----------------------------------------------------------------------------------
    def step(self) -> None:
        """Advance the vehicle clock by one step (STEP_US) and emit due telemetry."""
        if self.steps % SLOW_TICK_STEPS == 0:
            self._slow_tick()
        t = self.t
        dd = self.disturbances.at(t) if self.disturbances.windows else (0.0, 0.0, 0.0)
        if dd != self._dd:
            self._dd = dd
            self.plant.set_disturbance(dd)
        sp = self._control_setpoint()
        if sp is not self._sp_cache:
            self.plant.set_setpoint(sp)
            self._sp_cache = sp
        dt = STEP_US * 1e-6
        if self.on_ground:
            if self.armed:
                p = self.plant.state.position
                a = position_control(sp, (p[0], p[1], self.ground_z), (0.0, 0.0, 0.0), self.model_params)
                if a[2] < -0.2:
                    self._lift_off()
        if not self.on_ground:
            self.plant.step(dt)
            z = self.plant.state.position[2]
            if not math.isfinite(z) or not all(map(math.isfinite, self.plant.state.velocity)):
                self._diverged()
            elif self.ground_z is not None and z > self.ground_z:
                self._touch_down()
        self.t_us += STEP_US
        self.steps += 1
        if self.t_us >= self._next_due:
            self._emit_due()

    def _lift_off(self) -> None:
        p = self.plant.state.position
        self.plant.reset((p[0], p[1], self.ground_z), yaw=self.plant.state.attitude[2])
        self.on_ground = False
        self.landed_since = None
        self.has_flown = True
        self.statustext("Takeoff detected", M.MAV_SEVERITY_INFO)

    def _touch_down(self) -> None:
        s = self.plant.state
        self.plant.reset((s.position[0], s.position[1], self.ground_z), yaw=s.attitude[2])
        self.on_ground = True
        self.landed_since = self.t
        self._sp_cache = None
        self.statustext("Landing detected", M.MAV_SEVERITY_INFO)
        if self.mode in ("land", "rtl") and isinstance(self.face, ArduPilotFace):
            self.disarm("landed")

    def _diverged(self) -> None:
        """The plant's state is no longer finite: the vehicle is lost.  Put it back at rest
        on the ground (or hovering, without a ground) at home, disarmed, and say so."""
        self.counters["diverged"] += 1
        p = self.home if self.ground_z is not None else self.hold_position
        self.plant.reset(p if all(map(math.isfinite, p)) else (0.0, 0.0, 0.0), yaw=0.0)
        self._sp_cache = None
        self.statustext("Vehicle lost: state diverged, reset at home", M.MAV_SEVERITY_EMERGENCY)
        if self.ground_z is not None:
            self.on_ground = True
            self.landed_since = self.t
            self.armed = False
            self._enter_mode(self.face.initial_mode() if not self.airborne_start else self.mode, announce=False)
        else:
            self.hold_position = p
            self.external = None
            self._enter_mode(self.mode, announce=False)

    def _slow_tick(self) -> None:
        t = self.t
        prm = self.params
        beh = self.face.behaviour(self.mode)
        # setpoint loss
        if beh == "external":
            if isinstance(self.face, Px4Face):
                loss = prm.get("COM_OF_LOSS_T")
                if self.last_external_t is None or t - self.last_external_t > loss:
                    self._offboard_lost()
            else:
                timeout = prm.get("GUID_TIMEOUT")
                if (self.external is not None and self.external_kind in ("vel", "acc", "posvel")
                        and self.last_external_t is not None and t - self.last_external_t > timeout):
                    self._guided_stop("GUID_TIMEOUT", announce=True)
        # takeoff / land / rtl progress
        if beh == "takeoff" and self.ramp is not None and not self.on_ground:
            p = self.plant.state.position
            if self.ramp.done(t) and abs(p[2] - self.ramp.goal[2]) < 0.1:
                self.hold_position = self.ramp.goal
                self.ramp = None
                self.statustext("Takeoff complete", M.MAV_SEVERITY_INFO)
                self._enter_mode("hold")
        if beh == "rtl" and self.rtl_phase == "return" and self.ramp is not None and self.ramp.done(t):
            p = self.plant.state.position
            if math.dist(p, self.ramp.goal) < 0.3:
                self._start_descent()
        if isinstance(self.face, ArduPilotFace) and beh == "external" and self.ramp is not None:
            # GUIDED takeoff in progress
            p = self.plant.state.position
            if self.ramp.done(t) and abs(p[2] - self.ramp.goal[2]) < 0.1:
                self.external = Setpoint(self.ramp.goal, yaw=self.hold_yaw)
                self.external_kind = "pos"
                self.ramp = None
                self.statustext("Takeoff complete", M.MAV_SEVERITY_INFO)
        # auto-disarm on the ground
        if self.armed and self.on_ground and self.landed_since is not None:
            landed_for = t - self.landed_since
            if isinstance(self.face, Px4Face):
                limit = prm.get("COM_DISARM_LAND") if self.has_flown else prm.get("COM_DISARM_PRFLT")
                if limit > 0 and landed_for > limit:
                    self.disarm("auto disarm on land" if self.has_flown else "auto preflight disarming")
            else:
                delay = prm.get("DISARM_DELAY")
                if delay > 0 and landed_for > delay:
                    self.disarm("auto disarm")

    def _control_setpoint(self) -> Setpoint:
        """What the position controller tracks now (mode behaviour)."""
        if not self.armed:
            if self.on_ground:
                p = self.plant.state.position
                g = (p[0], p[1], self.ground_z)
                return self._cached(("idle", g), lambda: Setpoint(g))
            # motors off in the air: zero thrust, the body falls
            return self._cached(("fall",), lambda: Setpoint(acceleration=(0.0, 0.0, GRAVITY)))
        beh = self.face.behaviour(self.mode)
        if self.ramp is not None and beh in ("takeoff", "land", "rtl", "external"):
            key = ("ramp", id(self.ramp), self.steps // SLOW_TICK_STEPS)
            return self._cached(key, lambda: self._ramp_setpoint())
        if beh == "external" and self.external is not None:
            return self.external
        key = ("hold", self.hold_position, self.hold_yaw)
        return self._cached(key, lambda: Setpoint(self.hold_position, yaw=self.hold_yaw))

    def _ramp_setpoint(self) -> Setpoint:
        p, v, a = self.ramp.at(self.t)
        return Setpoint(p, v, a, yaw=self.hold_yaw)

    _cache_key = None
    _cache_sp: Setpoint = HOLD

    def _cached(self, key, make) -> Setpoint:
        if key != self._cache_key:
            self._cache_key = key
            self._cache_sp = make()
        return self._cache_sp

    # ----------------------------------------------------------------------------------
    # modes, arming
    # ----------------------------------------------------------------------------------
    def _enter_mode(self, mode: str, announce: bool = True) -> None:
        prev = getattr(self, "mode", None)
        self.mode = mode
        beh = self.face.behaviour(mode)
        s = self.plant.state
        p = (s.position[0], s.position[1], self.ground_z) if self.on_ground else s.position
        self.ramp = None
        self.rtl_phase = ""
        if beh == "hold":
            if not (prev == "takeoff" and mode == "hold"):
                self.hold_position = p
            self.hold_yaw = s.attitude[2]
        elif beh == "takeoff":
            alt = self.takeoff_goal if self.takeoff_goal is not None else \
                (p[0], p[1], self.home[2] - self.params.get("MIS_TAKEOFF_ALT"))
            self.ramp = Ramp(p, alt, self.face.takeoff_speed(), self.t)
            self.hold_yaw = s.attitude[2]
            self.takeoff_goal = None
        elif beh == "land":
            self._start_descent()
        elif beh == "rtl":
            if isinstance(self.face, Px4Face):
                alt = self.home[2] - self.params.get("RTL_RETURN_ALT")
            else:
                alt = self.home[2] - self.params.get("RTL_ALT") / 100.0
            goal = (self.home[0], self.home[1], min(p[2], alt))
            self.rtl_phase = "return"
            self.ramp = Ramp(p, goal, 5.0, self.t)
            self.hold_yaw = s.attitude[2]
        elif beh == "external":
            if isinstance(self.face, ArduPilotFace) and prev != mode:
                # entering GUIDED: hold where we are until a target arrives
                self.external = Setpoint(p, yaw=s.attitude[2])
                self.external_kind = "pos"
        if announce and prev != mode:
            self.statustext(f"Mode changed to {mode.upper()}", M.MAV_SEVERITY_INFO)

    def _start_descent(self) -> None:
        s = self.plant.state
        p = s.position
        below = (self.ground_z + 0.5) if self.ground_z is not None else self.home[2]
        self.rtl_phase = "land"
        self.ramp = Ramp(p, (p[0], p[1], below), self.face.land_speed(), self.t)
        self.hold_yaw = s.attitude[2]

    def _offboard_lost(self) -> None:
        action = int(self.params.get("COM_OBL_RC_ACT"))
        target = {3: "rtl", 4: "land"}.get(action, "hold")
        self.statustext("Failsafe: no offboard signal, switching to %s" % target.upper(),
                        M.MAV_SEVERITY_WARNING)
        self._enter_mode(target)

    def _guided_stop(self, why: str, announce: bool = False) -> None:
        s = self.plant.state
        self.external = Setpoint(s.position, yaw=s.attitude[2])
        self.external_kind = "pos"
        if announce:
            self.statustext(f"Guided: stopping ({why})", M.MAV_SEVERITY_WARNING)

    def arm(self) -> int:
        if self.armed:
            return M.MAV_RESULT_ACCEPTED
        if isinstance(self.face, ArduPilotFace) and self.mode in ("rtl", "land", "auto"):
            self.statustext("Arm: Mode not armable", M.MAV_SEVERITY_CRITICAL)
            return M.MAV_RESULT_FAILED
        self.armed = True
        self.armed_at = self.t
        self.has_flown = not self.on_ground
        if self.on_ground:
            self.landed_since = self.t
        self._sp_cache = None
        self.statustext("Armed by external command", M.MAV_SEVERITY_INFO)
        return M.MAV_RESULT_ACCEPTED

    def disarm(self, why: str = "external command", force: bool = False) -> int:
        if not self.armed:
            return M.MAV_RESULT_ACCEPTED
        if not self.on_ground and not force:
            self.statustext("Disarming denied: not landed", M.MAV_SEVERITY_CRITICAL)
            return M.MAV_RESULT_DENIED if isinstance(self.face, Px4Face) else M.MAV_RESULT_FAILED
        self.armed = False
        self._sp_cache = None
        self.statustext(f"Disarmed by {why}", M.MAV_SEVERITY_INFO)
        if isinstance(self.face, Px4Face) and self.mode in ("land", "rtl", "takeoff"):
            self._enter_mode("hold", announce=False)
        return M.MAV_RESULT_ACCEPTED

    def request_mode(self, mode: Optional[str]) -> int:
        if mode is None:
            return M.MAV_RESULT_UNSUPPORTED
        beh = self.face.behaviour(mode)
        if isinstance(self.face, Px4Face) and beh == "external" and self.mode != mode:
            loss = self.params.get("COM_OF_LOSS_T")
            if self.last_external_t is None or self.t - self.last_external_t > loss:
                self.statustext("Switching to Offboard is currently not available", M.MAV_SEVERITY_CRITICAL)
                return M.MAV_RESULT_DENIED
        if isinstance(self.face, ArduPilotFace) and mode == "auto":
            self.statustext("Mode change to AUTO failed: no mission", M.MAV_SEVERITY_WARNING)
            return M.MAV_RESULT_FAILED
        if mode in ("takeoff",) and not self.armed:
            return M.MAV_RESULT_DENIED
        if beh in ("land", "rtl", "takeoff") and self.on_ground and beh != "takeoff":
            # nothing to do on the ground, as PX4 and ArduPilot accept and stay landed
            self.mode = mode
            self.ramp = None
            return M.MAV_RESULT_ACCEPTED
        if mode != self.mode:
            self._enter_mode(mode)
        return M.MAV_RESULT_ACCEPTED

    # ----------------------------------------------------------------------------------
    # receiving
    # ----------------------------------------------------------------------------------
    def receive(self, data: bytes) -> bool:
        """Handle one datagram; True if it held at least one valid frame."""
        msgs = self.decoder.decode(data)
        for m in msgs:
            try:
                self._handle(m)
            except Exception as exc:  # a bug here must not take the vehicle down
                self.counters["messages_ignored"] += 1
                print(f"sitl-mock vehicle: error handling {m.get_type()}: {exc!r}", file=sys.stderr)
        return bool(msgs)

    def _for_us(self, ts: int, tc: Optional[int]) -> bool:
        if ts not in (0, self.sysid):
            return False
        if tc is not None and tc not in (0, self.compid):
            return False
        return True

    def _handle(self, m) -> None:
        mid = m.get_msgId()
        if mid == M.MAVLINK_MSG_ID_HEARTBEAT:
            return
        if mid == M.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED:
            return self._on_setpoint(m)
        if mid == M.MAVLINK_MSG_ID_COMMAND_LONG:
            if not self._for_us(m.target_system, m.target_component):
                self.counters["not_for_us"] += 1
                return
            p = (m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7)
            return self._on_command(m, m.command, p, False)
        if mid == M.MAVLINK_MSG_ID_COMMAND_INT:
            if not self._for_us(m.target_system, m.target_component):
                self.counters["not_for_us"] += 1
                return
            p = (m.param1, m.param2, m.param3, m.param4, float(m.x), float(m.y), m.z)
            return self._on_command(m, m.command, p, True)
        if mid == M.MAVLINK_MSG_ID_SET_MODE:
            if m.target_system not in (0, self.sysid):
                self.counters["not_for_us"] += 1
                return
            res = self._set_mode(m.base_mode, m.custom_mode)
            self._ack(m, M.MAVLINK_MSG_ID_SET_MODE, res)
            return
        if mid == M.MAVLINK_MSG_ID_PARAM_REQUEST_LIST:
            if self._for_us(m.target_system, m.target_component):
                for i in range(len(self.params)):
                    self._send_param(self.params.by_index(i))
            return
        if mid == M.MAVLINK_MSG_ID_PARAM_REQUEST_READ:
            if not self._for_us(m.target_system, m.target_component):
                return
            p = self.params.by_index(m.param_index) if m.param_index >= 0 else \
                self.params.lookup(_text(m.param_id))
            if p is None:
                self.counters["params_unknown"] += 1
            else:
                self._send_param(p)
            return
        if mid == M.MAVLINK_MSG_ID_PARAM_SET:
            if not self._for_us(m.target_system, m.target_component):
                return
            p = self.params.lookup(_text(m.param_id))
            if p is None:
                self.counters["params_unknown"] += 1
                return
            try:
                self.params.set(p.name, self.params.decode(p, m.param_value, m.param_type))
            except ValueError:
                pass  # answer with the value kept, as autopilots do
            self._send_param(p)
            return
        if mid == M.MAVLINK_MSG_ID_REQUEST_DATA_STREAM:
            if isinstance(self.face, ArduPilotFace) and self._for_us(m.target_system, m.target_component):
                rate = m.req_message_rate if m.start_stop else 0
                for g in self.face.group_for_stream_id(m.req_stream_id):
                    self.params.set(f"SR0_{g}", rate)
            return
        if mid == M.MAVLINK_MSG_ID_TIMESYNC:
            if m.tc1 == 0:
                self._send(self.encoder.mav.timesync_encode(self.t_us * 1000, m.ts1))
            return
        if mid == M.MAVLINK_MSG_ID_PING:
            if m.target_system == 0 and m.target_component == 0:
                self._send(self.encoder.mav.ping_encode(m.time_usec, m.seq, m.get_srcSystem(), m.get_srcComponent()))
            return
        self.counters["messages_ignored"] += 1

    # setpoints --------------------------------------------------------------------------
    def _on_setpoint(self, m) -> None:
        if not self._for_us(m.target_system, m.target_component):
            self.counters["not_for_us"] += 1
            return
        sp, kind, reason = self._parse_setpoint(m)
        is_ap = isinstance(self.face, ArduPilotFace)
        in_ext = self.face.behaviour(self.mode) == "external"
        if is_ap and not in_ext:
            accepted, reason = False, reason or "not in GUIDED"
            self.counters["setpoints_ignored"] += 1
        elif sp is None:
            accepted = False
            self.counters["setpoints_rejected"] += 1
            if is_ap:
                self._guided_stop(reason)  # ArduCopter: "input is not valid so stop"
        else:
            accepted = True
            self.counters["setpoints"] += 1
            self.external = sp
            self.external_kind = kind
            self.last_external_t = self.t
            if is_ap:
                self.ramp = None  # a new target ends a GUIDED takeoff
        log = self.config.setpoint_log
        if log is not None:
            rec = {"t": round(self.t, 6), "sysid": m.get_srcSystem(), "compid": m.get_srcComponent(),
                   "seq": m.get_seq(), "time_boot_ms": m.time_boot_ms, "frame": m.coordinate_frame,
                   "type_mask": m.type_mask, "accepted": accepted, "mode": self.mode}
            for name in ("x", "y", "z", "vx", "vy", "vz", "afx", "afy", "afz", "yaw"):
                rec[name] = getattr(m, name)
            if reason:
                rec["reason"] = reason
            log(rec)

    def _parse_setpoint(self, m) -> tuple[Optional[Setpoint], str, str]:
        """SET_POSITION_TARGET_LOCAL_NED -> (Setpoint in local NED, kind, reject reason)."""
        mask = m.type_mask
        frame = m.coordinate_frame
        is_ap = isinstance(self.face, ArduPilotFace)
        if frame not in LOCAL_FRAMES:
            return None, "", f"unsupported frame {frame}"

        def group(bits):
            b = mask & bits
            if b == 0:
                return True
            if b == bits or is_ap:  # ArduPilot ignores a group if any of its bits is set
                return False
            return None  # PX4: per-axis masks are not modelled

        pos_on, vel_on, acc_on = group(POS_BITS), group(VEL_BITS), group(ACC_BITS)
        if None in (pos_on, vel_on, acc_on):
            return None, "", "per-axis type_mask not supported"
        if acc_on and mask & FORCE_BIT:
            return None, "", "force setpoints not supported"
        if not (pos_on or vel_on or acc_on):
            return None, "", "no field present"
        if is_ap and pos_on and acc_on and not vel_on:
            return None, "", "position+acceleration without velocity"
        pos = (m.x, m.y, m.z) if pos_on else None
        vel = (m.vx, m.vy, m.vz) if vel_on else None
        acc = (m.afx, m.afy, m.afz) if acc_on else None
        for vec, limit in ((pos, SANE_POSITION), (vel, SANE_VELOCITY), (acc, SANE_ACCEL)):
            if vec is not None and not all(math.isfinite(c) for c in vec):
                return None, "", "non-finite value"
            if vec is not None and max(abs(c) for c in vec) > limit:
                return None, "", "value out of range"
        yaw_now = self.yaw
        body = frame in (FRAME_BODY_NED, FRAME_BODY_OFFSET_NED)
        if body:
            c, s = math.cos(yaw_now), math.sin(yaw_now)

            def rot(vec):
                return (c * vec[0] - s * vec[1], s * vec[0] + c * vec[1], vec[2])

            pos = rot(pos) if pos is not None else None
            vel = rot(vel) if vel is not None else None
            acc = rot(acc) if acc is not None else None
        if pos is not None and frame != FRAME_LOCAL_NED:
            p = self.plant.state.position
            pos = (p[0] + pos[0], p[1] + pos[1], p[2] + pos[2])
        yaw = None
        if not mask & YAW_BIT and math.isfinite(m.yaw):
            yaw = yaw_now + m.yaw if body else m.yaw
        else:
            yaw = self.hold_yaw if self.hold_yaw is not None else yaw_now
        kind = ("pos" if pos is not None else "") + ("vel" if vel is not None else "") + \
            ("acc" if acc is not None else "")
        kind = {"pos": "pos", "posvel": "posvel", "posvelacc": "posvel", "posacc": "posvel",
                "vel": "vel", "velacc": "vel", "acc": "acc"}[kind]
        try:
            return Setpoint(pos, vel, acc, yaw), kind, ""
        except ValueError as exc:
            return None, "", str(exc)

    # commands ---------------------------------------------------------------------------
    def _ack(self, m, command: int, result: int) -> None:
        self._send(self.encoder.mav.command_ack_encode(command, result, 0, 0, m.get_srcSystem(),
                                                       m.get_srcComponent()))

    def _on_command(self, m, cmd: int, p: tuple, is_int: bool) -> None:
        self.counters["commands"] += 1
        try:
            res = self._command(m, cmd, p)
        except (ValueError, OverflowError):
            res = M.MAV_RESULT_DENIED
        if res is None:
            res = M.MAV_RESULT_UNSUPPORTED
        if res == M.MAV_RESULT_UNSUPPORTED:
            self.counters["commands_unsupported"] += 1
        self._ack(m, cmd, res)

    def _command(self, m, cmd: int, p: tuple) -> Optional[int]:
        nan = math.isnan
        if cmd == M.MAV_CMD_COMPONENT_ARM_DISARM:
            if nan(p[0]):
                return M.MAV_RESULT_DENIED
            if p[0] >= 0.5:
                return self.arm()
            return self.disarm(force=(not nan(p[1]) and int(p[1]) == FORCE_MAGIC))
        if cmd == M.MAV_CMD_DO_SET_MODE:
            if nan(p[0]) or not int(p[0]) & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return M.MAV_RESULT_UNSUPPORTED
            main = 0 if nan(p[1]) else int(p[1])
            sub = 0 if nan(p[2]) else int(p[2])
            if isinstance(self.face, Px4Face):
                return self.request_mode(self.face.mode_from_custom(main, sub))
            return self.request_mode(self.face.mode_from_custom(main))
        if cmd == M.MAV_CMD_NAV_TAKEOFF:
            return self._takeoff(p[6])
        if cmd == M.MAV_CMD_NAV_LAND:
            return self.request_mode("land")
        if cmd == M.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return self.request_mode("rtl")
        if cmd == M.MAV_CMD_NAV_LOITER_UNLIM and isinstance(self.face, Px4Face):
            return self.request_mode("hold")
        if cmd == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            if nan(p[0]) or nan(p[1]):
                return M.MAV_RESULT_DENIED
            mid, iv = int(p[0]), float(p[1])
            if mid not in STREAMABLE:
                return M.MAV_RESULT_UNSUPPORTED
            if iv == 0:
                self._interval_override.pop(mid, None)
            elif iv < 0:
                self._interval_override[mid] = 0
            else:
                self._interval_override[mid] = int(iv)
            self.update_stream_rates()
            return M.MAV_RESULT_ACCEPTED
        if cmd == M.MAV_CMD_GET_MESSAGE_INTERVAL:
            if nan(p[0]):
                return M.MAV_RESULT_DENIED
            mid = int(p[0])
            iv = self.stream_interval_us(mid) if mid in STREAMABLE else 0
            self._send(self.encoder.mav.message_interval_encode(mid, iv))
            return M.MAV_RESULT_ACCEPTED
        if cmd == M.MAV_CMD_REQUEST_MESSAGE:
            if nan(p[0]):
                return M.MAV_RESULT_DENIED
            msg = self._build(int(p[0]))
            if msg is None:
                return M.MAV_RESULT_UNSUPPORTED
            self._send(msg)
            return M.MAV_RESULT_ACCEPTED
        if cmd == M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._send(self._build(M.MAVLINK_MSG_ID_AUTOPILOT_VERSION))
            return M.MAV_RESULT_ACCEPTED
        if cmd == M.MAV_CMD_GET_HOME_POSITION:
            self._send(self._build(M.MAVLINK_MSG_ID_HOME_POSITION))
            return M.MAV_RESULT_ACCEPTED
        return None

    def _takeoff(self, alt: float) -> int:
        if not self.armed:
            self.statustext("Takeoff denied: disarmed", M.MAV_SEVERITY_CRITICAL)
            return M.MAV_RESULT_DENIED if isinstance(self.face, Px4Face) else M.MAV_RESULT_FAILED
        s = self.true_state
        p = s.position
        if isinstance(self.face, Px4Face):
            # param7: AMSL altitude; NaN (or not above home): MIS_TAKEOFF_ALT above home
            if math.isnan(alt) or alt <= self.config.home_alt:
                z = self.home[2] - self.params.get("MIS_TAKEOFF_ALT")
            else:
                z = self.home[2] - (alt - self.config.home_alt)
            self.takeoff_goal = (p[0], p[1], min(z, p[2]))
            self._enter_mode("takeoff")
            return M.MAV_RESULT_ACCEPTED
        # ArduCopter: GUIDED only, param7 metres above home, only from the ground
        if self.mode != "guided":
            return M.MAV_RESULT_FAILED
        if not self.on_ground:
            return M.MAV_RESULT_FAILED
        if math.isnan(alt) or alt <= 0:
            alt = self.params.get("PILOT_TKOFF_ALT") / 100.0 or 2.5
        goal = (p[0], p[1], self.home[2] - alt)
        self.ramp = Ramp(p, goal, self.face.takeoff_speed(), self.t)
        self.hold_yaw = s.attitude[2]
        return M.MAV_RESULT_ACCEPTED

    def _set_mode(self, base_mode: int, custom_mode: int) -> int:
        if not base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return M.MAV_RESULT_UNSUPPORTED
        if isinstance(self.face, Px4Face):
            main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
            return self.request_mode(self.face.mode_from_custom(main, sub))
        return self.request_mode(self.face.mode_from_custom(custom_mode))

    # ----------------------------------------------------------------------------------
    # sending
    # ----------------------------------------------------------------------------------
    def _send(self, msg) -> None:
        if msg is None:
            return
        self.outbox.append(self.encoder.pack(msg))
        self.counters["tx_messages"] += 1

    def take_outbox(self) -> list[bytes]:
        out, self.outbox = self.outbox, []
        return out

    def statustext(self, text: str, severity: int = M.MAV_SEVERITY_INFO) -> None:
        self._send(self.encoder.mav.statustext_encode(severity, text.encode("ascii", "replace")[:50]))

    def _send_param(self, p: Param) -> None:
        self._send(self.encoder.mav.param_value_encode(p.name.encode(), self.params.encode(p), p.type,
                                                       len(self.params), self.params.index(p.name)))

    def _emit_due(self) -> None:
        now = self.t_us
        for mid, st in self._streams.items():
            if st.next_us <= now:
                self._send(self._build(mid))
                st.next_us += st.interval_us
                if st.next_us <= now:  # fell behind (interval shorter than a step)
                    st.next_us = _align(now + 1, st.interval_us)
        self._next_due = min((s.next_us for s in self._streams.values()), default=1 << 62)

    # message builders -------------------------------------------------------------------
    def landed_state(self) -> int:
        if self.on_ground:
            return M.MAV_LANDED_STATE_ON_GROUND
        beh = self.face.behaviour(self.mode)
        if beh == "takeoff" or (beh == "external" and self.ramp is not None):
            return M.MAV_LANDED_STATE_TAKEOFF
        if beh == "land" or (beh == "rtl" and self.rtl_phase == "land"):
            return M.MAV_LANDED_STATE_LANDING
        return M.MAV_LANDED_STATE_IN_AIR

    def _latlon(self, p: Sequence[float]) -> tuple[int, int, int]:
        c = self.config
        lat = c.home_lat + math.degrees(p[0] / EARTH_RADIUS)
        lon = c.home_lon + math.degrees(p[1] / (EARTH_RADIUS * math.cos(math.radians(c.home_lat))))
        alt = c.home_alt + (self.home[2] - p[2])
        return int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000))

    def _build(self, mid: int):
        enc = self.encoder.mav
        ms = (self.t_us // 1000) & 0xFFFFFFFF
        if mid == M.MAVLINK_MSG_ID_HEARTBEAT:
            base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | self.face.base_mode_flags(self.mode)
            if self.armed:
                base |= M.MAV_MODE_FLAG_SAFETY_ARMED
            status = M.MAV_STATE_ACTIVE if self.armed else M.MAV_STATE_STANDBY
            return enc.heartbeat_encode(M.MAV_TYPE_QUADROTOR, self.face.mav_autopilot, base,
                                        self.face.custom_mode(self.mode), status, 3)
        if mid == M.MAVLINK_MSG_ID_SYS_STATUS:
            errors = min(self.decoder.errors, 65535)
            return enc.sys_status_encode(SENSORS, SENSORS, SENSORS, 250, 12150, -1, 100, 0, errors, 0, 0, 0, 0)
        if mid == M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            return enc.extended_sys_state_encode(M.MAV_VTOL_STATE_UNDEFINED, self.landed_state())
        if mid == M.MAVLINK_MSG_ID_SYSTEM_TIME:
            unix_us = int((self._boot_wall + self.t) * 1e6)
            return enc.system_time_encode(unix_us, ms)
        if mid == M.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            uid = 0x4D4F434B00000000 | (self.sysid << 8) | self.compid
            return enc.autopilot_version_encode(self.face.capabilities(), self.face.flight_sw_version(), 0, 0, 0,
                                                [0] * 8, [0] * 8, [0] * 8, 0x26AC, 0x11, uid)
        if mid == M.MAVLINK_MSG_ID_HOME_POSITION:
            lat, lon, alt = self._latlon(self.home)
            return enc.home_position_encode(lat, lon, alt, self.home[0], self.home[1], self.home[2],
                                            [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, self.t_us)
        if mid == M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED:
            sp = self._control_setpoint()
            mask = 0
            p = sp.position
            v = sp.velocity
            a = sp.acceleration
            if p is None:
                mask |= POS_BITS
                p = (0.0, 0.0, 0.0)
            if v is None:
                mask |= VEL_BITS
                v = (0.0, 0.0, 0.0)
            if a is None:
                mask |= ACC_BITS
                a = (0.0, 0.0, 0.0)
            yaw = sp.yaw
            if yaw is None:
                mask |= YAW_BIT
                yaw = 0.0
            mask |= YAW_RATE_BIT
            return enc.position_target_local_ned_encode(ms, FRAME_LOCAL_NED, mask, *p, *v, *a, yaw, 0.0)
        s = self.reported_state()
        if mid == M.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            return enc.local_position_ned_encode(ms, *s.position, *s.velocity)
        if mid == M.MAVLINK_MSG_ID_ATTITUDE:
            return enc.attitude_encode(ms, *s.attitude, *s.rates)
        if mid == M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
            return enc.attitude_quaternion_encode(ms, *_quat(*s.attitude), *s.rates)
        if mid == M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            lat, lon, alt = self._latlon(s.position)
            rel = int(round((self.home[2] - s.position[2]) * 1000))
            v = s.velocity
            hdg = int(round(math.degrees(s.attitude[2]) * 100)) % 36000
            return enc.global_position_int_encode(ms, lat, lon, alt, rel, _i16(v[0] * 100), _i16(v[1] * 100),
                                                  _i16(v[2] * 100), hdg)
        if mid == M.MAVLINK_MSG_ID_VFR_HUD:
            v = s.velocity
            gs = math.hypot(v[0], v[1])
            hdg = int(round(math.degrees(s.attitude[2]))) % 360
            thr = int(min(100, max(0, round(50 * s.thrust / (self.model_params.mass * GRAVITY))))) if self.armed else 0
            alt = self.config.home_alt + (self.home[2] - s.position[2])
            return enc.vfr_hud_encode(gs, gs, hdg, thr, alt, -v[2])
        if mid == M.MAVLINK_MSG_ID_GPS_RAW_INT:
            lat, lon, alt = self._latlon(s.position)
            v = s.velocity
            cog = int(round(math.degrees(math.atan2(v[1], v[0])) * 100)) % 36000
            return enc.gps_raw_int_encode(self.t_us, M.GPS_FIX_TYPE_3D_FIX, lat, lon, alt, 80, 110,
                                          int(math.hypot(v[0], v[1]) * 100) & 0xFFFF, cog, 12)
        return None

    # summary ----------------------------------------------------------------------------
    def summary(self) -> dict:
        c = dict(self.decoder.counters)
        c.update(self.counters)
        if self.config.signing_key is not None:
            sg = self.decoder.mav.signing
            c["signed_good"] = sg.goodsig_count
        s = self.true_state
        return {"vehicle_time": round(self.t, 6), "mode": self.mode, "armed": self.armed,
                "position": [round(x, 6) for x in s.position], "counters": c}


def _i16(x: float) -> int:
    return int(max(-32768, min(32767, round(x))))


def _quat(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)


# --------------------------------------------------------------------------------------
# The I/O loop
# --------------------------------------------------------------------------------------

class StopFlag:
    """Set from a signal handler; polled by the loops."""

    def __init__(self):
        self.reason: Optional[str] = None

    def set(self, reason: str) -> None:
        self.reason = self.reason or reason

    def __bool__(self) -> bool:
        return self.reason is not None


MAX_CATCHUP_WALL = 0.25  # wall seconds of backlog after which the vehicle clock slips


def serve(vehicle: Vehicle, link, speed: float, duration: Optional[float], stop: StopFlag,
          status_interval: Optional[float] = None, log=None) -> str:
    """Run the vehicle on ``link`` until ``duration`` vehicle seconds, or ``stop``.

    Wall time maps onto the vehicle clock as t_vehicle = speed * t_wall (from the
    start of the loop).  If the process falls more than MAX_CATCHUP_WALL behind (a
    loaded machine, a stopped process), the vehicle clock slips rather than running
    a burst of steps: the clock stays consistent, only slower than ``speed`` for a
    moment, and ``clock_slips`` counts it.
    """
    log = log or (lambda text: print(text, file=sys.stderr, flush=True))
    end_us = None if duration is None else int(round(duration * 1e6))
    wall0 = time.monotonic()
    t0 = vehicle.t_us
    slips = 0
    next_status = wall0 + status_interval if status_interval else None
    fd = link.fileno()
    while not stop:
        now = time.monotonic()
        target = t0 + int((now - wall0) * speed * 1e6)
        if end_us is not None and vehicle.t_us >= end_us:
            stop.set("duration")
            break
        n = 0
        while vehicle.t_us + STEP_US <= target and n < 100:
            if end_us is not None and vehicle.t_us >= end_us:
                break
            try:
                vehicle.step()
            except Exception as exc:  # a bug must not take the vehicle off the link
                errors = vehicle.counters["internal_errors"] = vehicle.counters.get("internal_errors", 0) + 1
                if errors <= 3:
                    log(f"sitl-mock vehicle: internal error at t={vehicle.t:.3f}: {exc!r}")
                vehicle.t_us += STEP_US
                vehicle.steps += 1
                vehicle._diverged()
            n += 1
        out = vehicle.take_outbox()
        for buf in out:
            link.send(buf, now)
        backlog = (target - vehicle.t_us) / (speed * 1e6)
        if backlog > MAX_CATCHUP_WALL:
            wall0 += backlog - STEP_US / (speed * 1e6)
            slips += 1
            vehicle.counters["clock_slips"] = slips
        if n >= 100:
            timeout = 0.0
        else:
            timeout = max(0.0, (vehicle.t_us + STEP_US - target) / (speed * 1e6))
        try:
            ready, _, _ = select.select([fd], [], [], min(timeout, 0.05))
        except InterruptedError:
            continue
        if ready:
            for data, addr in link.recv():
                if vehicle.receive(data):
                    link.learn(addr)
            for buf in vehicle.take_outbox():
                link.send(buf)
        if next_status is not None and now >= next_status:
            next_status = now + status_interval
            log(json.dumps({"event": "status", **vehicle.summary()}))
    # what was delivered before the stop is still received (and logged): a sender that
    # stopped just before us must find every datagram it sent in our setpoint log
    for data, addr in link.recv():
        if vehicle.receive(data):
            link.learn(addr)
    for buf in vehicle.take_outbox():
        link.send(buf)
    return stop.reason or "stopped"
