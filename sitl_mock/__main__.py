"""``python -m sitl_mock vehicle|attacker ...`` (same as the ``sitl-mock`` command)."""

from .cli import main

if __name__ == "__main__":
    raise SystemExit(main())
