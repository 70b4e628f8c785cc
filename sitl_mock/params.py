"""The autopilot parameter table (PARAM_* messages): names, types and wire encodings.

PX4 and ArduPilot put an integer parameter into PARAM_VALUE's float differently (PX4
bytewise, ArduPilot as a C cast), so the table carries its encoding; the faces fill it.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import Callable, Optional

from pymavlink.dialects.v20 import ardupilotmega as M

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
