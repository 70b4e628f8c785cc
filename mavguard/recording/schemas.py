"""The MCAP channel set of a guarded flight: topics, encodings and JSON schemas, in one place.

Raw frames (one MAVLink frame per MCAP message, bytes exactly as on the wire)::

    topic                          what
    /mavlink/gcs_to_vehicle        every frame received from the GCS, as received
                                   (an intercepted setpoint appears here unmodified)
    /mavlink/vehicle_to_gcs        every frame received from the vehicle
    /mavlink/forwarded_to_vehicle  a frame sent to the vehicle *instead of* a GCS
                                   frame (a rewritten setpoint); its MCAP ``sequence``
                                   is the ``sequence`` of the GCS frame it replaced
    /mavlink/guard_to_vehicle      frames mavguard originates toward the vehicle
                                   (stream-rate requests, commands)
    /mavlink/guard_to_gcs          frames mavguard originates toward the GCS
                                   (STATUSTEXT alerts)

So what the vehicle received is ``gcs_to_vehicle`` with each replaced frame
swapped for its ``forwarded_to_vehicle`` counterpart, merged with
``guard_to_vehicle`` by log time; what the GCS received is ``vehicle_to_gcs``
merged with ``guard_to_gcs``.  Non-frame bytes (which the proxy forwards
unchanged) go to the JSON channel ``/guard/garbage``.  Nothing seen or sent is lost.

Encoding of the raw channels: ``message_encoding = "mavlink"`` (not in the MCAP
registry, which has ros1, cdr, protobuf, flatbuffer, cbor, msgpack and json),
schema name ``mavlink.Frame`` with schema encoding ``mavlink.dialect`` (also
unregistered; the registry's schema encodings are protobuf, flatbuffer,
ros1msg, ros2msg, ros2idl, omgidl, jsonschema), whose data is the name of the
pymavlink dialect that decodes the frames (``ardupilotmega``).  Raw frames are
not self-describing, so the spec requires a schema; the dialect name is the
smallest schema that says how to decode them.

Decoded channels: ``message_encoding = "json"``, schema encoding
``jsonschema``, one JSON object per message.  Vectors are arrays (Foxglove
plots ``/guard/state.p[0]``), NED frame, SI units; ``t_vehicle`` is the
vehicle's clock in seconds (time_boot), while the MCAP log_time is the wall
clock at which mavguard received the sample.  Non-finite numbers are written
as null (JSON has no NaN).
"""

from __future__ import annotations

import enum
from types import MappingProxyType
from typing import Mapping

__all__ = [
    "Direction",
    "FRAME_TOPICS",
    "TOPIC_DIRECTIONS",
    "MAVLINK_ENCODING",
    "FRAME_SCHEMA_NAME",
    "FRAME_SCHEMA_ENCODING",
    "DEFAULT_DIALECT",
    "JSON_ENCODING",
    "JSON_SCHEMA_ENCODING",
    "SCHEMAS",
    "SCHEMA_NAMES",
    "REQUIRED",
]


class Direction(enum.StrEnum):
    """Which raw-frame channel a frame belongs to (the value is the topic's last part)."""

    GCS_TO_VEHICLE = "gcs_to_vehicle"
    VEHICLE_TO_GCS = "vehicle_to_gcs"
    FORWARDED_TO_VEHICLE = "forwarded_to_vehicle"
    GUARD_TO_VEHICLE = "guard_to_vehicle"
    GUARD_TO_GCS = "guard_to_gcs"

    @property
    def topic(self) -> str:
        return "/mavlink/" + self.value


#: direction -> topic, and back
FRAME_TOPICS: Mapping[str, str] = MappingProxyType({d.value: d.topic for d in Direction})
TOPIC_DIRECTIONS: Mapping[str, str] = MappingProxyType({d.topic: d.value for d in Direction})

MAVLINK_ENCODING = "mavlink"
FRAME_SCHEMA_NAME = "mavlink.Frame"
FRAME_SCHEMA_ENCODING = "mavlink.dialect"
DEFAULT_DIALECT = "ardupilotmega"
JSON_ENCODING = "json"
JSON_SCHEMA_ENCODING = "jsonschema"

# --- JSON schema building blocks -------------------------------------------------

_NUM = {"type": ["number", "null"]}
_INT = {"type": "integer"}
_BOOL = {"type": "boolean"}
_STR = {"type": "string"}
_T_VEHICLE = {"type": ["number", "null"], "description": "vehicle clock [s] (time_boot)"}


def _vec(n: int, desc: str, nullable: bool = False) -> dict:
    return {
        "type": ["array", "null"] if nullable else "array",
        "items": {"type": ["number", "null"]},
        "minItems": n,
        "maxItems": n,
        "description": desc,
    }


def _obj(title: str, description: str, properties: dict, required: list[str]) -> dict:
    props = {"t_vehicle": _T_VEHICLE, **properties}
    missing = set(required) - set(props)
    assert not missing, missing
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "description": description,
        "type": "object",
        "properties": props,
        "required": required,
    }


_SETPOINT = _obj(
    "mavguard.Setpoint",
    "A SET_POSITION_TARGET_LOCAL_NED as the vehicle interprets it (type_mask applied): "
    "each group is null when the mask says to ignore it.",
    {
        "position": _vec(3, "p [m], NED", nullable=True),
        "velocity": _vec(3, "v [m/s], NED", nullable=True),
        "acceleration": _vec(3, "a [m/s^2], NED (acceleration feed-forward)", nullable=True),
        "yaw": {"type": ["number", "null"], "description": "yaw [rad] or null"},
        "yaw_rate": {"type": ["number", "null"], "description": "yaw rate [rad/s] or null"},
        "type_mask": {"type": "integer", "minimum": 0, "maximum": 65535},
        "frame": {"type": "integer", "description": "MAV_FRAME"},
        "rewritten": {"type": "boolean", "description": "forwarded setpoint differs from the GCS's"},
    },
    ["position", "velocity", "acceleration", "type_mask", "frame"],
)

_SCHEMAS = {
    "/guard/state": _obj(
        "mavguard.State",
        "The vehicle's state from telemetry (LOCAL_POSITION_NED, ATTITUDE).",
        {
            "p": _vec(3, "position [m], NED"),
            "v": _vec(3, "velocity [m/s], NED"),
            "attitude": _vec(3, "roll, pitch, yaw [rad]; null until ATTITUDE is seen", nullable=True),
            "telemetry_rate_hz": {"type": ["number", "null"], "description": "LOCAL_POSITION_NED rate [Hz]"},
        },
        ["p", "v"],
    ),
    "/guard/reference": _SETPOINT,
    "/guard/forwarded": _SETPOINT,
    "/guard/flag": _obj(
        "mavguard.Flag",
        "The detector's verdict per telemetry sample (Eq. 28, as made robust by the detector).",
        {
            "flag": {"type": "integer", "minimum": 0, "maximum": 3},
            "name": _STR,
            "compensated": _BOOL,
            "compensating": _BOOL,
            "withheld": {"type": ["string", "null"],
                         "description": "why compensation is withheld on this estimate: a model mismatch "
                                        "(proxy/mismatch.py; the flag is the engine's, /guard/events has the verdict)"},
        },
        ["flag", "name", "compensated", "compensating"],
    ),
    "/guard/estimate": _obj(
        "mavguard.Estimate",
        "Attack estimate and correction.",
        {
            "F_hat": _vec(3, "estimated attack acceleration F_a [m/s^2], NED"),
            "u_c": _vec(3, "correction [m/s^2], NED"),
            "F_hat_norm": {"type": ["number", "null"], "description": "|F_hat| [m/s^2]"},
        },
        ["F_hat", "u_c", "F_hat_norm"],
    ),
    "/guard/residuals": _obj(
        "mavguard.Residuals",
        "Detector inputs: tracking error, UIO error, interval observer residual and bounds, "
        "sliding variable.",
        {
            "e_p": _vec(3, "p - p_d [m]"),
            "x_tilde": _vec(6, "UIO state error"),
            "r": {"type": ["number", "null"], "description": "interval residual (> 0: outside bounds)"},
            "upper": _vec(6, "interval observer upper bound", nullable=True),
            "lower": _vec(6, "interval observer lower bound", nullable=True),
            "sigma": _vec(3, "integral sliding variable", nullable=True),
        },
        ["e_p", "x_tilde", "r", "upper", "lower", "sigma"],
    ),
    "/guard/status": _obj(
        "mavguard.Status",
        "Periodic proxy status.",
        {
            "frames_gcs_to_vehicle": _INT,
            "frames_vehicle_to_gcs": _INT,
            "telemetry_rate_hz": _NUM,
            "estimator_cost_us": {"type": ["number", "null"], "description": "mean cost of one estimator step [us]"},
            "fail_open_events": _INT,
            "setpoints_rewritten": _INT,
            "garbage_bytes": _INT,
        },
        ["frames_gcs_to_vehicle", "frames_vehicle_to_gcs", "telemetry_rate_hz",
         "estimator_cost_us", "fail_open_events"],
    ),
    "/guard/events": _obj(
        "mavguard.Event",
        "Alerts, restarts, warnings (what also goes to the GCS as STATUSTEXT).",
        {
            "severity": {"type": "integer", "minimum": 0, "maximum": 7,
                         "description": "MAV_SEVERITY (0 EMERGENCY .. 7 DEBUG)"},
            "kind": {"type": "string", "description": "e.g. alert, restart, warning, fail_open"},
            "text": _STR,
        },
        ["severity", "text"],
    ),
    "/guard/echo": _obj(
        "mavguard.Echo",
        "The vehicle's echo of the setpoint it flies (POSITION_TARGET_LOCAL_NED) against what the "
        "guard sent (docs/echo.md): model-free evidence, separate from /guard/flag.",
        {
            "status": {"type": "string", "enum": ["match", "mismatch", "timing", "skipped"]},
            "reason": {"type": "string", "description": "why it was not judged (skipped)"},
            "evidence": {"type": "boolean", "description": "the echo evidence of tampering is standing"},
            "excess": {"type": ["number", "null"],
                       "description": "mismatch: beyond the field's resolution [SI] (null: the type_mask)"},
            "field": {"type": ["string", "null"], "description": "the field that did not match"},
            "candidates": _INT,
            "matched_t": {"type": ["number", "null"], "description": "the matched setpoint's send time [s]"},
            "delay_s": {"type": ["number", "null"], "description": "echo stamp minus matched send time [s]"},
            "type_mask": _INT,
            "position": _vec(3, "echoed position [m], NED", nullable=True),
            "velocity": _vec(3, "echoed velocity [m/s], NED", nullable=True),
            "acceleration": _vec(3, "echoed acceleration [m/s^2], NED", nullable=True),
        },
        ["status", "evidence", "excess", "candidates"],
    ),
    "/guard/garbage": _obj(
        "mavguard.Garbage",
        "Bytes that were not part of a MAVLink frame, forwarded unchanged.",
        {
            "direction": {"type": "string", "enum": [d.value for d in Direction]},
            "reason": _STR,
            "length": _INT,
            "hex": {"type": "string", "description": "the bytes, hex"},
        },
        ["direction", "length", "hex"],
    ),
}

#: topic -> JSON schema of every decoded channel
SCHEMAS: Mapping[str, dict] = MappingProxyType(_SCHEMAS)
#: topic -> schema name (the JSON schema's title)
SCHEMA_NAMES: Mapping[str, str] = MappingProxyType({t: s["title"] for t, s in _SCHEMAS.items()})
#: topic -> required keys (checked by ``McapRecorder.record``)
REQUIRED: Mapping[str, frozenset] = MappingProxyType({t: frozenset(s["required"]) for t, s in _SCHEMAS.items()})
