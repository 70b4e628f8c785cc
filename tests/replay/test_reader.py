"""The replay's reader: the guard pass over its events makes the same engine calls (CallLog
arrays bit for bit), counters, events and SourceInfo as over a per-record reading of the file
built as the forwarding loop builds its events; broken files, MCAP, live recordings."""

import math
import os
import struct

import numpy as np
import pytest

from mavguard.protocol import CrcStatus, build_frame, sign_frame, split
from mavguard.protocol.messages import (
    Attitude,
    CommandAck,
    Heartbeat,
    LocalPositionNed,
    SetPositionTargetLocalNed,
    SystemTime,
)
from mavguard.proxy.clock import seconds
from mavguard.proxy.events import SETPOINT_IDS, GuardSetpoint, decode_setpoint, gcs_datagram, vehicle_datagram
from mavguard.recording import Direction, McapRecorder, TlogWriter, iter_tlog
from mavguard.replay.run import guard_calls, guard_pass, replay
from mavguard.replay.source import ReplayError, SourceInfo, batched, events
from mavguard.replay.synth import SynthOptions, write_flight_tlog

FIELDS = ("ref_p", "ref_v", "ref_a", "ref_yaw", "t", "p", "v", "att", "ref", "ev_t", "ev_ref", "ev_before")


class Pass:
    def __init__(self, info, vehicles, events):
        self.info, self.vehicles, self.events = info, vehicles, events


def oracle_events(path):
    """The per-record reading the vectorised tlog reader replaces: ``TlogReader`` record by
    record (resynchronising, its gaps counted by kind), ``split``, and the events built from
    the bytes as the forwarding loop builds them (the guard decodes them), with the
    recorder's link rules."""
    from mavguard.recording import TlogReader

    info = SourceInfo(str(path), "tlog", os.path.getsize(path))

    def counted(raw):
        items = split(raw)
        for it in items:
            if it.crc_status is CrcStatus.UNKNOWN:
                info.unknown_ids[it.msgid] = info.unknown_ids.get(it.msgid, 0) + 1
            info.frames_v1 += it.version == 1
            info.frames_v2 += it.version == 2
            info.signed += it.signed
        return items

    def gen():
        reader = TlogReader(str(path), resync=True)
        held = None  # a link-1 setpoint waiting for its forwarded form
        for t_us, raw in reader:
            info.records += 1
            link = t_us & 3
            info.links[link] = info.links.get(link, 0) + 1
            wall = seconds(t_us & ~3)
            info.wall_start = wall if info.wall_start is None else info.wall_start
            info.wall_end = wall
            fr = split(raw)[0]
            if held is not None:
                h_wall, h_raw, h_fr = held
                held = None
                if link == 3 and fr.msgid == h_fr.msgid and (fr.seq, fr.sysid, fr.compid, raw[0]) == (
                        h_fr.seq, h_fr.sysid, h_fr.compid, h_raw[0]):
                    info.rewritten += 1
                    yield gcs_datagram(h_raw, h_wall, int(h_wall * 1e9), {0: raw})
                    continue
                yield gcs_datagram(h_raw, h_wall, int(h_wall * 1e9))
            counted(raw)
            if fr.msgid in SETPOINT_IDS:
                if link == 1:
                    held = (wall, raw, fr)
                    continue
                if link == 3 and (fr.sysid, fr.compid) == (255, 191):
                    info.guard_setpoints += 1
                    yield GuardSetpoint(wall, int(wall * 1e9), decode_setpoint(fr))
                    continue
                yield gcs_datagram(raw, wall, int(wall * 1e9))
            else:
                yield vehicle_datagram(raw, wall, int(wall * 1e9))
        if held is not None:
            yield gcs_datagram(held[1], held[0], int(held[0] * 1e9))
        if reader.error is not None:
            info.error, info.error_offset = reader.error.reason, reader.error.offset
        for g in reader.gaps:
            info.skipped_bytes += g.length
            if g.kind == "other_dialect":
                info.other_dialect[g.msgid] = info.other_dialect.get(g.msgid, 0) + 1
            else:
                setattr(info, g.kind, getattr(info, g.kind) + 1)

    return info, batched(gen())


def run(info_stream, use_attitude=True):
    info, stream = info_stream
    vehicles, evs = guard_calls(stream, use_attitude)
    return Pass(info, vehicles, evs)


def same(path, use_attitude=True):
    """The guard pass over the vectorised reader's events makes the calls it makes over the
    per-record reading of the same file (tlog); an MCAP has one reader: its pass."""
    f = run(events(str(path)), use_attitude)
    if str(path).endswith(".mcap"):
        return f
    g = run(oracle_events(str(path)), use_attitude)
    assert f.info == g.info
    assert list(f.info.links) == list(g.info.links)
    assert f.vehicles.keys() == g.vehicles.keys()
    for sysid, a in f.vehicles.items():
        b = g.vehicles[sysid]
        for name in FIELDS:
            x, y = getattr(a.log, name), getattr(b.log, name)
            assert x.dtype == y.dtype and x.shape == y.shape, name
            assert np.array_equal(x, y, equal_nan=True), name
        assert (a.autopilot, a.counters, a.pauses, a.ref_problems) == (b.autopilot, b.counters, b.pauses,
                                                                        b.ref_problems)
    assert f.events == g.events
    return f


# -- synthetic flights ----------------------------------------------------------------------

SYNTH = {
    "clean": SynthOptions("paper-bias", duration=20.0),
    "reboot": SynthOptions("paper-bias", duration=14.0, reboot_at=8.0),
    "gap": SynthOptions("paper-bias", duration=14.0, gap=(3.0, 4.6)),
    "mavlink1": SynthOptions("paper-bias", duration=12.0, mavlink1_every=7),
    "monitor": SynthOptions("paper-bias", duration=10.0, compensate=False, plant="point-mass"),
    "global": SynthOptions("paper-bias", duration=4.0, global_setpoints_only=True),
    "second_vehicle": SynthOptions("paper-bias", duration=6.0, second_vehicle=True),
}


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    d = tmp_path_factory.mktemp("synth")
    out = {}
    for name, opts in SYNTH.items():
        out[name] = d / f"{name}.tlog"
        write_flight_tlog(str(out[name]), opts)
    return out


@pytest.mark.parametrize("name", list(SYNTH))
def test_synthetic_flights_give_the_per_record_calls(synth, name):
    f = same(synth[name])
    c = f.vehicles[1].counters
    if name == "global":
        assert c["estimated"] == 0 and c["setpoints"] == 0
    else:
        assert c["estimated"] > 0.9 * c["telemetry_samples"] > 0
    if name == "reboot":
        assert c["reboots"] == 1
    if name == "mavlink1":
        assert f.info.frames_v1 > 0


def test_two_vehicles_each_get_their_own_calls(synth):
    f = same(synth["second_vehicle"])
    assert set(f.vehicles) == {1, 2}
    assert f.vehicles[2].counters["telemetry_samples"] > 0


def test_without_attitude(synth):
    f = same(synth["clean"], use_attitude=False)
    assert np.isnan(f.vehicles[1].log.att).all()


def test_a_tlog_that_breaks_part_way(synth, tmp_path):
    data = synth["clean"].read_bytes()
    cut = tmp_path / "cut.tlog"
    cut.write_bytes(data[: len(data) // 2 + 5])
    f = same(cut)
    assert f.info.error and f.info.error_offset < len(data) // 2 + 5
    # damage in the middle is skipped and counted, the records after it are read
    ends = np.cumsum([8 + len(raw) for _, raw in iter_tlog(str(synth["clean"]))])
    total = ends.size
    # a flipped bit in the payload of record 1000: a bad CRC, one whole record skipped
    bad = bytearray(data)
    bad[int(ends[999]) + 8 + 12] ^= 0x10
    p = tmp_path / "bad.tlog"
    p.write_bytes(bytes(bad))
    f = same(p)
    assert f.info.error is None and f.info.records == total - 1 and f.info.corrupt == 1
    # an implausible timestamp (past 2100) on record 1500
    p.write_bytes(data[:int(ends[1499])] + b"\xff" + data[int(ends[1499]) + 1:])
    f = same(p)
    assert f.info.error is None and f.info.records == total - 1 and f.info.corrupt == 1
    # bytes inserted between records: a garbage run, every record read
    p.write_bytes(data[:int(ends[300])] + b"\x00\x01\x02" + data[int(ends[300]):])
    f = same(p)
    assert f.info.records == total and f.info.garbage == 1 and f.info.skipped_bytes == 3
    # bytes inserted inside a record: that record is cut by the next one
    p.write_bytes(data[:5000] + b"\x00\x01\x02" + data[5000:])
    f = same(p)
    assert f.info.error is None and f.info.records >= total - 2


def test_files_without_a_vehicle(tmp_path):
    junk = tmp_path / "junk.tlog"
    junk.write_bytes(np.random.default_rng(1).integers(0, 256, 5000, dtype=np.uint8).tobytes())
    f = same(junk)
    assert f.vehicles == {} and f.info.error is not None and f.info.error_offset == 0
    empty = tmp_path / "empty.tlog"
    empty.write_bytes(b"")
    with pytest.raises(ReplayError):
        events(str(empty))


def test_replay_runs_both_vehicles_through_the_engine(synth):
    from tests.estimation.helpers import GAINS, RIGID_BODY

    cfg = {m: RIGID_BODY.engine_config(GAINS, compensation=c) for m, c in
           (("monitor", "none"), ("compensate", RIGID_BODY.compensation.mode))}
    two = replay(str(synth["second_vehicle"]), lambda m: cfg[m])
    assert set(two.vehicles) == {1, 2} and two.mode == "compensate"
    one = replay(str(synth["clean"]), lambda m: cfg[m])
    a, b = one.vehicles[1].track, two.vehicles[1].track
    assert a.flag.size > 0 and b.flag.size > 0


# -- random recordings: every rule the pass mirrors ----------------------------------------------

KEY = bytes(range(32))
MASKS = [0xDF8, 0x9F8, 0xDC7, 0xC3F, 0xDC0, 0xC00,  # position, +yaw, velocity, acceleration, p+v, p+v+a
         0xDFA, 0xE00, 0xFFF, 0xDF8 | 0x200, 0xC3F | 0x200, 0x1DF8, 0xDC6]  # partial, force, none...
PX4_OFFBOARD, PX4_POSCTL = 6 << 16, 3 << 16


class _Gen:
    """A random flight log of one vehicle (sysid 1) and its GCS, frame by frame."""

    def __init__(self, seed: int, n: int):
        self.rng = np.random.default_rng(seed)
        self.n = n
        self.seq = {}

    def frame(self, msg, sysid, compid, v1=False, signed=False, msgid=None, crc_extra=None, seq=None):
        k = (sysid, compid)
        s = self.seq[k] = (self.seq.get(k, -1) + 1) & 0xFF if seq is None else seq
        payload = msg if isinstance(msg, bytes) else msg.to_payload()
        mid = msg.MSG_ID if msgid is None else msgid
        raw = build_frame(mid, payload, sysid=sysid, compid=compid, seq=s, version=1 if v1 else 2,
                          crc_extra=crc_extra)
        if signed and not v1:
            raw = sign_frame(raw, KEY, 1, 1000 + s, crc_extra)
        return raw

    def setpoint(self, tb, target=1, compid=190, rewritten=False):
        """A setpoint frame (and, ``rewritten``, its forwarded form: same header, another content)."""
        r = self.rng
        m = int(r.choice(MASKS)) if r.random() < 0.3 else 0xDF8
        frame = 1 if r.random() > 0.04 else int(r.choice([7, 8, 9]))
        vals = [float(x) for x in r.normal(0, 2, 9)]
        if r.random() < 0.03:
            vals[int(r.integers(9))] = math.nan
        yaw = float(r.normal()) if r.random() > 0.1 else math.nan
        v1, signed = r.random() < 0.05, r.random() < 0.05
        raw = self.frame(SetPositionTargetLocalNed(tb, *vals, yaw, 0.0, m, target, 1, frame), 255, compid,
                         v1=v1, signed=signed)
        if not rewritten:
            return raw
        vals[6:9] = r.normal(0, 1, 3)  # the correction, as acceleration feed-forward
        fwd = self.frame(SetPositionTargetLocalNed(tb, *vals, yaw, 0.0, m & ~0x1C0, target, 1, frame), 255,
                         compid, v1=v1, signed=signed, seq=self.seq[(255, compid)])
        return raw, fwd

    def records(self):
        """(t_us, link, frame) in file order."""
        r = self.rng
        t_us = 1_700_000_000_000_000
        tb = 5000
        custom, base, ap, vtype = PX4_OFFBOARD, 0x80 | 1, 12, 2
        out = []
        for _ in range(self.n):
            t_us += int(r.choice([0, 400, 1000, 1800, 2100, 3000, 20_000], p=[.1, .2, .2, .2, .1, .1, .1]))
            if r.random() < 0.01:
                t_us -= 5000  # a receive time going back (a foreign log)
            x = r.random()
            v1 = r.random() < 0.05
            if x < 0.26:  # LOCAL_POSITION_NED (mostly forward; out of order; a reboot)
                y = r.random()
                tb = tb - 30 if y < 0.03 else (200 if y < 0.035 else tb + 20)
                comp = 1 if r.random() > 0.02 else 154
                out.append((t_us, 0, self.frame(LocalPositionNed(tb, *r.normal(0, 1, 6)), 1, comp, v1=v1)))
                if r.random() < 0.7:  # its ATTITUDE, right after or a little later
                    t_us += int(r.choice([100, 1500, 2500]))
                    ta = tb + int(r.choice([0, 0, 0, -10, 5, -700]))
                    out.append((t_us, 0, self.frame(Attitude(max(ta, 0), *r.normal(0, 0.3, 6)), 1,
                                                    1 if r.random() > 0.03 else 154, v1=v1)))
            elif x < 0.31:  # ATTITUDE on its own
                out.append((t_us, 0, self.frame(Attitude(tb + int(r.integers(-30, 30)), *r.normal(0, 0.3, 6)),
                                                1, 1, signed=r.random() < 0.2)))
            elif x < 0.65:  # the GCS's setpoint: as sent, or rewritten (original on link 1), or broadcast
                target = 1 if r.random() > 0.05 else int(r.choice([0, 7]))
                if r.random() < 0.4:
                    sp, fwd = self.setpoint(tb, target, rewritten=True)
                    out.append((t_us, 1, sp))
                    if r.random() > 0.03:
                        out.append((t_us, 3, fwd))
                else:
                    out.append((t_us, int(r.choice([3, 3, 3, 0])), self.setpoint(tb, target)))
            elif x < 0.72:  # the guard's own refresh
                out.append((t_us, 3, self.setpoint(tb, 1, compid=191)))
            elif x < 0.79:  # HEARTBEATs: the autopilot (mode changes), a gimbal, the GCS
                y = r.random()
                if y < 0.15:
                    custom = int(r.choice([PX4_OFFBOARD, PX4_POSCTL, 4 | 4 << 16 | 4 << 24]))
                    base = int(r.choice([0x81, 0x81, 0x01]))
                if y < 0.05 and r.random() < 0.3:
                    ap, vtype, custom = (3, 2, int(r.choice([4, 5]))) if ap == 12 else (12, 2, PX4_OFFBOARD)
                comp = 1 if r.random() > 0.05 else 154
                out.append((t_us, 0, self.frame(Heartbeat(custom, vtype, ap, base, 4, 3), 1, comp, v1=v1)))
                if r.random() < 0.5:
                    out.append((t_us, 3, self.frame(Heartbeat(0, 6, 8, 0, 4, 3), 255, 190)))
            elif x < 0.9:  # what the guard ignores: other messages, another dialect, an ACK
                y = r.random()
                if y < 0.4:
                    out.append((t_us, 0, self.frame(SystemTime(t_us, tb), 1, 1)))
                elif y < 0.6:
                    out.append((t_us, 0, self.frame(b"\x01\x02\xfd\x03", 1, 1, msgid=60001, crc_extra=7)))
                elif y < 0.8:
                    out.append((t_us, 0, self.frame(CommandAck(511, 0), 1, 1)))
                else:
                    out.append((t_us, 2, self.frame(SystemTime(0, 1), 1, 191)))
        return out


def _write_tlog(path, recs):
    with TlogWriter(str(path)) as w:
        for t_us, link, raw in recs:
            w.write(raw, t_us, link=link)


@pytest.mark.parametrize("seed", range(12))
def test_random_tlogs(tmp_path, seed):
    path = tmp_path / "r.tlog"
    _write_tlog(path, _Gen(seed, 2500).records())
    f = same(path, use_attitude=seed % 4 != 3)
    c = f.vehicles[1].counters
    assert c["telemetry_samples"] > 300 and c["setpoints"] > 500


def _write_mcap(path, recs, cut=None):
    """The records as mavguard's recorder writes them (links as RecordStage maps them)."""
    with McapRecorder(str(path), chunk_size=4096) as mc:
        i = 0
        while i < len(recs):
            t_us, link, raw = recs[i]
            t_ns = (t_us & ~3) * 1000
            if link == 1 and i + 1 < len(recs) and recs[i + 1][1] == 3 and recs[i + 1][2][0] == raw[0]:
                mc.rewrite(raw, recs[i + 1][2], t_ns)
                i += 2
                continue
            sender = (raw[5], raw[6]) if raw[0] == 0xFD else (raw[3], raw[4])
            if link == 3 and sender == (255, 191):
                d = Direction.GUARD_TO_VEHICLE
            elif link == 2:
                d = Direction.GUARD_TO_GCS
            else:
                d = Direction.GCS_TO_VEHICLE if link in (1, 3) else Direction.VEHICLE_TO_GCS
            mc.frame(d, raw, t_ns)
            if i % 50 == 0:
                mc.record("/guard/events", {"severity": 6, "kind": "info", "text": "x"}, t_ns)
            i += 1


@pytest.mark.parametrize("seed", range(4))
def test_random_mcaps(tmp_path, seed):
    path = tmp_path / "r.mcap"
    _write_mcap(path, _Gen(100 + seed, 2000).records())
    f = same(path)
    assert f.info.rewritten > 100 and f.vehicles[1].counters["estimated"] > 0


def test_a_broken_mcap_is_analysed_up_to_the_break(tmp_path):
    path = tmp_path / "r.mcap"
    _write_mcap(path, _Gen(7, 1500).records())
    data = path.read_bytes()
    p, chunks = 8, []
    while data[p] != 0x0F:  # the records up to DATA_END
        if data[p] == 0x06:
            chunks.append(p)
        p += 9 + struct.unpack_from("<Q", data, p + 1)[0]
    at = chunks[len(chunks) // 2] + 200  # inside a chunk's compressed records
    for i, broken in enumerate([data[: len(data) * 2 // 3], data[:-30],
                                data[:at] + bytes([data[at] ^ 1]) + data[at + 1:]]):
        p = tmp_path / f"b{i}.mcap"
        p.write_bytes(broken)
        info, calls, _ = guard_pass(str(p))
        assert info.error is not None and calls[1].counters["estimated"] > 0
    for at in range(100, len(data), len(data) // 37):  # anywhere: read up to the damage, no traceback
        p.write_bytes(data[:at] + bytes([data[at] ^ 0x20]) + data[at + 1:])
        same(p)


def _edit_indexes(data: bytes, edit) -> bytes:
    """``data`` with each MESSAGE_INDEX record of the data section replaced by ``edit(k, record)``."""
    out, p, k = [data[:8]], 8, 0
    while True:
        n = 9 + struct.unpack_from("<Q", data, p + 1)[0]
        rec = data[p:p + n]
        if data[p] == 0x07:
            rec = edit(k, rec)
            k += 1
        out.append(rec)
        if data[p] == 0x0F:
            return b"".join(out) + data[p + n:]
        p += n


def _drop_pair(rec: bytes, i: int) -> bytes:
    """A MESSAGE_INDEX without its i-th (log time, offset) pair."""
    ch, rl = struct.unpack_from("<HI", rec, 9)
    pairs = rec[15:15 + rl]
    pairs = pairs[:16 * i] + pairs[16 * (i + 1):]
    body = struct.pack("<HI", ch, len(pairs)) + pairs
    return bytes([7]) + struct.pack("<Q", len(body)) + body


def test_mcap_message_indexes_are_only_a_hint(tmp_path):
    path = tmp_path / "r.mcap"
    _write_mcap(path, _Gen(11, 1500).records())
    data = path.read_bytes()
    ref = same(path)
    shift = lambda k, rec: rec[:23] + struct.pack("<Q", struct.unpack_from("<Q", rec, 23)[0] + 1) + rec[31:]
    for i, edit in enumerate([lambda k, rec: b"",  # none
                              lambda k, rec: shift(k, rec) if k % 5 == 2 else rec,  # an offset off by one
                              lambda k, rec: _drop_pair(rec, 0) if k % 3 == 1 else rec]):  # one not listed
        p = tmp_path / f"i{i}.mcap"
        p.write_bytes(_edit_indexes(data, edit))
        f = same(p)
        for name in FIELDS:  # the file's order, whatever the indexes say
            assert np.array_equal(getattr(f.vehicles[1].log, name), getattr(ref.vehicles[1].log, name),
                                  equal_nan=True), name


def test_a_bad_crc_anywhere_is_skipped_and_the_rest_read(tmp_path):
    """One flipped bit in frames of every length and start position: the same records and
    calls as the per-record reading; the damaged record skipped, the ones after it read."""
    recs = _Gen(3, 400).records()
    body = [struct.pack(">Q", (t & ~3) | ln) + raw for t, ln, raw in recs]
    whole = 0
    for k in range(60, 400, 23):
        raw = bytearray(body[k])
        raw[8 + 1 + int(k % 7)] ^= 0x04  # a header or payload byte after the marker
        path = tmp_path / f"bad{k}.tlog"
        path.write_bytes(b"".join(body[:k]) + bytes(raw) + b"".join(body[k + 1:]))
        f = same(path)
        assert f.info.error is None and f.info.records >= len(body) - 2, (k, f.info)
        # one whole record skipped (not when the bit made it another msgid, or a length)
        whole += f.info.records == len(body) - 1 and f.info.corrupt + len(f.info.other_dialect) == 1
    assert whole >= 10


# -- live recordings ------------------------------------------------------------------------


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    from mavguard.testing import fly_scenario, start_stack

    d = tmp_path_factory.mktemp("live")
    st = start_stack(scenario="paper-bias", speed=5.0, mode="compensate", work_dir=d, record=d / "g.mcap",
                     tlog=d / "g.tlog")
    try:
        fly_scenario(st)
    finally:
        st.stop()
    return d


@pytest.mark.slow
@pytest.mark.parametrize("which", ["g.mcap", "g.tlog"])
def test_live_recordings(live, which):
    """The daemon's own recordings of a compensated flight (rewrites, the guard's refreshes)."""
    f = same(live / which)
    v = f.vehicles[1]
    assert v.autopilot == "px4" and v.counters["estimated"] > 1000 and f.info.rewritten > 100
    assert np.count_nonzero(np.isnan(v.log.ev_t)) < 5  # refreshes and forwards timed on the vehicle clock
