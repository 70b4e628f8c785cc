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

from .commands import add_design, add_identify, add_sim
from .demo import add_parser as add_demo
from .evaluate.cli import add_parser as add_evaluate
from .options import EXIT_USAGE, UserError, fail
from .proxy.daemon import add_parser as add_proxy
from .replay.cli import add_parser as add_replay

#: the commands in the order ``mavguard --help`` lists them
COMMANDS = (add_sim, add_design, add_identify, add_proxy, add_demo, add_replay, add_evaluate)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mavguard", description=(
        "MAVLink middleware that detects, estimates and cancels attacks on a UAV's desired "
        "trajectory (Pan et al.)."))
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    for add in COMMANDS:
        add(sub)
    return p


def main(argv=None) -> int:
    parser = build_parser()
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
