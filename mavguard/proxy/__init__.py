"""The guard as a daemon: a MAVLink UDP proxy between a ground station and a vehicle.

    GCS <--udp--> [ links -> loop (hot path: split, compensate, send) ] <--udp--> vehicle
                                 |  typed events (events.py)
                                 v
                  guard (decode, per-vehicle state) -> stages:
                  detect, compensate, telemetry (rates), alert, record, status

Modules:

- ``links``:      the URL table (udpin / udp / udpout / tcpin / tcp / serial), ``open_link``
- ``transport``, ``udp``, ``streamlink``, ``tcp``, ``serialport``: the transports
- ``loop``:       the forwarding loop (``Forwarder``) and where the stages run (thread / inline)
- ``events``:     the typed events (datagrams, setpoints decoded and interpreted once)
- ``guard``:      the event stream: decoding, per-vehicle state, hook dispatch, outbox
- ``vehicle``:    per-sysid state the guard keeps: clock, reference, attitude, rate meter
- ``autopilot``:  the autopilots' rules: setpoint interpretation, modes, following setpoints
- ``detect``, ``compensate``, ``telemetry``, ``alert``, ``record``, ``status``: the stages
- ``daemon``:     ``mavguard proxy`` (options, ready line, signals, summary)

See docs/proxy.md and docs/architecture.md.
"""

__all__ = ["Guard", "GuardOptions", "Forwarder", "StopFlag", "LinkError", "open_link", "parse_url"]


def __getattr__(name: str):
    # the names above, each imported from its module on first use: what imports one stage
    # or the guard alone (a replay) does not open the socket modules
    if name in ("Guard", "GuardOptions"):
        from . import guard as mod
    elif name in ("open_link", "parse_url"):
        from . import links as mod
    elif name == "LinkError":
        from . import transport as mod
    elif name in ("Forwarder", "StopFlag"):
        from . import loop as mod
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(mod, name)
    globals()[name] = value
    return value
