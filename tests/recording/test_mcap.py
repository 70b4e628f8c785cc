"""MCAP: round trip, the mcap library's own reader, the decoder factory, and the documented errors."""

from __future__ import annotations

import io
import json
import random
import struct

import numpy as np
import pytest
from mcap.exceptions import EndOfFile, McapError
from mcap.reader import NonSeekingReader, make_reader
from pymavlink.dialects.v20 import ardupilotmega as dialect

from mavguard.protocol import split
from mavguard.recording import (
    FRAME_SCHEMA_ENCODING,
    FRAME_SCHEMA_NAME,
    MAVLINK_ENCODING,
    SCHEMAS,
    Direction,
    JsonDecoderFactory,
    MavlinkDecoderFactory,
    McapReadError,
    McapRecorder,
    Salvage,
    iter_mcap_frames,
    iter_mcap_messages,
    iter_mcap_records,
)

from .support import UNKNOWN_MSGID, pack, random_message, traffic

T0_NS = 1_700_000_000_000_000_000
DIRECTIONS = [d.value for d in Direction]


def _payloads(rng: random.Random) -> dict:
    """One valid payload per decoded topic (numpy where the guard would use numpy)."""
    v = lambda n: np.array([rng.uniform(-5, 5) for _ in range(n)])  # noqa: E731
    setpoint = {"position": v(3).tolist(), "velocity": None, "acceleration": v(3),
                "yaw": None, "yaw_rate": None, "type_mask": 0x0DF8, "frame": 1}
    return {
        "/guard/state": {"p": v(3), "v": v(3), "attitude": v(3), "telemetry_rate_hz": 50.0},
        "/guard/reference": setpoint,
        "/guard/forwarded": {**setpoint, "rewritten": True},
        "/guard/flag": {"flag": 1, "name": "under attack", "compensated": False, "compensating": True},
        "/guard/estimate": {"F_hat": v(3), "u_c": v(3), "F_hat_norm": np.float64(1.5)},
        "/guard/residuals": {"e_p": v(3), "x_tilde": v(6), "r": 0.2, "upper": v(6), "lower": v(6),
                             "sigma": None},
        "/guard/status": {"frames_gcs_to_vehicle": 10, "frames_vehicle_to_gcs": 200,
                          "telemetry_rate_hz": 49.5, "estimator_cost_us": 85.0, "fail_open_events": 0},
        "/guard/events": {"severity": 4, "kind": "alert", "text": "attack detected"},
        "/guard/echo": {"status": "mismatch", "reason": "", "evidence": True, "excess": 0.25, "field": "position",
                        "candidates": 3, "matched_t": None, "delay_s": None, "type_mask": 0x0DF8,
                        "position": v(3), "velocity": None, "acceleration": None},
        "/guard/garbage": {"direction": "gcs_to_vehicle", "reason": "no start marker", "length": 2,
                           "hex": "0102"},
    }


# the topics of the random flights: every channel but /guard/echo, which came later and is
# round-tripped on its own (``test_echo_channel_round_trip``): adding it to the draw would move
# every file's bytes, and the truncation tests cut these files at fixed fractions
_FLIGHT_TOPICS = sorted(t for t in SCHEMAS if t != "/guard/echo")


def _json(obj):
    """What a payload looks like after the JSON round trip."""
    return json.loads(json.dumps(obj, default=lambda o: o.tolist()))


def _flight(path, seed: int, n: int, **kw):
    """Record ``n`` frames over every direction plus decoded records; return what was written."""
    rng = random.Random(seed)
    frames, records = [], []
    t = T0_NS
    with McapRecorder(path, **kw) as rec:
        for i, (_, msg, raw) in enumerate(traffic(rng, n)):
            t += rng.randint(1, 3_000_000)
            direction = rng.choice(DIRECTIONS)
            seq = rec.frame(direction, raw, t)
            assert seq is not None
            frames.append((t, direction, raw, msg))
            if i % 7 == 0:
                topic = rng.choice(_FLIGHT_TOPICS)
                payload = _payloads(rng)[topic]
                rec.record(topic, payload, t + 1, vehicle_time_s=i * 0.02)
                records.append((topic, t + 1, {**_json(payload), "t_vehicle": i * 0.02}))
    return frames, records


# --- round trip ------------------------------------------------------------------


def test_round_trip_frames_and_records(tmp_path):
    path = tmp_path / "a.mcap"
    frames, records = _flight(path, 1, 3000, chunk_size=8 * 1024)
    got = list(iter_mcap_frames(path))
    assert got == [(t, d, raw) for t, d, raw, _ in frames]
    assert list(iter_mcap_records(path)) == records
    only = list(iter_mcap_records(path, topics=["/guard/state"]))
    assert only == [r for r in records if r[0] == "/guard/state"]
    assert list(iter_mcap_records(path, topics="/guard/state")) == only


def test_echo_channel_round_trip(tmp_path):
    path = tmp_path / "e.mcap"
    payload = _payloads(random.Random(5))["/guard/echo"]
    with McapRecorder(path) as rec:
        rec.record("/guard/echo", payload, T0_NS, vehicle_time_s=1.5)
    assert list(iter_mcap_records(path)) == [("/guard/echo", T0_NS, {**_json(payload), "t_vehicle": 1.5})]


def test_log_time_order_across_overlapping_chunks(tmp_path):
    """Out-of-order log times (a wall clock that steps back) come out sorted, ties in file order."""
    rng = random.Random(2)
    path = tmp_path / "a.mcap"
    written = []
    with McapRecorder(path, chunk_size=2048, max_pending=16) as rec:
        for i, (_, _, raw) in enumerate(traffic(rng, 2000)):
            t = T0_NS + rng.randint(0, 500) * 1_000_000  # many ties, no order
            rec.frame(Direction.VEHICLE_TO_GCS, raw, t)
            written.append((t, i, raw))
    expected = [(t, "vehicle_to_gcs", raw) for t, _, raw in sorted(written)]
    assert list(iter_mcap_frames(path)) == expected
    # the mcap library agrees on the order
    with open(path, "rb") as f:
        lib = [(m.log_time, m.data) for _, _, m in make_reader(f).iter_messages(log_time_order=True)]
    assert [t for t, _ in lib] == [t for t, _, _ in expected]


def test_nan_becomes_null_and_records_are_checked(tmp_path):
    path = tmp_path / "a.mcap"
    with McapRecorder(path) as rec:
        rec.record("/guard/state", {"p": np.array([1.0, np.nan, np.inf]), "v": [0.0, 0.0, 0.0],
                                    "attitude": None}, T0_NS)
        with pytest.raises(ValueError, match="unknown topic"):
            rec.record("/guard/nope", {}, T0_NS)
        with pytest.raises(ValueError, match=r"lacks required keys \['v'\]"):
            rec.record("/guard/state", {"p": [0, 0, 0]}, T0_NS)
        with pytest.raises(ValueError, match="unknown direction"):
            rec.frame("sideways", b"\xfd" + bytes(11), T0_NS)
        with pytest.raises(ValueError, match="not a MAVLink frame"):
            rec.frame("gcs_to_vehicle", b"hello world", T0_NS)
        with pytest.raises(ValueError, match="replaces"):
            rec.frame("gcs_to_vehicle", b"\xfd" + bytes(11), T0_NS, replaces=1)
    ((topic, t, payload),) = iter_mcap_records(path)
    assert payload == {"p": [1.0, None, None], "v": [0.0, 0.0, 0.0], "attitude": None}


def test_rewrite_links_the_forwarded_frame_to_the_original(tmp_path):
    rng = random.Random(3)
    sp = random_message(rng, dialect.MAVLink_set_position_target_local_ned_message)
    original = pack(sp, sysid=255, compid=190, seq=7)
    forwarded = pack(sp, sysid=255, compid=190, seq=7)[:-3] + b"\x00\x00\x00"  # stands in for a rewrite
    other = pack(random_message(rng, dialect.MAVLink_heartbeat_message), sysid=255, seq=8)
    path = tmp_path / "a.mcap"
    with McapRecorder(path) as rec:
        assert rec.frame("gcs_to_vehicle", other, T0_NS) == 1
        seq = rec.rewrite(split(original)[0], forwarded, T0_NS + 5)  # a protocol Frame works too
        assert seq == 2
        rec.garbage("gcs_to_vehicle", b"\x01\x02", T0_NS + 6, reason="no start marker")
        rec.event("attack detected", severity=2, kind="alert", t_ns=T0_NS + 7, vehicle_time_s=12.5)
        assert rec.counts["/mavlink/gcs_to_vehicle"] == 2
        assert rec.counts["/mavlink/forwarded_to_vehicle"] == 1
    msgs = [(c.topic, m.sequence, m.log_time, m.data) for c, m in iter_mcap_messages(path)]
    assert msgs[:3] == [
        ("/mavlink/gcs_to_vehicle", 1, T0_NS, other),
        ("/mavlink/gcs_to_vehicle", 2, T0_NS + 5, original),
        ("/mavlink/forwarded_to_vehicle", 2, T0_NS + 5, forwarded),
    ]
    records = list(iter_mcap_records(path))
    assert records == [
        ("/guard/garbage", T0_NS + 6, {"direction": "gcs_to_vehicle", "reason": "no start marker",
                                       "length": 2, "hex": "0102"}),
        ("/guard/events", T0_NS + 7, {"severity": 2, "kind": "alert", "text": "attack detected",
                                      "t_vehicle": 12.5}),
    ]


# --- the mcap library's view ---------------------------------------------------------


def test_mcap_library_reads_everything_with_the_documented_encodings(tmp_path):
    path = tmp_path / "a.mcap"
    frames, records = _flight(path, 4, 1500, chunk_size=4096)
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        messages = list(reader.iter_messages())
        summary = reader.get_summary()
    assert len(messages) == len(frames) + len(records)
    assert summary.statistics.message_count == len(frames) + len(records)
    assert summary.statistics.chunk_count > 5
    channels = {c.topic: c for c in summary.channels.values()}
    assert set(channels) == {d.topic for d in Direction} | set(SCHEMAS)
    for d in Direction:
        ch = channels[d.topic]
        schema = summary.schemas[ch.schema_id]
        assert ch.message_encoding == MAVLINK_ENCODING == "mavlink"
        assert (schema.name, schema.encoding, schema.data) == (FRAME_SCHEMA_NAME, FRAME_SCHEMA_ENCODING,
                                                               b"ardupilotmega")
        assert ch.metadata["direction"] == d.value
    for topic, expected in SCHEMAS.items():
        ch = channels[topic]
        schema = summary.schemas[ch.schema_id]
        assert ch.message_encoding == "json" and schema.encoding == "jsonschema"
        assert json.loads(schema.data) == expected and schema.name == expected["title"]
    for _, channel, message in messages:  # log_time == publish_time, integer ns
        assert message.publish_time == message.log_time and isinstance(message.log_time, int)


def test_decoder_factory_yields_the_pymavlink_messages_that_were_encoded(tmp_path):
    path = tmp_path / "a.mcap"
    frames, records = _flight(path, 5, 2000)
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[MavlinkDecoderFactory()])
        decoded = list(reader.iter_decoded_messages(topics=[d.topic for d in Direction]))
    assert len(decoded) == len(frames)
    kinds = set()
    for (t, direction, raw, msg), (schema, channel, message, got) in zip(frames, decoded):
        assert message.log_time == t and channel.topic == "/mavlink/" + direction
        assert bytes(got.get_msgbuf()) == raw
        if msg is None:  # the msgid no dialect knows
            assert got.get_type() == f"UNKNOWN_{UNKNOWN_MSGID}"
            kinds.add("unknown")
        else:
            assert got == msg, (got, msg)
            kinds.add((raw[0], bool(raw[0] == 0xFD and raw[2] & 1)))
    assert kinds == {"unknown", (0xFE, False), (0xFD, False), (0xFD, True)}


def test_decoder_factory_with_json_and_bad_frames(tmp_path):
    rng = random.Random(6)
    good = pack(random_message(rng, dialect.MAVLink_attitude_message), seq=1)
    bad_crc = good[:-1] + bytes([good[-1] ^ 1])
    path = tmp_path / "a.mcap"
    with McapRecorder(path) as rec:
        rec.frame("vehicle_to_gcs", good, T0_NS)
        rec.frame("vehicle_to_gcs", bad_crc, T0_NS + 1)
        rec.record("/guard/flag", {"flag": 0, "name": "safe", "compensated": False,
                                   "compensating": False}, T0_NS + 2)
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[MavlinkDecoderFactory(), JsonDecoderFactory()])
        out = [d for *_, d in reader.iter_decoded_messages()]
    assert out[0].get_type() == "ATTITUDE"
    assert out[1].get_type() == "BAD_DATA" and "CRC" in out[1].reason
    assert out[2] == {"flag": 0, "name": "safe", "compensated": False, "compensating": False}
    assert MavlinkDecoderFactory().decoder_for("json", None) is None
    assert MavlinkDecoderFactory(dialect="common").decoder_for("mavlink", None)(good).get_type() == "ATTITUDE"


# --- durability within one process ------------------------------------------------------


def test_flush_makes_a_readable_file_before_close(tmp_path):
    path = tmp_path / "a.mcap"
    rng = random.Random(7)
    items = [raw for _, _, raw in traffic(rng, 300)]
    rec = McapRecorder(path, flush_interval_s=3600)
    for i, raw in enumerate(items[:200]):
        rec.frame("vehicle_to_gcs", raw, T0_NS + i)
    rec.flush()
    salvage = Salvage(iter_mcap_frames(path))  # what a SIGKILL now would leave
    assert [raw for _, _, raw in salvage] == items[:200]
    assert "without a footer" in salvage.error.reason
    for i, raw in enumerate(items[200:]):
        rec.frame("vehicle_to_gcs", raw, T0_NS + 200 + i)
    rec.close()
    rec.close()
    assert rec.frame("vehicle_to_gcs", items[0], T0_NS) is None and rec.dropped == 1
    assert [raw for _, _, raw in iter_mcap_frames(path)] == items


def test_close_from_inside_the_writer_is_deferred(tmp_path):
    """A signal handler calling close() while a flush is writing: the file still completes."""
    rng = random.Random(8)
    items = [raw for _, _, raw in traffic(rng, 500)]

    class Interrupting(io.BytesIO):
        recorder = None

        def write(self, data):
            if self.recorder is not None and self.tell() > 2000:
                self.recorder.close()
                assert not self.recorder.closed  # deferred: the writer is busy
                self.recorder = None
            return super().write(data)

    f = Interrupting()
    rec = McapRecorder(f, chunk_size=1024, flush_interval_s=3600, max_pending=50)
    f.recorder = rec
    n = 0
    for i, raw in enumerate(items):
        if rec.frame("vehicle_to_gcs", raw, T0_NS + i) is not None:
            n += 1
    assert rec.closed and 0 < n < len(items) and rec.dropped == len(items) - n
    path = tmp_path / "a.mcap"
    path.write_bytes(f.getvalue())
    assert [raw for _, _, raw in iter_mcap_frames(path)] == items[:n]


def test_an_exception_inside_the_writer_leaves_the_complete_chunks(tmp_path, monkeypatch):
    path = tmp_path / "a.mcap"
    rng = random.Random(9)
    items = [raw for _, _, raw in traffic(rng, 400)]
    rec = McapRecorder(path, chunk_size=2048, flush_interval_s=3600, max_pending=64)
    add = rec._writer.add_message
    calls = []

    def failing(*args, **kw):
        calls.append(1)
        if len(calls) == 300:
            raise MemoryError("simulated")
        return add(*args, **kw)

    monkeypatch.setattr(rec._writer, "add_message", failing)
    with pytest.raises(MemoryError):
        for i, raw in enumerate(items):
            rec.frame("vehicle_to_gcs", raw, T0_NS + i)
    rec.close()
    salvage = Salvage(iter_mcap_frames(path))
    got = [raw for _, _, raw in salvage]
    assert 0 < len(got) < 300 and got == items[: len(got)]
    assert salvage.error is not None


# --- errors ----------------------------------------------------------------------


def _cut_points(size: int, rng: random.Random):
    return sorted({*range(0, 64), *(rng.randrange(size) for _ in range(150)), *range(size - 80, size)})


def test_truncated_files_yield_a_prefix_and_say_where(tmp_path):
    path = tmp_path / "a.mcap"
    frames, _ = _flight(path, 10, 600, chunk_size=4096)  # 20 chunks; each cut re-reads its prefix
    data = path.read_bytes()
    raws = [raw for _, _, raw, _ in frames]
    rng = random.Random(10)
    previous = 0
    for cut in _cut_points(len(data), rng):
        broken = tmp_path / "cut.mcap"
        broken.write_bytes(data[:cut])
        salvage = Salvage(iter_mcap_frames(broken))
        got = [raw for _, _, raw in salvage]
        assert got == raws[: len(got)], cut  # a prefix (log times increase)
        assert len(got) >= previous  # more file, never fewer frames
        previous = len(got)
        err = salvage.error
        assert isinstance(err, McapReadError) and 0 <= err.offset <= cut, (cut, err)
        assert err.records == len(got)
        if cut >= len(data) - 200:  # inside summary / footer: the data section is whole
            assert len(got) == len(raws)
    assert previous == len(raws)


def test_the_mcap_librarys_readers_on_a_truncated_file(tmp_path):
    """Documents the library: the non-seeking reader reads up to the cut, then raises
    EndOfFile (or, when the cut falls inside a chunk's fixed header, ``struct.error`` from
    ``ReadDataStream.read4``: which one depends on where the half of the file falls); the
    seeking reader (what make_reader gives for a file) needs the footer."""
    path = tmp_path / "a.mcap"
    frames, records = _flight(path, 11, 1200, chunk_size=4096)
    data = path.read_bytes()
    broken = tmp_path / "cut.mcap"
    broken.write_bytes(data[: len(data) // 2])
    ours = Salvage(iter_mcap_messages(broken))
    n_ours = sum(1 for _ in ours)
    n_lib = 0
    with open(broken, "rb") as f:
        with pytest.raises((EndOfFile, struct.error)):
            for _ in NonSeekingReader(f).iter_messages(log_time_order=False):
                n_lib += 1
    assert n_lib == n_ours > 0
    with open(broken, "rb") as f:
        with pytest.raises((McapError, ValueError)):
            list(make_reader(f).iter_messages())


def test_corrupt_chunk_is_reported_at_its_offset(tmp_path):
    path = tmp_path / "a.mcap"
    frames, _ = _flight(path, 12, 1500, chunk_size=4096, compression="none")
    data = bytearray(path.read_bytes())
    chunk_offsets = []
    with open(path, "rb") as f:
        for ci in make_reader(f).get_summary().chunk_indexes:
            chunk_offsets.append((ci.chunk_start_offset, ci.chunk_length))
    start, length = chunk_offsets[3]
    data[start + length // 2] ^= 0xFF  # inside the 4th chunk's records
    broken = tmp_path / "bad.mcap"
    broken.write_bytes(bytes(data))
    salvage = Salvage(iter_mcap_frames(broken))
    got = [raw for _, _, raw in salvage]
    assert got == [raw for _, _, raw, _ in frames][: len(got)] and len(got) > 0
    assert salvage.error.offset == start
    assert "CHUNK" in salvage.error.reason


@pytest.mark.parametrize("content", [b"", b"\x89MCA", b"not an mcap file at all", "random"])
def test_not_mcap_is_an_error_at_offset_zero(tmp_path, content):
    if content == "random":
        content = random.Random(13).randbytes(10_000)
    path = tmp_path / "x.mcap"
    path.write_bytes(content)
    for reader in (iter_mcap_frames, iter_mcap_records):
        with pytest.raises(McapReadError) as exc:
            list(reader(path))
        assert exc.value.offset == 0 and exc.value.records == 0
