"""Where the shipped configuration lives: ``configs/`` in the working directory, else
beside the package (a source checkout or an editable install)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

REPO = Path(__file__).resolve().parent.parent


def config_dirs() -> list[Path]:
    dirs = [Path.cwd() / "configs", REPO / "configs"]
    out = []
    for d in dirs:
        if d not in out:
            out.append(d)
    return out


def shipped(relative: str) -> Optional[Path]:
    """The first ``configs/<relative>`` that exists, or None."""
    for d in config_dirs():
        p = d / relative
        if p.exists():
            return p
    return None


DEFAULT_GUARD = "guard.toml"
DEFAULT_GUARD_POINT_MASS = "guard-point-mass.toml"
DEFAULT_GAINS = "gains/default.json"
