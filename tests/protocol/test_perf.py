"""Cost of the hot path, measured and printed (never asserted: wall-clock limits are flaky).

Run ``python -m tests.protocol.test_perf`` (from the repository root) or ``pytest tests/protocol/test_perf.py -s``
to see the figures.  The test asserts only that what it timed did the right thing.
"""

from __future__ import annotations

import timeit

from pymavlink.dialects.v20 import ardupilotmega as dialect

from mavguard.protocol import (
    Frame,
    SetPositionTargetLocalNed,
    decode,
    join,
    replace_setpoint,
    setpoint_content,
    split,
)

SETPOINT = SetPositionTargetLocalNed.MSG_ID


def _pack(msg, seq=0, sysid=1, compid=1):
    mav = dialect.MAVLink(None, sysid, compid)
    mav.seq = seq
    return bytes(msg.pack(mav))


def datagrams() -> dict[str, bytes]:
    att = _pack(dialect.MAVLink_attitude_message(1000, 0.01, -0.02, 1.5, 0.001, 0.002, 0.003), 1)
    pos = _pack(dialect.MAVLink_local_position_ned_message(1000, 0.7, 0.1, -1.0, 0.2, 0.3, 0.0), 2)
    hb = _pack(dialect.MAVLink_heartbeat_message(0, 6, 8, 192, 4, 3), 3, 255, 190)
    sp = _pack(dialect.MAVLink_set_position_target_local_ned_message(
        1000, 1, 1, 1, 2552, 0.75, 0.0, -1.0, 0, 0, 0, 0, 0, 0, 0.0, 0), 4, 255, 190)
    return {"gcs heartbeat": hb, "vehicle attitude": att, "vehicle 3 frames": att + pos + att, "gcs setpoint": sp}


def peek(datagram: bytes) -> bytes:
    """What the proxy does to a GCS datagram that holds no setpoint: split, look, forward."""
    for item in split(datagram):
        if type(item) is Frame and item.msgid == SETPOINT:
            raise AssertionError("unexpected setpoint")
    return datagram


def rewrite(datagram: bytes) -> bytes:
    """Split, decode the setpoint, read its mask, replace its acceleration, re-join."""
    items = split(datagram)
    for item in items:
        if type(item) is Frame and item.msgid == SETPOINT:
            content = setpoint_content(decode(item))
            assert content.has_position
            new = replace_setpoint(item, acceleration=(0.1, -0.2, 0.05))
            return join(items, {item: new})
    raise AssertionError("no setpoint")


def measure(fn, arg, number: int = 20000) -> float:
    """Best of five runs, microseconds per call."""
    timer = timeit.Timer(lambda: fn(arg))
    return min(timer.repeat(repeat=5, number=number)) / number * 1e6


def report() -> dict[str, float]:
    d = datagrams()
    figures = {
        "split+peek, gcs heartbeat (1 frame)": measure(peek, d["gcs heartbeat"]),
        "split+peek, vehicle attitude (1 frame)": measure(peek, d["vehicle attitude"]),
        "split+peek, vehicle datagram of 3 frames": measure(peek, d["vehicle 3 frames"]),
        "decode LOCAL_POSITION_NED": measure(lambda f: decode(f), split(d["vehicle 3 frames"])[1]),
        "setpoint rewrite (split, decode, replace, join)": measure(rewrite, d["gcs setpoint"], 5000),
    }
    for name, us in figures.items():
        print(f"{name:50s} {us:7.2f} us")
    return figures


def test_hot_path_figures():
    d = datagrams()
    assert peek(d["vehicle 3 frames"]) == d["vehicle 3 frames"]
    out = rewrite(d["gcs setpoint"])
    parsed = dialect.MAVLink(None).parse_char(out)
    assert parsed.afx == dialect.MAVLink(None).parse_char(out).afx != 0
    figures = report()
    assert all(v > 0 for v in figures.values())


if __name__ == "__main__":
    report()
