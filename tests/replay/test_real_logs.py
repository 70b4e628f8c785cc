"""``mavguard replay`` on real logs: it reads them as pymavlink reads them, and reports on a
log with no reference.

Three kinds of input, each compared with pymavlink's own reading of the same file
(``mavutil.mavlink_connection(path, robust_parsing=True)`` and a ``recv_match`` loop):

* ``../shared/data/ardupilot-vtol.tlog``, a real ArduPilot QuadPlane flight (MAVLink 1,
  an AUTO mission, no setpoints from a GCS); skipped with the reason when the folder is
  absent;
* a generated MAVLink 1 log with frames of an older dialect (msgid 142 under another
  CRC_EXTRA, the first of them where a DroneKit example log broke the old reader: the
  second record) and of ids today's dialect does not know;
* a recording (the synthetic flight recorded as the daemon records, and, slow, one the
  daemon itself made) with corrupt, truncated, garbage and implausibly stamped records
  injected.

Replay must read at least 99 % of the frames pymavlink decodes and exit 0, count each
kind of damage separately, and agree record for record with ``TlogReader(resync=True)``
(``test_reader.same``).
"""

from __future__ import annotations

import io
import json
import random
import struct
from collections import Counter
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import ardupilotmega as dialect

from mavguard.cli import main
from mavguard.protocol import build_frame
from mavguard.protocol.crc import CRC_EXTRA
from mavguard.recording import iter_tlog
from mavguard.replay.source import events
from mavguard.replay.synth import SynthOptions, write_flight_tlog

from ..protocol.support import pack
from ..recording.support import T0_US, UNKNOWN_MSGID, random_message, unknown_frame
from .test_reader import oracle_events, run, same

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"
VTOL = DATA / "ardupilot-vtol.tlog"
OLD_EXTRA = 200  # msgid 142's CRC_EXTRA in the "old dialect" (today's is 72)


@pytest.fixture
def pymavlink_read(monkeypatch):
    """pymavlink's reading of a tlog, message types counted; its global switches restored
    after the test (it sets MAVLINK20 and replaces ``mavutil.mavlink``)."""
    from pymavlink import mavutil

    monkeypatch.setattr(mavutil, "mavlink", mavutil.mavlink)
    monkeypatch.setattr(mavutil, "current_dialect", mavutil.current_dialect)
    monkeypatch.setenv("MAVLINK20", "1")

    def read(path) -> Counter:
        conn = mavutil.mavlink_connection(str(path), robust_parsing=True, dialect="ardupilotmega")
        got = Counter()
        try:
            while (m := conn.recv_match()) is not None:
                got[m.get_type()] += 1
        finally:
            conn.close()
        return got

    return read


def replay_json(path, tmp_path, capsys):
    out = tmp_path / f"{Path(path).stem}.json"
    rc = main(["replay", str(path), "--json", str(out), "--no-progress"])
    cap = capsys.readouterr()
    assert "Traceback" not in cap.err, cap.err
    return rc, json.loads(out.read_text()), cap.out, cap.err


def by_type(doc) -> Counter:
    """Our frames by message type (a rewritten setpoint's forwarded form counted too, as pymavlink does)."""
    got = Counter()
    for rates in doc["contents"]["rates"].values():
        for name, r in rates.items():
            got[name] += r["count"]
    got["SET_POSITION_TARGET_LOCAL_NED"] += doc["frames"]["rewritten"]
    return +got


def against_pymavlink(doc, pm: Counter) -> None:
    decoded = sum(n for t, n in pm.items() if t != "BAD_DATA")
    ours = by_type(doc)
    print(f"replay read {doc['records']} records, pymavlink decoded {decoded} "
          f"(+{pm['BAD_DATA']} BAD_DATA); skipped {doc['skipped']}; unknown ids {doc['unknown_ids']}")
    assert sum(ours.values()) == doc["records"]
    assert doc["records"] >= 0.99 * decoded
    for t, n in pm.items():
        if t != "BAD_DATA" and n >= 100:
            assert ours[t] >= 0.99 * n, (t, ours[t], n)


# -- the real QuadPlane flight --------------------------------------------------------------


@pytest.mark.skipif(not VTOL.is_file(), reason=f"no test data: {VTOL} is absent (../shared/data)")
def test_the_vtol_flight_is_read_as_pymavlink_reads_it_and_reported(tmp_path, capsys, pymavlink_read):
    from pymavlink import mavutil

    pm = pymavlink_read(VTOL)
    rc, doc, out, err = replay_json(VTOL, tmp_path, capsys)
    print(out)
    assert rc == 0 and doc["error"] is None, err
    against_pymavlink(doc, pm)
    assert doc["records"] == sum(pm.values()) and pm["BAD_DATA"] == 0  # a clean file: every frame
    held = doc["contents"]
    assert held["systems"]["1/1"]["role"] == "vehicle" and held["systems"]["1/1"]["autopilot"] == "ardupilotmega"
    assert held["setpoint_sources"] == {} and "setpoints: none" in out
    assert held["echoes"]["1/1"]["POSITION_TARGET_GLOBAL_INT"] == pm["POSITION_TARGET_GLOBAL_INT"]
    assert held["reboots"] == {"1": 1}
    assert held["signed"] == 0 and held["missions"]["1/1"]["MISSION_ITEM"] == pm["MISSION_ITEM"]
    # the modes flown: pymavlink's own list (mavmmaplog.flightmode_list), mode by mode
    conn = mavutil.mavlink_connection(str(VTOL))
    try:
        theirs = conn.flightmode_list()
    finally:
        conn.close()
    seconds = held["modes"]["1/1"]["seconds_by_mode"]
    assert sorted(seconds) == sorted(m.lower() for m, _, _ in theirs)
    for mode, a, b in theirs:
        assert abs(seconds[mode.lower()] - (b - a)) < 0.5, (mode, seconds, theirs)
    rate = held["rates"]["1/1"]["ATTITUDE"]
    assert rate["count"] == pm["ATTITUDE"] and 3.0 < rate["hz"] < 5.0  # ~4 Hz (../shared/data/README.md)
    assert "reference: none" in out and "qloiter" in out


# -- an older dialect and unknown ids -------------------------------------------------------

V1_CLASSES = [dialect.MAVLink_attitude_message, dialect.MAVLink_global_position_int_message,
              dialect.MAVLink_sys_status_message, dialect.MAVLink_vfr_hud_message,
              dialect.MAVLink_gps_raw_int_message, dialect.MAVLink_rc_channels_raw_message]


def old_dialect_log(path, seed: int, n: int = 3000) -> dict:
    """A MAVLink 1 ArduCopter log (stabilize, then guided) with frames of an older dialect
    (msgid 142, another definition: 40 bytes, CRC_EXTRA 200), alone or two in a row, and
    frames of v1 ids 3 and 8 and a v2 id no dialect knows; what went in, by kind."""
    rng = random.Random(seed)
    assert 3 not in CRC_EXTRA and 8 not in CRC_EXTRA and CRC_EXTRA[142] != OLD_EXTRA
    out, kinds = bytearray(), Counter()
    t = T0_US
    for i in range(n):
        t += rng.choice((2_000, 10_000, 20_000))
        if i == 1 or (i > 10 and rng.random() < 0.04):  # the old 142 (i == 1: record 2, as DroneKit's)
            for _ in range(2 if rng.random() < 0.3 else 1):
                raw = build_frame(142, rng.randbytes(40), sysid=1, compid=1, seq=i & 0xFF, version=1,
                                  crc_extra=OLD_EXTRA)
                out += struct.pack(">Q", t) + raw
                kinds["old142"] += 1
            continue
        x = rng.random()
        if x < 0.02:
            mid = rng.choice((3, 8))
            raw = build_frame(mid, rng.randbytes(rng.randint(4, 30)), sysid=1, compid=1, seq=i & 0xFF,
                              version=1, crc_extra=0)
            kinds[mid] += 1
        elif x < 0.025:
            raw = unknown_frame(rng, i)
            kinds[UNKNOWN_MSGID] += 1
        elif x < 0.1:
            mode = 0 if i < n // 2 else 4  # stabilize, guided
            raw = pack(dialect.MAVLink_heartbeat_message(2, 3, 0x81 | 0x10, mode, 4, 3), version=1, seq=i & 0xFF)
            kinds["heartbeat"] += 1
        else:
            raw = pack(random_message(rng, rng.choice(V1_CLASSES)), version=1, seq=i & 0xFF)
        out += struct.pack(">Q", t) + raw
        kinds["records"] += 1
    Path(path).write_bytes(bytes(out))
    return kinds


@pytest.mark.parametrize("seed", [1, 2])
def test_a_log_with_an_older_dialect_and_unknown_ids(tmp_path, capsys, pymavlink_read, seed):
    path = tmp_path / "old-dialect.tlog"
    kinds = old_dialect_log(path, seed)
    f = same(path)  # the index and TlogReader(resync=True) agree, record for record
    assert f.info.error is None and f.info.records == kinds["records"]
    assert f.info.other_dialect == {142: kinds["old142"]} and f.info.corrupt == 0 == f.info.truncated
    assert f.info.unknown_ids == {k: kinds[k] for k in (3, 8, UNKNOWN_MSGID) if kinds[k]}
    pm = pymavlink_read(path)
    assert pm["BAD_DATA"] == kinds["old142"]  # pymavlink: a bad CRC, the frame's bytes consumed
    rc, doc, out, err = replay_json(path, tmp_path, capsys)
    assert rc == 0 and doc["error"] is None, err
    against_pymavlink(doc, pm)
    assert doc["skipped"]["other_dialect"] == {"142": kinds["old142"]}
    assert "of another dialect" in out and "RESOURCE_REQUEST (id 142)" in out
    held = doc["contents"]
    assert held["systems"]["1/1"]["type"] == "quadrotor"
    assert set(held["modes"]["1/1"]["seconds_by_mode"]) == {"stabilize", "guided"}
    assert held["modes"]["1/1"]["armed_seconds"] > 0.9 * held["span_s"]


# -- damage injected into a recording -------------------------------------------------------


def damage(data: bytes, seed: int) -> tuple[bytes, Counter]:
    """``data`` (a tlog) with payload bytes flipped, records cut short, garbage inserted and
    one timestamp made implausible, in records at least 20 apart; what was done, by kind."""
    rng = random.Random(seed)
    recs = list(iter_tlog(io.BytesIO(data)))
    spans, p = [], 0
    for _, raw in recs:
        spans.append((p, p + 8 + len(raw)))
        p += 8 + len(raw)
    picks = sorted(rng.sample(range(5, len(recs) - 5, 20), 14))
    plan = ["flip"] * 6 + ["cut"] * 4 + ["junk"] * 3 + ["stamp"]
    rng.shuffle(plan)
    out, done, last = bytearray(), Counter(), 0
    for k, what in zip(picks, plan):
        a, b = spans[k]
        out += data[last:a]
        rec = bytearray(data[a:b])
        raw = recs[k][1]
        hl = 10 if raw[0] == 0xFD else 6
        if what == "flip" and raw[1] >= 4:
            rec[8 + hl + rng.randrange(raw[1])] ^= rng.randint(1, 255)
        elif what == "cut":
            rec = rec[:8 + len(raw) // 2]
            done["cut_bytes"] += len(rec)
        elif what == "junk":
            junk = bytes(rng.randint(0, 0xFC) for _ in range(rng.randint(1, 120)))
            out += junk
            done["junk_bytes"] += len(junk)
        elif what == "stamp":
            rec[0] = 0xFF  # year ~580,000
        else:
            what = "none"
        done[what] += 1
        out += rec
        last = b
    out += data[last:]
    done["records"] = len(recs)
    return bytes(out), done


def check_damaged(path, done: Counter, tmp_path, capsys, pymavlink_read, calls: bool = True) -> dict:
    """``calls``: the guard's calls and events over both readings compared too (``same``),
    else only what the two readings found (``SourceInfo``)."""
    if calls:
        info = same(path).info
    else:
        info = run(events(str(path))).info
        assert info == run(oracle_events(str(path))).info
    lost = done["flip"] + done["cut"] + done["stamp"]
    print(f"injected {dict(done)}; read {info.records} records, corrupt {info.corrupt}, truncated "
          f"{info.truncated}, garbage {info.garbage}, other dialect {info.other_dialect}, "
          f"{info.skipped_bytes} bytes skipped")
    assert info.error is None and info.records == done["records"] - lost
    assert info.corrupt == done["flip"] + done["stamp"] and not info.other_dialect
    assert info.truncated == done["cut"] and info.garbage == done["junk"]
    pm = pymavlink_read(path)
    rc, doc, out, err = replay_json(path, tmp_path, capsys)
    assert rc == 0 and doc["error"] is None, err
    against_pymavlink(doc, pm)
    assert "Reading skipped" in out and "truncated record" in out
    assert doc["vehicles"]["1"]["counters"]["estimated"] > 0
    return doc


@pytest.mark.parametrize("seed", [3, 4])
def test_damage_in_a_recorded_flight_is_skipped_and_counted(tmp_path, capsys, pymavlink_read, seed):
    clean = tmp_path / "flight.tlog"
    write_flight_tlog(str(clean), SynthOptions("paper-bias", duration=8.0, mavlink1_every=7))
    data, done = damage(clean.read_bytes(), seed)
    assert done["flip"] and done["cut"] and done["junk"] and done["stamp"]
    path = tmp_path / "damaged.tlog"
    path.write_bytes(data)
    check_damaged(path, done, tmp_path, capsys, pymavlink_read)


@pytest.mark.slow
def test_damage_in_a_recording_the_daemon_made(tmp_path, capsys, pymavlink_read):
    """The daemon's own tlog of a compensated paper-bias flight (rewrites, refreshes)."""
    from mavguard.testing import fly_scenario, start_stack

    tlog = tmp_path / "g.tlog"
    st = start_stack(scenario="paper-bias", speed=5.0, mode="compensate", work_dir=tmp_path, tlog=tlog)
    try:
        fly_scenario(st)
    finally:
        st.stop()
    pm_clean = pymavlink_read(tlog)
    data, done = damage(tlog.read_bytes(), 5)
    path = tmp_path / "damaged.tlog"
    path.write_bytes(data)
    # the readings only: the guard's params stage times its deadlines by the events it is
    # handed, which differ between the two readings (test_reader's live recordings)
    doc = check_damaged(path, done, tmp_path, capsys, pymavlink_read, calls=False)
    assert doc["records"] >= sum(pm_clean.values()) - 14  # at most the damaged records lost
