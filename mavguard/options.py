"""What the commands share: the user-error type and the options several of them take.

Every command module (``commands``, ``proxy.daemon``, ``demo``, ``replay.cli``) imports
these from here, and the dispatcher (``mavguard.cli``) imports
the commands' parsers: the helpers sit below both, so no command reaches back up into
the dispatcher.

A user mistake (a bad file, a bad option) is raised as ``UserError``; the dispatcher
prints it as one line on stderr and exits with ``EXIT_USAGE``, never a traceback.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Optional

from . import paths
from .estimation.gains import GainsError, load_gains

if TYPE_CHECKING:
    from .config import GuardConfig

__all__ = ["EXIT_USAGE", "UserError", "fail", "positive", "guard_config", "guard_gains", "write_json"]

EXIT_USAGE = 2


class UserError(Exception):
    """A mistake in what the user asked for: printed as one line, exit status 2."""


def fail(msg: str) -> int:
    """Print a user error the way every command does; the exit status to return."""
    print(f"mavguard: error: {msg}", file=sys.stderr)
    return EXIT_USAGE


def positive(kind):
    """An argparse ``type`` that accepts only positive numbers of ``kind`` (argparse
    then reports the mistake as a usage error, with the command's usage line)."""
    def conv(s):
        try:
            v = kind(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a number: {s!r}") from None
        if not v > 0:
            raise argparse.ArgumentTypeError(f"must be positive: {s!r}")
        return v
    return conv


def guard_config(path: Optional[str], plant: Optional[str] = None) -> GuardConfig:
    """The guard configuration ``--config`` names, else the shipped one for ``plant``
    (configs/guard.toml, or configs/guard-point-mass.toml for the point mass)."""
    # every section's dataclasses: compiled when a command reads its configuration, not
    # for the parsers every command builds (this module is imported by all of them)
    from .config import ConfigError, GuardConfig

    if path is None:
        name = paths.DEFAULT_GUARD_POINT_MASS if plant == "point-mass" else paths.DEFAULT_GUARD
        found = paths.shipped(name)
        path = str(found) if found else None
    try:
        return GuardConfig.load(path)
    except ConfigError as exc:
        raise UserError(str(exc)) from None


def guard_gains(path: Optional[str]) -> dict:
    """The observer gains ``--gains`` names, else the shipped configs/gains/default.json."""
    if path is None:
        found = paths.shipped(paths.DEFAULT_GAINS)
        if found is None:
            raise UserError("no gains file: run `mavguard design --out configs/gains/default.json` "
                            "or pass --gains FILE")
        path = str(found)
    try:
        return load_gains(path)
    except GainsError as exc:
        raise UserError(str(exc)) from None


def write_json(path: str, doc: dict) -> None:
    """Write a command's ``--json`` document (numpy arrays as lists, NaN and inf kept)."""
    def default(o):
        if hasattr(o, "tolist"):
            return o.tolist()
        raise TypeError(type(o).__name__)
    try:
        Path(path).write_text(json.dumps(doc, indent=1, default=default, allow_nan=True) + "\n")
    except OSError as exc:
        raise UserError(f"cannot write {path}: {exc.strerror}") from None
    print(f"wrote {path}")
