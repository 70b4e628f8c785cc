"""tlog: round trip, interoperability with pymavlink, and the documented errors."""

from __future__ import annotations

import io
import os
import random
import struct

import pytest
from pymavlink.dialects.v20 import ardupilotmega as dialect

from mavguard.protocol import split
from mavguard.recording import (
    MAVPROXY_LINK_OUT,
    TLOG_TIME_MAX_US,
    Salvage,
    TlogError,
    TlogReader,
    TlogWriter,
    iter_tlog,
)

from .support import T0_US, pack, random_message, traffic


@pytest.fixture
def pymavlink_tlog(monkeypatch):
    """``mavutil.mavlink_connection`` on a file, without leaking pymavlink's global switches.

    pymavlink picks MAVLink 1 or 2 from the MAVLINK20 environment variable (which
    MAVProxy sets) or, failing that, from the first byte it reads, and then sets
    MAVLINK20 and replaces ``mavutil.mavlink`` itself.  All of it is restored after
    the test.
    """
    from pymavlink import mavutil

    monkeypatch.setattr(mavutil, "mavlink", mavutil.mavlink)
    monkeypatch.setattr(mavutil, "current_dialect", mavutil.current_dialect)
    monkeypatch.setenv("MAVLINK20", "1")  # recorded first, so teardown restores the original

    def read_all(path, mavlink20: bool = True):
        if mavlink20:
            monkeypatch.setenv("MAVLINK20", "1")
        else:
            monkeypatch.delenv("MAVLINK20", raising=False)
        conn = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
        out = []
        try:
            while True:
                msg = conn.recv_msg()
                if msg is None:
                    return out
                out.append(msg)
        finally:
            conn.close()

    return mavutil, read_all


def _records(seed: int, n: int, *, pymavlink_safe: bool = False):
    """``n`` records ``(t_us, frame)`` of random traffic.

    ``pymavlink_safe`` leaves out MAVLink 1 frames with fewer than 4 payload bytes
    (PARAM_REQUEST_LIST, LOG_ERASE, ...), which pymavlink's tlog reader misreads
    after a MAVLink 2 frame (see ``test_pymavlink_misreads_a_short_v1_frame_after_a_v2_frame``).
    """
    rng = random.Random(seed)
    items = traffic(rng, n)
    times = []
    t = T0_US
    for _ in items:
        t += rng.randint(0, 20_000)
        times.append(t)
    records = list(zip(times, [raw for _, _, raw in items]))
    if pymavlink_safe:
        records = [r for r in records if not _short_v1(r[1])]
    return records


def _short_v1(raw: bytes) -> bool:
    return raw[0] == 0xFE and raw[1] < 4


def _write(path, records, **kw):
    with TlogWriter(path, **kw) as w:
        for t, raw in records:
            assert w.write(raw, t)
    return path


def _offsets(records):
    out, pos = [], 0
    for _, raw in records:
        out.append(pos)
        pos += 8 + len(raw)
    return out, pos


# --- round trip ------------------------------------------------------------------


def test_round_trip_byte_for_byte(tmp_path):
    records = _records(1, 2000)
    path = _write(tmp_path / "a.tlog", records)
    assert list(iter_tlog(path)) == records
    expected = b"".join(struct.pack(">Q", t) + raw for t, raw in records)
    assert path.read_bytes() == expected  # the format, exactly


def test_reader_from_a_file_object_and_an_empty_file(tmp_path):
    records = _records(2, 50)
    path = _write(tmp_path / "a.tlog", records)
    with open(path, "rb") as f:
        assert list(iter_tlog(f)) == records
    empty = tmp_path / "empty.tlog"
    empty.write_bytes(b"")
    reader = TlogReader(empty)
    assert list(reader) == [] and reader.error is None


@pytest.mark.parametrize("mavlink20", [True, False], ids=["MAVLINK20", "MAVLink1-mode"])
def test_pymavlink_opens_what_we_write(tmp_path, pymavlink_tlog, mavlink20):
    _, read_all = pymavlink_tlog
    records = _records(3, 1500, pymavlink_safe=True)
    path = _write(tmp_path / "a.tlog", records)
    msgs = read_all(path, mavlink20)
    assert len(msgs) == len(records)
    for (t, raw), msg in zip(records, msgs):
        assert bytes(msg.get_msgbuf()) == raw
        assert msg._timestamp == t * 1.0e-6  # pymavlink's own conversion
        assert msg.get_type() != "BAD_DATA"


def test_pymavlink_misreads_a_short_v1_frame_after_a_v2_frame(tmp_path, pymavlink_tlog):
    """pymavlink's parser asks for 12 bytes after a MAVLink 2 frame; a MAVLink 1 frame of
    fewer (payload < 4 bytes) then swallows the next record's first timestamp bytes, and
    pymavlink garbles what follows (BAD_DATA; its mmap reader, which ``mavlink_connection``
    returns for a file, also keeps the stale bytes across its index scan).  The file is
    fine: our reader reads it all.  Pinned so that a pymavlink fix shows up here."""
    _, read_all = pymavlink_tlog
    hb = pack(dialect.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3), seq=1)
    req = pack(dialect.MAVLink_param_request_list_message(1, 1), version=1, seq=2)
    att = pack(dialect.MAVLink_attitude_message(1, 0.1, 0.2, 0.3, 0, 0, 0), seq=3)
    assert req[0] == 0xFE and len(req) == 10
    records = [(T0_US, hb), (T0_US + 10, req), (T0_US + 20, att), (T0_US + 30, hb)]
    path = _write(tmp_path / "a.tlog", records)
    assert list(iter_tlog(path)) == records
    types = [m.get_type() for m in read_all(path)]
    assert types != ["HEARTBEAT", "PARAM_REQUEST_LIST", "ATTITUDE", "HEARTBEAT"]
    assert "BAD_DATA" in types


def test_link_bits_follow_mavproxy(tmp_path, pymavlink_tlog):
    _, read_all = pymavlink_tlog
    rng = random.Random(4)
    msgs = [random_message(rng, dialect.MAVLink_attitude_message) for _ in range(8)]
    path = tmp_path / "a.tlog"
    with TlogWriter(path) as w:
        for i, m in enumerate(msgs):
            w.write(pack(m, seq=i), T0_US + 1000 * i + 3, link=i % 4)
    got = [m._link for m in read_all(path)]
    assert got == [i % 4 for i in range(8)]
    assert [t & 3 for t, _ in iter_tlog(path)] == got
    assert MAVPROXY_LINK_OUT == 3


def test_we_read_what_mavproxy_style_code_writes(tmp_path):
    """MAVProxy writes ``struct.pack('>Q', (usec & ~3) | link) + msg.get_msgbuf()``."""
    rng = random.Random(5)
    items = traffic(rng, 300, unknown=False)
    path = tmp_path / "mavproxy.tlog"
    expected = []
    with open(path, "wb") as f:
        for i, (_, msg, raw) in enumerate(items):
            usec = ((T0_US + 10_000 * i) & ~3) | (MAVPROXY_LINK_OUT if i % 3 == 0 else 0)
            f.write(bytearray(struct.pack(">Q", usec) + msg.get_msgbuf()))
            expected.append((usec, raw))
    assert list(iter_tlog(path)) == expected


def test_we_read_what_pymavlink_itself_logs(tmp_path, pymavlink_tlog):
    """pymavlink's ``mavfile.recv_msg`` writes a tlog of what it receives (``conn.logfile``)."""
    mavutil, _ = pymavlink_tlog
    records = _records(6, 400, pymavlink_safe=True)
    src = _write(tmp_path / "src.tlog", records)
    out = tmp_path / "pymavlink.tlog"
    conn = mavutil.mavlink_connection(str(src), dialect="ardupilotmega")
    with open(out, "wb") as log:
        conn.logfile = log
        while conn.recv_msg() is not None:
            pass
    conn.close()
    got = list(iter_tlog(out))
    assert [raw for _, raw in got] == [raw for _, raw in records]
    assert all(t & 3 == 0 for t, _ in got)  # pymavlink clears the link bits


# --- writer behaviour ------------------------------------------------------------


def test_writer_refuses_what_is_not_one_frame(tmp_path):
    rng = random.Random(7)
    good = pack(random_message(rng, dialect.MAVLink_heartbeat_message))
    bad_crc = good[:-1] + bytes([good[-1] ^ 0xFF])
    with TlogWriter(tmp_path / "a.tlog") as w:
        for raw in (b"", b"\x00" * 12, good[:-1], good + b"\x00", good + good, bad_crc):
            with pytest.raises(ValueError):
                w.write(raw, T0_US)
        for t in (-1, TLOG_TIME_MAX_US + 1):
            with pytest.raises(ValueError):
                w.write(good, t)
        with pytest.raises(ValueError):
            w.write(good, T0_US, link=4)
        assert w.write(split(good)[0], T0_US)  # a protocol Frame is taken as is
        assert w.write(good)  # default timestamp: now
    (first, rec1), (now, rec2) = iter_tlog(tmp_path / "a.tlog")
    assert rec1 == rec2 == good and first == T0_US
    assert abs(now / 1e6 - __import__("time").time()) < 60


def test_flush_policy_and_idempotent_close(tmp_path):
    path = tmp_path / "a.tlog"
    records = _records(8, 25)
    size = lambda k: sum(8 + len(raw) for _, raw in records[:k])  # noqa: E731
    w = TlogWriter(path, flush_records=10, flush_interval_s=3600)
    for t, raw in records[:15]:
        w.write(raw, t)
    assert os.path.getsize(path) == size(10)  # whole records only, every 10
    w.flush()
    assert os.path.getsize(path) == size(15)
    for t, raw in records[15:]:
        w.write(raw, t)
    w.close()
    w.close()
    assert os.path.getsize(path) == size(25)
    assert not w.write(records[0][1], records[0][0]) and w.dropped == 1
    assert list(iter_tlog(path)) == records


def test_flush_interval(tmp_path):
    path = tmp_path / "a.tlog"
    records = _records(9, 3)
    w = TlogWriter(path, flush_records=1000, flush_interval_s=0.0)
    w.write(records[0][1], records[0][0])
    assert os.path.getsize(path) == 8 + len(records[0][1])
    w.close()


def test_close_from_inside_write_is_deferred_to_a_record_boundary(tmp_path):
    """What a signal handler calling close() during write() gets: the record completes."""
    records = _records(10, 20)

    class Interrupting(io.BytesIO):
        writer = None

        def write(self, data):
            n = super().write(bytes(data)[:5])  # a short write, as os.write may do
            if self.writer is not None:
                self.writer.close()  # "the signal handler"
                self.writer = None
            return n

    f = Interrupting()
    w = TlogWriter(f, flush_records=7)
    f.writer = w
    for t, raw in records:
        w.write(raw, t)
    assert w.closed and w.dropped == len(records) - 7
    assert list(iter_tlog(io.BytesIO(f.getvalue()))) == records[:7]


# --- errors ----------------------------------------------------------------------


def test_truncation_anywhere_in_the_last_record(tmp_path):
    records = _records(11, 30)
    data = _write(tmp_path / "a.tlog", records).read_bytes()
    offsets, end = _offsets(records)
    last = offsets[-1]
    for cut in range(last, end):
        path = tmp_path / "cut.tlog"
        path.write_bytes(data[:cut])
        reader = TlogReader(path)
        got = list(reader)
        if cut == last:
            assert got == records[:-1] and reader.error is None
            continue
        assert got == records[:-1]
        assert isinstance(reader.error, TlogError)
        assert reader.error.offset == last == reader.offset
        assert "truncated" in reader.error.reason
        assert reader.error.records == len(records) - 1
        with pytest.raises(TlogError) as exc:
            list(iter_tlog(path))
        assert exc.value.offset == last


@pytest.mark.parametrize("what", ["timestamp", "marker", "crc", "length"])
def test_corruption_stops_at_the_broken_record(tmp_path, what):
    records = _records(12, 40)
    data = bytearray(_write(tmp_path / "a.tlog", records).read_bytes())
    offsets, _ = _offsets(records)
    k = 17
    at = offsets[k]
    if what == "timestamp":
        data[at] = 0xFF  # year ~ 580,000
    elif what == "marker":
        data[at + 8] = 0x55
    elif what == "crc":
        raw = records[k][1]
        crc_at = at + 8 + len(raw) - (13 + 2 if raw[0] == 0xFD and raw[2] & 1 else 2)
        data[crc_at] ^= 0x5A
    else:
        data[at + 9] ^= 0x01  # the frame's length byte
    path = tmp_path / "bad.tlog"
    path.write_bytes(bytes(data))
    salvage = Salvage(iter_tlog(path))
    got = list(salvage)
    assert got == records[:k]
    assert salvage.error.offset == at, salvage.error
    assert salvage.count == k


@pytest.mark.parametrize("seed", range(50))
def test_random_bytes_fail_at_offset_zero(tmp_path, seed):
    path = tmp_path / "random.tlog"
    path.write_bytes(random.Random(seed).randbytes(4096))
    reader = TlogReader(path)
    assert list(reader) == []
    assert reader.error.offset == 0 and reader.error.records == 0


def test_resync_skips_garbage_and_reports_every_gap(tmp_path):
    records = _records(13, 200)
    offsets, _ = _offsets(records)
    rng = random.Random(13)
    data = bytearray()
    expected_gaps = []
    for i, (t, raw) in enumerate(records):
        if i in (10, 11, 90, 150):
            junk = rng.randbytes(rng.randint(1, 300))
            expected_gaps.append((len(data), len(junk)))
            data += junk
        data += struct.pack(">Q", t) + raw
    data += rng.randbytes(5)  # and a torn tail
    path = tmp_path / "junk.tlog"
    path.write_bytes(bytes(data))

    strict = TlogReader(path)
    assert list(strict) == records[:10] and strict.error.offset == expected_gaps[0][0]

    reader = TlogReader(path, resync=True)
    assert list(reader) == records
    # 10 and 11 are adjacent junk runs with a record between them
    assert [(g.offset, g.length) for g in reader.gaps] == expected_gaps
    assert reader.error is not None and reader.error.offset == len(data) - 5


def test_resync_never_yields_garbage_frames(tmp_path):
    rng = random.Random(14)
    path = tmp_path / "noise.tlog"
    path.write_bytes(rng.randbytes(1 << 16))
    reader = TlogReader(path, resync=True)
    assert list(reader) == []
    assert reader.error.offset == 0
