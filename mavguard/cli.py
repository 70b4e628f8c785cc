"""mavguard: one entry point.

    mavguard sim       in-process reproduction of the paper (lockstep, no sockets)
    mavguard design    synthesise the observer gains (LMIs, cvxpy) into a gains file
    mavguard identify  identify the vehicle's response lag from a step response
    mavguard proxy     the guard as a UDP proxy between a GCS and a vehicle
    mavguard demo      fly the paper's circle through attacker and guard, monitoring then compensating
    mavguard replay    a recorded .tlog or MCAP through the same detector, offline
    mavguard evaluate  seeded random flights through the guard against the mock vehicle, in process

This module only dispatches: each command owns its parser and its handler (its
``add_*(sub)`` sets ``func``) in ``commands.py`` (sim, design, identify),
``proxy/daemon.py``, ``demo.py``, ``replay/cli.py`` or ``evaluate/cli.py``, and the helpers they share live
in ``mavguard.options``, so no command imports this module back.

A user mistake (a bad file, a bad option) prints one line on stderr and exits 2;
nothing here prints a traceback for it.
"""

from __future__ import annotations

import argparse
import sys
from typing import Optional

from .options import EXIT_USAGE, UserError, fail


# each command's module is imported only when its parser is built: all of them for
# ``mavguard --help``, only its own to run a command (a replay's start is its imports)
def _sim(sub):
    from .commands import add_sim
    add_sim(sub)


def _design(sub):
    from .commands import add_design
    add_design(sub)


def _identify(sub):
    from .commands import add_identify
    add_identify(sub)


def _proxy(sub):
    from .proxy.daemon import add_parser
    add_parser(sub)


def _demo(sub):
    from .demo import add_parser
    add_parser(sub)


def _replay(sub):
    from .replay.cli import add_parser
    add_parser(sub)


def _evaluate(sub):
    from .evaluate.cli import add_parser
    add_parser(sub)


#: the commands by name, in the order ``mavguard --help`` lists them
COMMANDS = {"sim": _sim, "design": _design, "identify": _identify, "proxy": _proxy, "demo": _demo,
            "replay": _replay, "evaluate": _evaluate}


def build_parser(only: Optional[str] = None) -> argparse.ArgumentParser:
    """The parser of every command, or of the command ``only`` alone (the same parser for
    its arguments)."""
    p = argparse.ArgumentParser(prog="mavguard", description=(
        "MAVLink middleware that detects, estimates and cancels attacks on a UAV's desired "
        "trajectory (Pan et al.)."))
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    for name, add in COMMANDS.items():
        if only is None or name == only:
            add(sub)
    return p


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(argv[0] if argv and argv[0] in COMMANDS else None)
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return EXIT_USAGE
    try:
        return args.func(args)
    except UserError as exc:
        return fail(str(exc))
    except KeyboardInterrupt:
        print("mavguard: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
