"""The JSON of the guard's decoded channels, as the MCAP stores it and the live view sends
it: compact, numpy arrays and scalars as lists and numbers, NaN/inf as null (JSON has no
NaN).  Light: no mcap import, so the live view uses it without loading the recorder."""

from __future__ import annotations

import json
import math
from typing import Any, Mapping

__all__ = ["dumps"]


def _default(obj: Any):
    """json hook: numpy arrays and scalars (anything with tolist/item)."""
    tolist = getattr(obj, "tolist", None)
    if tolist is not None:
        return tolist()
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


def _finite(obj: Any):
    """Copy of ``obj`` with NaN/inf replaced by None."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, Mapping):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    tolist = getattr(obj, "tolist", None)
    if tolist is not None:
        return _finite(tolist())
    return obj


def dumps(payload: Mapping) -> bytes:
    try:
        text = json.dumps(payload, separators=(",", ":"), allow_nan=False, default=_default)
    except ValueError:  # a non-finite number somewhere: the rare, slow path
        text = json.dumps(_finite(payload), separators=(",", ":"), allow_nan=False, default=_default)
    return text.encode()
