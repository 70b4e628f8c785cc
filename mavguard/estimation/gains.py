"""Gains files: what ``mavguard design`` writes and the daemon and simulator read.

JSON, one object per observer, matrices as nested lists (row-major), plus the
design's metadata (what was solved, solver, solve times, the certificates' key
numbers).  Reading a gains file never imports cvxpy.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .linalg import ShapeError, as_matrix

FORMAT = "mavguard-gains/1"

SHAPES = {
    "uio": {"R": (6, 6), "H": (6, 6), "L": (6, 6)},
    "interval": {"Psi": (6, 6)},
    "rao": {"L": (6, 6), "H1": (3, 6), "H2": (3, 6), "Gamma": (3, 3)},
}


class GainsError(ValueError):
    """A gains file is missing, malformed or was designed for another model."""


def _jsonable(x):
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    return x


def save_gains(path, gains: dict, meta: dict) -> None:
    doc = {"format": FORMAT, "meta": _jsonable(meta)}
    for obs, shapes in SHAPES.items():
        doc[obs] = {k: _jsonable(np.asarray(gains[obs][k])) for k in shapes}
    Path(path).write_text(json.dumps(doc, indent=1) + "\n")


def parse_gains(doc: dict, source: str = "gains") -> dict:
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise GainsError(f"{source}: not a mavguard gains file (format {FORMAT!r} expected)")
    out = {"meta": doc.get("meta", {})}
    for obs, shapes in SHAPES.items():
        if obs not in doc:
            raise GainsError(f"{source}: no {obs!r} gains")
        out[obs] = {}
        for k, shape in shapes.items():
            if k not in doc[obs]:
                raise GainsError(f"{source}: {obs} gains lack {k}")
            try:
                out[obs][k] = as_matrix(doc[obs][k], shape, f"{obs}.{k}")
            except ShapeError as exc:
                raise GainsError(f"{source}: {exc}") from None
    return out


def load_gains(path) -> dict:
    p = Path(path)
    try:
        doc = json.loads(p.read_text())
    except FileNotFoundError:
        raise GainsError(f"gains file {str(p)!r} does not exist (make one with `mavguard design`)") from None
    except (OSError, json.JSONDecodeError) as exc:
        raise GainsError(f"{p}: cannot read gains: {exc}") from None
    return parse_gains(doc, str(p))
