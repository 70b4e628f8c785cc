"""MAVLink checksum: CRC-16/MCRF4XX (X.25) seeded with each message's CRC_EXTRA.

MAVLink spec (serialization, "CRC_EXTRA calculation"): the checksum covers the
frame from the byte after the start marker to the end of the payload, followed by
one extra byte, CRC_EXTRA, derived from the message definition.  A receiver that
does not know a message id does not know its CRC_EXTRA and cannot check its CRC.

The CRC_EXTRA table is taken from pymavlink's generated dialects (``common`` and
``ardupilotmega``, which includes ``common``); it is built once at import.  The CRC
itself uses ``fastcrc`` (a pymavlink dependency, a C extension) when available and
a table-driven pure-Python fallback otherwise.
"""

from __future__ import annotations

import importlib
from types import MappingProxyType
from typing import Iterable, Mapping

__all__ = ["CRC_EXTRA", "crc_extra_table", "x25", "frame_crc"]

try:  # pragma: no cover - depends on the environment
    from fastcrc.crc16 import mcrf4xx as _mcrf4xx
except ImportError:  # pragma: no cover
    _mcrf4xx = None


def _make_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = (crc >> 1) ^ 0x8408 if crc & 1 else crc >> 1
        table.append(crc)
    return tuple(table)


#: the CRC-16/MCRF4XX byte table (also what the vectorised check in ``batch.py`` steps with)
TABLE = _make_table()


def _x25_py(data, crc: int = 0xFFFF) -> int:
    table = TABLE
    for byte in data:
        crc = (crc >> 8) ^ table[(crc ^ byte) & 0xFF]
    return crc


def x25(data, crc: int = 0xFFFF) -> int:
    """CRC-16/MCRF4XX of ``data`` continuing from ``crc`` (0xFFFF starts a new one)."""
    if _mcrf4xx is not None:
        return _mcrf4xx(data, crc)
    return _x25_py(data, crc)


_EXTRA_BYTE = tuple(bytes((i,)) for i in range(256))


def frame_crc(covered, crc_extra: int) -> int:
    """Checksum of a frame: ``covered`` is header-after-marker + payload."""
    if _mcrf4xx is not None:
        return _mcrf4xx(_EXTRA_BYTE[crc_extra], _mcrf4xx(covered, 0xFFFF))
    return _x25_py(_EXTRA_BYTE[crc_extra], _x25_py(covered))


def crc_extra_table(dialects: Iterable[str] = ("common", "ardupilotmega")) -> Mapping[int, int]:
    """msgid -> CRC_EXTRA from pymavlink's MAVLink 2 dialect modules.

    Raises ``ValueError`` if two dialects disagree on a message id: a CRC check
    against the wrong CRC_EXTRA would reject valid frames.
    """
    table: dict[int, int] = {}
    for name in dialects:
        module = importlib.import_module(f"pymavlink.dialects.v20.{name}")
        for msgid, cls in module.mavlink_map.items():
            extra = cls.crc_extra
            if table.setdefault(msgid, extra) != extra:
                raise ValueError(f"dialect {name!r} redefines CRC_EXTRA of msgid {msgid}")
    return MappingProxyType(table)


#: Default table (common + ardupilotmega), read-only.  ardupilotmega.xml includes
#: common.xml, and its generated module holds every message of common's (with the same
#: CRC_EXTRA, or ``crc_extra_table`` of both would raise): reading it alone gives the
#: same table without importing a second dialect module at every start
#: (tests/protocol/test_frames.py checks the two are equal).
CRC_EXTRA: Mapping[int, int] = crc_extra_table(("ardupilotmega",))
