"""Per-frame cost of the guard's hot path -- protocol layer and recorders -- side by side, in one run.

    python bench/protocol.py                   # ~30 s
    python bench/protocol.py --json out.json
    python bench/protocol.py --quick           # a smoke run: every row, figures meaningless

Protocol, microseconds per call (best of ``--repeat`` timeit runs), each against what
a pymavlink-based forwarder does with the same bytes (``MAVLink.parse_buffer``, which
decodes every message; for the rewrite, parse, set the fields, pack again):

* split+peek of a GCS HEARTBEAT, a vehicle ATTITUDE, a three-frame vehicle datagram
  (what the proxy does to a datagram that holds no setpoint: split, look, forward);
* decode LOCAL_POSITION_NED;
* a setpoint rewrite (split, decode, read the mask, replace the acceleration, join);
* split of adversarial input (start markers and unknown-msgid headers, 8 KiB and
  64 KiB): microseconds per KiB, and their ratio, 1.0 for linear time
  (``tests/protocol/test_frames.py`` checks the same claim by counting, not timing).

Signing, microseconds per frame, against pymavlink's own (``MAVLink.parse_buffer``
with ``signing.secret_key`` set: ``check_signature``; ``pack`` with ``sign_outgoing``):
the GCS gate on a good signed setpoint (signature, stream, replay check; each call a new
frame, newer timestamp), on a forged one, the bare SHA-256 (the floor), signing one
frame; and what the gate adds as a multiple of splitting the same setpoint.

Recording, frames per second over ``--frames`` frames (2000 distinct frames of random
types, MAVLink 1 and 2, some signed: the recording tests' traffic): tlog write of bytes
(validated) and of ``protocol.Frame`` (already split), tlog read, MCAP write of raw
frames (zstd, lz4), MCAP read, MCAP ``/guard/state`` JSON records; each also as a
multiple of the proxy's target (50 k/s for tlog, 20 k/s for MCAP).

The figures depend on the machine; the ratios are the point.  Nothing is asserted
but that what was timed did its job (the rewrite is right, every frame written reads
back).
"""

from __future__ import annotations

import argparse
import json
import platform
import random
import struct
import sys
import tempfile
import time
import timeit
from pathlib import Path
from typing import Optional

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from pymavlink.dialects.v20 import ardupilotmega as dialect  # noqa: E402

from mavguard.protocol.setpoint import ACCELERATION_IGNORE, MASK_POSITION_YAW  # noqa: E402
from mavguard.protocol import (  # noqa: E402
    Frame,
    SetPositionTargetLocalNed,
    decode,
    join,
    replace_setpoint,
    setpoint_content,
    split,
)

SETPOINT = SetPositionTargetLocalNed.MSG_ID
ACCEL = (0.1, -0.2, 0.05)
TARGETS = {"tlog": 50_000, "mcap": 20_000}  # frames/s the proxy needs of its recorders
T0_US = 1_700_000_000_000_000


# --------------------------------------------------------------------------------------
# protocol
# --------------------------------------------------------------------------------------

def _pack(msg, seq=0, sysid=1, compid=1) -> bytes:
    mav = dialect.MAVLink(None, sysid, compid)
    mav.seq = seq
    return bytes(msg.pack(mav))


def datagrams() -> dict[str, bytes]:
    att = _pack(dialect.MAVLink_attitude_message(1000, 0.01, -0.02, 1.5, 0.001, 0.002, 0.003), 1)
    pos = _pack(dialect.MAVLink_local_position_ned_message(1000, 0.7, 0.1, -1.0, 0.2, 0.3, 0.0), 2)
    hb = _pack(dialect.MAVLink_heartbeat_message(0, 6, 8, 192, 4, 3), 3, 255, 190)
    sp = _pack(dialect.MAVLink_set_position_target_local_ned_message(
        1000, 1, 1, 1, MASK_POSITION_YAW, 0.75, 0.0, -1.0, 0, 0, 0, 0, 0, 0, 0.0, 0), 4, 255, 190)
    return {"gcs heartbeat": hb, "vehicle attitude": att, "vehicle 3 frames": att + pos + att, "gcs setpoint": sp}


def peek(datagram: bytes) -> bytes:
    """What the proxy does to a datagram that holds no setpoint: split, look, forward."""
    for item in split(datagram):
        if type(item) is Frame and item.msgid == SETPOINT:
            raise AssertionError("unexpected setpoint")
    return datagram


def rewrite(datagram: bytes) -> bytes:
    """Split, decode the setpoint, read its mask, replace its acceleration, re-join."""
    items = split(datagram)
    for item in items:
        if type(item) is Frame and item.msgid == SETPOINT:
            if not setpoint_content(decode(item)).has_position:
                raise AssertionError("the setpoint lost its position")
            return join(items, {item: replace_setpoint(item, acceleration=ACCEL)})
    raise AssertionError("no setpoint")


def pymavlink_parser():
    mav = dialect.MAVLink(None)
    mav.robust_parsing = True
    return mav


def pymavlink_rewrite(mav, datagram: bytes) -> bytes:
    """The same rewrite the pymavlink way: parse, set the fields, pack again (its header kept)."""
    (msg,) = mav.parse_buffer(datagram)
    msg.afx, msg.afy, msg.afz = ACCEL
    msg.type_mask &= ~ACCELERATION_IGNORE
    out = dialect.MAVLink(None, msg.get_srcSystem(), msg.get_srcComponent())
    out.seq = msg.get_seq()
    return bytes(msg.pack(out))


def adversarial(n: int, seed: int = 3) -> bytes:
    """Start markers and unknown-msgid header bytes (tests/protocol/test_frames.py's input)."""
    rng = random.Random(seed)
    return bytes(rng.choice((0xFD, 0xFD, 0x30, 0x00, 0x60, 0xEA)) for _ in range(n))


def best_us(fn, number: int, repeat: int) -> float:
    """Best of ``repeat`` runs of ``number`` calls, microseconds per call."""
    return min(timeit.Timer(fn).repeat(repeat=repeat, number=number)) / number * 1e6


def protocol_figures(number: int, repeat: int) -> list[dict]:
    """Rows of (what, mavguard us, pymavlink us, ratio pymavlink / mavguard)."""
    d = datagrams()
    f32 = [struct.unpack("<f", struct.pack("<f", a))[0] for a in ACCEL]
    for out in (rewrite(d["gcs setpoint"]), pymavlink_rewrite(pymavlink_parser(), d["gcs setpoint"])):
        (check,) = pymavlink_parser().parse_buffer(out)
        if [check.afx, check.afy, check.afz] != f32 or check.type_mask != MASK_POSITION_YAW & ~ACCELERATION_IGNORE:
            raise AssertionError("a rewrite did not set the acceleration")
    if peek(d["vehicle 3 frames"]) != d["vehicle 3 frames"]:
        raise AssertionError("peek changed the datagram")
    mav = pymavlink_parser()
    lpn = split(d["vehicle 3 frames"])[1]
    lpn_raw = bytearray(lpn.raw)
    rows = []
    for what, ours, theirs, n in [
        ("split+peek, gcs heartbeat (1 frame)", lambda: peek(d["gcs heartbeat"]),
         lambda: mav.parse_buffer(d["gcs heartbeat"]), number),
        ("split+peek, vehicle attitude (1 frame)", lambda: peek(d["vehicle attitude"]),
         lambda: mav.parse_buffer(d["vehicle attitude"]), number),
        ("split+peek, vehicle datagram of 3 frames", lambda: peek(d["vehicle 3 frames"]),
         lambda: mav.parse_buffer(d["vehicle 3 frames"]), number),
        ("decode LOCAL_POSITION_NED", lambda: decode(lpn), lambda: mav.decode(lpn_raw), number),
        ("setpoint rewrite (split, decode, replace, join)", lambda: rewrite(d["gcs setpoint"]),
         lambda: pymavlink_rewrite(mav, d["gcs setpoint"]), max(1, number // 4)),
    ]:
        us, ref = best_us(ours, n, repeat), best_us(theirs, n, repeat)
        rows.append({"what": what, "mavguard_us": us, "pymavlink_us": ref, "ratio": ref / us})
    return rows


def signing_figures(number: int, repeat: int) -> dict:
    """The gate's verification and the guard's signing, each against pymavlink's."""
    import hashlib
    import itertools

    from mavguard.protocol.signing import Signer, mavlink_timestamp
    from mavguard.proxy.linksec import GcsGate

    key = bytes(range(32))
    n = number * repeat + 10
    ts = mavlink_timestamp()
    msg = dialect.MAVLink_set_position_target_local_ned_message(
        1000, 1, 1, 1, MASK_POSITION_YAW, 0.75, 0.0, -1.0, 0, 0, 0, 0, 0, 0, 0.0, 0)

    def signed_stream(count):
        mav = dialect.MAVLink(None, 255, 190)
        mav.signing.secret_key, mav.signing.sign_outgoing, mav.signing.timestamp = key, True, ts
        return [bytes(msg.pack(mav)) for _ in range(count)]

    ours_frames, theirs_frames = signed_stream(n), signed_stream(n)
    gate = GcsGate(key)
    if gate(ours_frames[0]) is not ours_frames[0]:
        raise AssertionError("the gate refused a good frame")
    rx = dialect.MAVLink(None)
    rx.robust_parsing = True
    rx.signing.secret_key = key
    if rx.parse_buffer(theirs_frames[0])[0].get_type() != "SET_POSITION_TARGET_LOCAL_NED":
        raise AssertionError("pymavlink refused a good frame")
    forged = bytearray(ours_frames[1])
    forged[-1] ^= 1
    forged = bytes(forged)
    good_ours, good_theirs = itertools.islice(ours_frames, 2, None), itertools.islice(theirs_frames, 2, None)
    unsigned = _pack(msg, 4, 255, 190)
    signer = Signer(key, 1)
    tx = dialect.MAVLink(None, 255, 190)
    tx.signing.secret_key, tx.signing.sign_outgoing, tx.signing.timestamp = key, True, ts
    part = ours_frames[1][:-6]
    rows = []
    for what, ours, theirs in [
        ("verify a good signed setpoint (gate)", lambda: gate(next(good_ours)),
         lambda: rx.parse_buffer(next(good_theirs))),
        ("refuse a forged setpoint (gate)", lambda: gate(forged), lambda: rx.parse_buffer(forged)),
        ("SHA-256 of key + frame, the floor", lambda: hashlib.sha256(key + part).digest()[:6],
         lambda: hashlib.sha256(key + part).digest()[:6]),
        ("sign a setpoint (Signer.sign)", lambda: signer.sign(unsigned), lambda: msg.pack(tx)),
    ]:
        us, ref = best_us(ours, number, repeat), best_us(theirs, number, repeat)
        rows.append({"what": what, "mavguard_us": us, "pymavlink_us": ref, "ratio": ref / us})
    if gate.counts.dropped["replayed"] or gate.counts.dropped["bad_signature"] != number * repeat:
        raise AssertionError(f"the gate's verdicts were not what was timed: {gate.counts.dropped}")
    peek_us = best_us(lambda: split(ours_frames[1]), number, repeat)
    return {"rows": rows, "split_setpoint_us": peek_us,
            "gate_over_split": rows[0]["mavguard_us"] / peek_us}


def linear_split(repeat: int, small: int = 8_000, factor: int = 8) -> dict:
    """Cost of splitting adversarial input per KiB at ``small`` and ``factor`` x ``small`` bytes."""
    a, b = adversarial(small), adversarial(small * factor)
    ta = min(timeit.Timer(lambda: split(a)).repeat(repeat=repeat, number=1))
    tb = min(timeit.Timer(lambda: split(b)).repeat(repeat=repeat, number=1))
    return {"small_bytes": len(a), "large_bytes": len(b), "small_us_per_kib": ta / len(a) * 1024e6,
            "large_us_per_kib": tb / len(b) * 1024e6, "ratio_per_byte": (tb / len(b)) / (ta / len(a))}


# --------------------------------------------------------------------------------------
# recording
# --------------------------------------------------------------------------------------

def recording_figures(directory: Path, n: int) -> list[dict]:
    """Rows of (what, frames/s, target, multiple of the target)."""
    from mavguard.recording import McapRecorder, TlogWriter, iter_mcap_frames, iter_tlog
    from tests.recording.support import traffic

    frames = [raw for _, _, raw in traffic(random.Random(1), 2000, unknown=False)]
    parsed = [split(raw)[0] for raw in frames]
    k = len(frames)
    rows = []

    def timed(what: str, kind: str, fn) -> None:
        t = time.perf_counter()
        fn()
        rate = n / (time.perf_counter() - t)
        rows.append({"what": what, "frames_per_s": rate, "target": TARGETS[kind],
                     "x_target": rate / TARGETS[kind]})

    def count(it) -> int:
        return sum(1 for _ in it)

    def tlog(source):
        def run():
            with TlogWriter(directory / "p.tlog") as w:
                for i in range(n):
                    w.write(source[i % k], T0_US + i)
        return run

    timed("tlog write, bytes (validated)", "tlog", tlog(frames))
    timed("tlog write, protocol.Frame", "tlog", tlog(parsed))
    if count(iter_tlog(directory / "p.tlog")) != n:
        raise AssertionError("the tlog does not hold every frame written")
    timed("tlog read", "tlog", lambda: count(iter_tlog(directory / "p.tlog")))

    for compression in ("zstd", "lz4"):
        def mcap(compression=compression):
            with McapRecorder(directory / "p.mcap", compression=compression) as rec:
                for i in range(n):
                    rec.frame("vehicle_to_gcs", parsed[i % k], (T0_US + i) * 1000)
        timed(f"mcap write raw frames, {compression}", "mcap", mcap)
    if count(iter_mcap_frames(directory / "p.mcap")) != n:
        raise AssertionError("the MCAP does not hold every frame written")
    timed("mcap read raw frames", "mcap", lambda: count(iter_mcap_frames(directory / "p.mcap")))

    import numpy as np

    p = np.array([0.1, 0.2, -1.0])

    def records():
        with McapRecorder(directory / "r.mcap") as rec:
            for i in range(n):
                rec.record("/guard/state", {"p": p, "v": p, "attitude": None, "telemetry_rate_hz": 50.0},
                           (T0_US + i) * 1000, vehicle_time_s=i * 0.02)
    timed("mcap write /guard/state JSON records", "mcap", records)
    return rows


# --------------------------------------------------------------------------------------

def report(proto: list[dict], lin: dict, rec: list[dict], sig: Optional[dict] = None) -> str:
    w = max(len(r["what"]) for r in proto + rec + (sig["rows"] if sig else []))
    out = [f"{'protocol, us per call':<{w}}  {'mavguard':>9}  {'pymavlink':>9}  {'pymavlink / mavguard':>20}"]
    out += [f"{r['what']:<{w}}  {r['mavguard_us']:9.2f}  {r['pymavlink_us']:9.2f}  {r['ratio']:19.1f}x"
            for r in proto]
    out += ["", f"split of adversarial input: {lin['small_us_per_kib']:.0f} us/KiB at {lin['small_bytes']} B, "
            f"{lin['large_us_per_kib']:.0f} us/KiB at {lin['large_bytes']} B: ratio per byte "
            f"{lin['ratio_per_byte']:.2f} (1.0: linear time)", ""]
    if sig:
        out += [f"{'signing, us per frame':<{w}}  {'mavguard':>9}  {'pymavlink':>9}  {'pymavlink / mavguard':>20}"]
        out += [f"{r['what']:<{w}}  {r['mavguard_us']:9.2f}  {r['pymavlink_us']:9.2f}  {r['ratio']:19.1f}x"
                for r in sig["rows"]]
        out += [f"the gate's verification is {sig['gate_over_split']:.1f}x split of the same signed setpoint "
                f"({sig['split_setpoint_us']:.2f} us), which the loop does after the gate", ""]
    out += [f"{'recording':<{w}}  {'frames/s':>9}  {'target':>9}  {'x target':>20}"]
    out += [f"{r['what']:<{w}}  {r['frames_per_s'] / 1000:8.0f}k  {r['target'] / 1000:8.0f}k  {r['x_target']:19.1f}x"
            for r in rec]
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--number", type=int, default=20_000, help="calls per timeit run (protocol)")
    ap.add_argument("--repeat", type=int, default=5, help="timeit runs; the best counts")
    ap.add_argument("--frames", type=int, default=200_000, help="frames per recording figure")
    ap.add_argument("--quick", action="store_true", help="tiny counts: checks the script runs, nothing more")
    ap.add_argument("--dir", help="where the recordings are written (default: a temporary directory)")
    ap.add_argument("--json", metavar="OUT", help="write the results as JSON")
    args = ap.parse_args(argv)
    if args.quick:
        args.number, args.repeat, args.frames = 20, 1, 500
    print(f"{platform.python_implementation()} {platform.python_version()}, {platform.machine()}; "
          f"protocol best of {args.repeat} x {args.number} calls, recording {args.frames} frames", flush=True)
    proto = protocol_figures(args.number, args.repeat)
    sig = signing_figures(args.number, args.repeat)
    lin = linear_split(args.repeat)
    with tempfile.TemporaryDirectory(dir=args.dir) as d:
        rec = recording_figures(Path(d), args.frames)
    print(report(proto, lin, rec, sig))
    if args.json:
        Path(args.json).write_text(json.dumps({"protocol": proto, "linear_split": lin, "recording": rec,
                                               "signing": sig}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
