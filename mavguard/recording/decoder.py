"""Decoder factories for the mcap library: raw MAVLink channels -> pymavlink messages.

Usage (any MCAP whose channels use message encoding ``mavlink``)::

    from mcap.reader import make_reader
    from mavguard.recording import MavlinkDecoderFactory

    with open("flight.mcap", "rb") as f:
        reader = make_reader(f, decoder_factories=[MavlinkDecoderFactory()])
        for schema, channel, message, msg in reader.iter_decoded_messages(topics=["/mavlink/vehicle_to_gcs"]):
            print(message.log_time, msg.get_type(), msg.to_dict())

What a frame decodes to (a pymavlink MAVLink 2 dialect parser, which also reads
MAVLink 1 frames):

- a known message: its pymavlink message object (``get_type()``, fields,
  ``get_header()``, ``get_msgbuf()`` == the recorded bytes);
- a signed frame: decoded the same way; the signature is *not* checked (no key;
  pymavlink then reports ``_signed`` False).  Check it with
  ``mavguard.protocol.signature_valid`` if it matters;
- an unknown message id: ``MAVLink_unknown`` (``get_type()`` == ``"UNKNOWN_<id>"``,
  ``.data`` the frame bytes), exactly what pymavlink's own parser returns;
- bytes that are not a valid frame (bad CRC for a known id, wrong length):
  ``MAVLink_bad_data`` (``get_type()`` == ``"BAD_DATA"``, ``.reason``), as
  pymavlink's robust parsing does.  Decoding never raises.

The dialect comes from the channel's schema (``mavlink.Frame``, data: a pymavlink
dialect name, see ``schemas.py``) unless the factory is given one.
"""

from __future__ import annotations

import importlib
import json
import warnings
from types import ModuleType
from typing import Any, Callable, Optional

from mcap.decoder import DecoderFactory
from mcap.records import Schema

from .schemas import DEFAULT_DIALECT, FRAME_SCHEMA_ENCODING, FRAME_SCHEMA_NAME, JSON_ENCODING, MAVLINK_ENCODING

__all__ = ["MavlinkDecoderFactory", "MavlinkFrameDecoder", "JsonDecoderFactory", "load_dialect"]


def load_dialect(name: str) -> ModuleType:
    """The pymavlink MAVLink 2 dialect module ``name`` (e.g. ``common``, ``ardupilotmega``)."""
    if not name.isidentifier():
        raise ValueError(f"not a dialect name: {name!r}")
    return importlib.import_module(f"pymavlink.dialects.v20.{name}")


class MavlinkFrameDecoder:
    """Callable: one frame's bytes -> a pymavlink message (never raises)."""

    def __init__(self, dialect: ModuleType):
        self.dialect = dialect
        self._mav = dialect.MAVLink(None)  # no signing key: signed frames decode unverified
        self._decode = self._mav.decode

    def __call__(self, data: bytes) -> Any:
        buf = bytearray(data)
        try:
            return self._decode(buf)
        except self.dialect.MAVError as exc:
            return self.dialect.MAVLink_bad_data(buf, exc.message)
        except Exception as exc:  # too short to hold a header, etc.
            return self.dialect.MAVLink_bad_data(buf, f"{type(exc).__name__}: {exc}")


class MavlinkDecoderFactory(DecoderFactory):
    """Decodes channels with message encoding ``mavlink`` into pymavlink messages.

    ``dialect`` forces a pymavlink dialect; by default it is read from the
    channel's ``mavlink.Frame`` schema, else ``ardupilotmega``.  A schema naming
    a dialect pymavlink lacks falls back to ``ardupilotmega`` with a warning
    (unknown ids then decode to ``MAVLink_unknown``).
    """

    def __init__(self, dialect: Optional[str] = None):
        self._forced = load_dialect(dialect) if dialect is not None else None

    def decoder_for(self, message_encoding: str, schema: Optional[Schema]) -> Optional[Callable[[bytes], Any]]:
        if message_encoding != MAVLINK_ENCODING:
            return None
        if schema is not None and schema.name != FRAME_SCHEMA_NAME:
            return None
        module = self._forced
        if module is None:
            name = DEFAULT_DIALECT
            if schema is not None and schema.encoding == FRAME_SCHEMA_ENCODING and schema.data:
                name = bytes(schema.data).decode("utf-8", "replace").strip()
            try:
                module = load_dialect(name)
            except (ImportError, ValueError):
                warnings.warn(f"pymavlink has no dialect {name!r}; decoding with {DEFAULT_DIALECT}",
                              stacklevel=2)
                module = load_dialect(DEFAULT_DIALECT)
        return MavlinkFrameDecoder(module)


class JsonDecoderFactory(DecoderFactory):
    """Decodes channels with message encoding ``json`` (the ``/guard/*`` channels) to dicts."""

    def decoder_for(self, message_encoding: str, schema: Optional[Schema]) -> Optional[Callable[[bytes], Any]]:
        if message_encoding != JSON_ENCODING:
            return None
        return json.loads
