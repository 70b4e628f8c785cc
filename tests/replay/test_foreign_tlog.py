"""``mavguard replay`` on a tlog another tool wrote: MAVProxy forwarding a mock flight.

    scripted GCS <-> MAVProxy 1.8.75 (--logfile) <-> attacker (paper-bias) <-> mock PX4

No mavguard in the path: MAVProxy writes the tlog, the attacker applies the
scenario's bias attack from paper time 5 s, the mock adds the AUD from 15 s, and the
GCS flies the paper's circle in OFFBOARD.  Then ``mavguard replay`` (a subprocess,
as a user runs it) must find the PX4 vehicle, take the GCS's setpoints as the
reference, flag the attack within 0.5 s of its onset with no flag before, go 0, 1, 3,
and report the tracking error of an unprotected flight (metres).

What MAVProxy 1.8.75 writes (read back here with pymavlink, every record printed by
sender and link bits): each record is an 8-byte big-endian epoch-microsecond stamp
(``time.time()``) and one frame.  Frames from the vehicle carry their link number in
the two low bits (0, the first master); frames MAVProxy sends itself (its HEARTBEAT)
carry 3; frames from the GCS (``--out``), which it forwards raw, carry no tag: their
low bits are whatever the clock said.  Both directions are in the file.

A slow end-to-end test: MAVProxy missing is a failure with the install recipe, not a skip.
"""

import importlib
import importlib.util
import json
import math
import select
import struct
import subprocess
import sys
import time
from collections import Counter

import pytest

from mavguard.gcs import ScriptedGcs, tracking_metrics
from mavguard.testing import (
    MAVPROXY_RECIPE,
    default_t0,
    flag_sequence,
    start_mavproxy,
    start_stack,
)

pytestmark = pytest.mark.slow

SPEED = 5.0
# vehicle seconds added to the lead-in for MAVProxy's start-up (~0.5 s wall = 2.5 vehicle s),
# which begins after the vehicle clock does (start_stack starts the vehicle last)
STARTUP_MARGIN = 5.0
RATE = 50.0  # LOCAL_POSITION_NED / ATTITUDE rate the GCS asks for (the guard config's telemetry.rate)
MAV_CMD_SET_MESSAGE_INTERVAL = 511
VEHICLE, GCS_ID, MAVPROXY_ID = (1, 1), (255, 190), (255, 230)


def need(module: str):
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        pytest.fail(f"{module} cannot be imported ({exc}); install it: {MAVPROXY_RECIPE}", pytrace=False)


def read_tlog(path) -> list:
    """(stamp_us, (sysid, compid), message type) per record, decoded by pymavlink."""
    from pymavlink.dialects.v20 import ardupilotmega as mav

    parser = mav.MAVLink(None)
    parser.robust_parsing = True
    out = []
    data = path.read_bytes()
    i = 0
    while i + 8 < len(data):
        (us,) = struct.unpack(">Q", data[i:i + 8])
        stx = data[i + 8]
        if stx == 0xFD:
            n = 10 + data[i + 9] + 2 + (13 if data[i + 10] & 1 else 0)
        elif stx == 0xFE:
            n = 6 + data[i + 9] + 2
        else:
            raise AssertionError(f"tlog record at byte {i} does not start with a MAVLink frame")
        frame = data[i + 8:i + 8 + n]
        msgs = parser.parse_buffer(frame) or []
        assert len(msgs) == 1, f"tlog record at byte {i}: {msgs}"
        m = msgs[0]
        out.append((us, (m.get_srcSystem(), m.get_srcComponent()), m.get_type()))
        i += 8 + n
    assert i == len(data), f"tlog ends with {len(data) - i} bytes of a partial record"
    return out


def wait_for_peer(gcs: ScriptedGcs, mavproxy, timeout: float = 20.0) -> None:
    """Until MAVProxy's first datagram reaches the GCS's udpin socket (the GCS then knows
    where to send)."""
    deadline = time.monotonic() + timeout
    while not gcs.link.peers:
        assert mavproxy.alive(), f"MAVProxy exited: {mavproxy.output()[-2000:]}"
        assert time.monotonic() < deadline, f"nothing from MAVProxy in {timeout:.0f} s: {mavproxy.output()[-2000:]}"
        ready, _, _ = select.select([gcs.link.fileno()], [], [], 0.1)
        if ready:
            gcs.link.recv(256)


def test_replay_reads_a_tlog_mavproxy_wrote_while_forwarding_the_paper_bias_flight(tmp_path):
    if importlib.util.find_spec("MAVProxy") is None:
        pytest.fail(f"MAVProxy is not installed; {MAVPROXY_RECIPE}", pytrace=False)
    need("serial")
    wall0 = time.monotonic()
    tlog = tmp_path / "mavproxy-flight.tlog"
    t0 = default_t0(SPEED) + STARTUP_MARGIN
    gcs = ScriptedGcs("udpin:127.0.0.1:0", speed_hint=SPEED)
    stack = mavproxy = None
    try:
        stack = start_stack(scenario="paper-bias", speed=SPEED, guard=False, work_dir=tmp_path, t0=t0)
        gport = int(gcs.link.url.rsplit(":", 1)[1])
        mavproxy = start_mavproxy(stack.gcs_url, out=f"udpout:127.0.0.1:{gport}", tlog=tlog,
                                  work_dir=tmp_path)
        wait_for_peer(gcs, mavproxy)
        # what a GCS does on a PX4 (MAVSDK, QGC): ask for the telemetry it needs; the mock's
        # PX4 face sends LOCAL_POSITION_NED at 1 Hz otherwise (MAVProxy's REQUEST_DATA_STREAM
        # is ArduPilot's)
        for msgid in (32, 30):
            gcs.command(MAV_CMD_SET_MESSAGE_INTERVAL, msgid, 1e6 / RATE)
        log = gcs.fly(stack.lead_in.at, stack.t_end)
        assert mavproxy.alive(), f"MAVProxy exited during the flight: {mavproxy.output()[-2000:]}"
    finally:
        gcs.close()
        status = mavproxy.stop() if mavproxy is not None else None
        final = stack.stop() if stack is not None else {}
    flight_wall = time.monotonic() - wall0
    onset, aud = stack.onset, stack.t0 + stack.scenario.disturbances.windows[0].start
    assert log.in_mode_at is not None and log.in_mode_at < stack.t0, (
        f"the GCS took OFFBOARD at vehicle time {log.in_mode_at}, after the circle's start {stack.t0}: "
        f"MAVProxy started later than STARTUP_MARGIN allows")
    assert final["vehicle"]["counters"]["setpoints_rejected"] == 0

    # ---- what MAVProxy wrote ----------------------------------------------------------
    assert tlog.is_file(), mavproxy.output()[-2000:]
    records = read_tlog(tlog)
    by_sender = Counter((who, us & 3) for us, who, _ in records)
    types = Counter((who, mtype) for _, who, mtype in records)
    links = {name: {bits: by_sender[(who, bits)] for bits in range(4) if by_sender[(who, bits)]}
             for name, who in (("vehicle", VEHICLE), ("GCS", GCS_ID), ("MAVProxy", MAVPROXY_ID))}
    tlog_setpoints = types[(GCS_ID, "SET_POSITION_TARGET_LOCAL_NED")]
    tlog_samples = types[(VEHICLE, "LOCAL_POSITION_NED")]
    stamps = [us for us, _, _ in records]
    back = sum(1 for a, b in zip(stamps, stamps[1:]) if b < a)
    print(f"\nflight through MAVProxy: {flight_wall:.1f} s wall at speed {SPEED}, t0 {stack.t0} s, "
          f"OFFBOARD at vehicle {log.in_mode_at:.2f} s; GCS sent {len(log.setpoints)} setpoints, got "
          f"{len(log.samples)} LOCAL_POSITION_NED; MAVProxy exit status {status}")
    print(f"MAVProxy's tlog: {len(records)} records, {tlog.stat().st_size} bytes, "
          f"{len(set(w for _, w, _ in records))} senders, stamps going back {back} times; "
          f"link bits (value: records) {links}")
    print(f"  GCS frames in it: { {t: n for (w, t), n in types.items() if w == GCS_ID} }")
    print(f"  MAVProxy's own: { {t: n for (w, t), n in types.items() if w == MAVPROXY_ID} }")
    assert set(links["vehicle"]) == {0}  # the first master's link number
    assert set(links["MAVProxy"]) == {3}  # its own sends (master_send_callback)
    assert tlog_setpoints >= 0.98 * len(log.setpoints)  # MAVProxy logs what it forwards
    assert tlog_samples >= 0.95 * len(log.samples)
    assert tlog_samples >= 0.8 * RATE * (stack.t_end - stack.t0)  # the rate request went through

    # ---- mavguard replay ----------------------------------------------------------------
    out = tmp_path / "replay.json"
    t_rep = time.monotonic()
    run = subprocess.run([sys.executable, "-m", "mavguard", "replay", str(tlog), "--json", str(out),
                          "--no-progress"], cwd=tmp_path, stdin=subprocess.DEVNULL, capture_output=True,
                         text=True, timeout=120)
    replay_wall = time.monotonic() - t_rep
    print(f"mavguard replay ({replay_wall:.1f} s wall, exit {run.returncode}):\n{run.stdout.rstrip()}")
    if run.stderr.strip():
        print(f"stderr: {run.stderr.rstrip()}")
    assert "Traceback" not in run.stdout + run.stderr, run.stderr
    assert run.returncode == 0, run.stderr
    doc = json.loads(out.read_text())
    assert doc["format"] == "tlog" and doc["error"] is None
    assert doc["records"] == len(records)
    assert doc["frames"]["garbage"] == 0 and doc["frames"]["rewritten"] == 0
    assert doc["mode"] == "monitor"  # nothing in the file says a guard compensated

    assert list(doc["vehicles"]) == ["1"], doc["vehicles"].keys()
    v = doc["vehicles"]["1"]
    c = v["counters"]
    assert v["autopilot"] == "px4"
    # the reference: the GCS's SET_POSITION_TARGET_LOCAL_NED, every one of them, all usable
    assert c["setpoints"] == tlog_setpoints and c["setpoints_unusable"] == 0 and not v["reference_problems"]
    assert "reference: the GCS's setpoints (SET_POSITION_TARGET_LOCAL_NED" in run.stdout
    assert c["telemetry_samples"] == tlog_samples
    assert c["estimated"] >= 0.8 * RATE * (stack.t_end - stack.t0)

    tr = v["transitions"]
    timeline = [(round(f["t"] - stack.t0, 2), f["flag"]) for f in tr]
    first_attack = next((f["t"] for f in tr if f["flag"] in (1, 3)), None)
    first_3 = next((f["t"] for f in tr if f["flag"] == 3), None)
    from_onset = v["metrics"]["from_onset"]
    yp = from_onset[0]["mae_p"] if from_onset else None
    # the GCS's own view of the same flight: its telemetry against the trajectory it flew
    gcs_m = tracking_metrics(log.samples, lambda t: stack.lead_in.at(t)[0],
                             first_attack if first_attack is not None else onset, stack.t_end)
    print(f"replay figures: {doc['records']} records; vehicle 1 {v['autopilot']}, "
          f"{c['telemetry_samples']} samples, {c['estimated']} analysed, {c['setpoints']} setpoints; "
          f"flag timeline (paper time s, flag) {timeline}; onset {onset - stack.t0:g} s, attack flagged "
          f"{None if first_attack is None else round(first_attack - onset, 3)} s after it; AUD at "
          f"{aud - stack.t0:g} s, flag 3 {None if first_3 is None else round(first_3 - aud, 3)} s after it; "
          f"Y_p from the flagged onset {yp if yp is None else round(yp, 3)} m, G_p "
          f"{from_onset[0]['std_p'] if from_onset else None} m (the GCS's own telemetry: "
          f"{gcs_m['mae_p']:.3f} m over {gcs_m['n']} samples); restarts {v['restarts']}, "
          f"pauses {v['pauses']}")

    assert tr and tr[0]["flag"] == 0, timeline
    assert all(f["flag"] == 0 for f in tr if f["t"] < onset), f"a flag before the onset: {timeline}"
    assert first_attack is not None and 0.0 <= first_attack - onset <= 0.5, timeline
    assert flag_sequence(tr) == [0, 1, 3], timeline
    assert aud <= first_3 <= aud + 2.0, timeline
    # unprotected: metres of error (a guard compensating keeps it near 1 cm, docs/proxy.md)
    assert yp is not None and yp > 1.0, yp
    assert math.isclose(yp, gcs_m["mae_p"], rel_tol=0.03), (yp, gcs_m)
