"""Recording a guarded flight, and reading recordings back.

- ``tlog``:    ``TlogWriter`` / ``iter_tlog`` / ``TlogReader`` -- the MAVProxy / QGroundControl
               format (8-byte big-endian microsecond timestamp + one raw frame, repeated)
- ``mcap_io``: ``McapRecorder`` -- raw frames per direction plus decoded JSON channels for
               Foxglove; ``iter_mcap_frames`` / ``iter_mcap_records`` / ``iter_mcap_messages``
- ``schemas``: the MCAP channel set: topics, encodings, JSON schemas (one dict)
- ``decoder``: ``MavlinkDecoderFactory`` for ``mcap.reader.make_reader`` (frames ->
               pymavlink messages), ``JsonDecoderFactory``
- ``errors``:  ``RecordingError`` (``TlogError``, ``McapReadError``): ``offset`` + ``reason``;
               ``Salvage`` keeps the error instead of raising it

Readers yield every good record and then raise an error saying at which byte the
file broke; see ``docs/recording.md``.
"""

from .errors import McapReadError, RecordingError, Salvage, TlogError
from .schemas import (
    DEFAULT_DIALECT,
    FRAME_SCHEMA_ENCODING,
    FRAME_SCHEMA_NAME,
    FRAME_TOPICS,
    JSON_ENCODING,
    JSON_SCHEMA_ENCODING,
    MAVLINK_ENCODING,
    SCHEMA_NAMES,
    SCHEMAS,
    TOPIC_DIRECTIONS,
    Direction,
)
from .tlog import MAVPROXY_LINK_OUT, TLOG_TIME_MAX_US, TlogGap, TlogReader, TlogWriter, iter_tlog

# The MCAP half loads the mcap library (and zstandard, lz4): only when a name of it is
# asked for, so that a program reading tlogs (and every ``mavguard`` start) does not pay it.
_LAZY = {"JsonDecoderFactory": "decoder", "MavlinkDecoderFactory": "decoder", "MavlinkFrameDecoder": "decoder",
         "load_dialect": "decoder", "McapRecorder": "mcap_io", "iter_mcap_frames": "mcap_io",
         "iter_mcap_messages": "mcap_io", "iter_mcap_records": "mcap_io"}


def __getattr__(name: str):
    mod = _LAZY.get(name)
    if mod is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(f"{__name__}.{mod}"), name)
    globals()[name] = value
    return value


__all__ = [
    "JsonDecoderFactory", "MavlinkDecoderFactory", "MavlinkFrameDecoder", "load_dialect",
    "McapReadError", "RecordingError", "Salvage", "TlogError",
    "McapRecorder", "iter_mcap_frames", "iter_mcap_messages", "iter_mcap_records",
    "DEFAULT_DIALECT", "FRAME_SCHEMA_ENCODING", "FRAME_SCHEMA_NAME", "FRAME_TOPICS",
    "JSON_ENCODING", "JSON_SCHEMA_ENCODING", "MAVLINK_ENCODING", "SCHEMA_NAMES", "SCHEMAS",
    "TOPIC_DIRECTIONS", "Direction",
    "MAVPROXY_LINK_OUT", "TLOG_TIME_MAX_US", "TlogGap", "TlogReader", "TlogWriter", "iter_tlog",
]
