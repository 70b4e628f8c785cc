"""The guard pass of a replay without the guard: a recording's engine calls, fast.

``run.replay`` feeds the entries of a file (``source.py``) through
``proxy.guard.Guard`` and the detect stage.  That is exact but costs ~20 us a
record, most of it on frames the guard then ignores.  ``extract`` produces the same
thing -- per vehicle the engine calls as a ``CallLog``, the counters and events of
the report, and the ``SourceInfo`` that ``source.py`` fills -- in a few vectorised
passes and one lean sequential pass:

1. index: the whole file in memory.  tlog: one tight loop over the records (8-byte
   timestamp, then a frame whose header gives its length).  MCAP (mavguard's own
   recordings): the records walked, chunks decompressed and CRC-checked, the raw
   frame channels kept in the order they were written.
2. validate, for all frames at once, what the readers check: start marker, incompat
   flags, length, and the CRC with CRC_EXTRA (a 65536-entry table: two bytes a step,
   one gather per step across every frame of a length).  A tlog ends where the
   reader would stop (the reason is the reader's own ``_check_record``).
3. decode the few messages the guard reads (HEARTBEAT, ATTITUDE, LOCAL_POSITION_NED,
   SET_POSITION_TARGET_LOCAL_NED) with numpy structured dtypes, MAVLink 2's truncated
   payloads padded; classify every setpoint as ``interpret_setpoint`` would.
4. the pass: plain Python over the entries the guard acts on, the same decisions as
   ``Guard.process`` / ``_from_gcs`` / ``_from_vehicle`` / ``_run_waiting`` /
   ``_dispatch_sample`` / ``_attach_attitude`` and ``DetectStage.sample`` /
   ``forwarded`` with the same float arithmetic (``VehicleClock``, the deadlines of
   ``attitude_wait``); an entry the guard ignores counts only as the time at which
   a waiting sample's deadline passes (``searchsorted`` over the entries' times).
5. the CallLog: samples, attitudes extrapolated as ``AttitudeSample.at`` does, and
   the reference table in the order ``CallLog.from_calls`` builds it (one row per
   Reference object the guard made, by first use).

What it does not model raises ``NotFast(reason)`` before the pass, and the caller
runs the exact guard pass instead: more than one vehicle (or none); samples whose
deadline falls behind an earlier entry's receive time too often (a quadratic scan);
an MCAP file that is truncated, corrupt or not as mavguard's recorder writes it (a
frame message that is not exactly one valid frame, a forwarded frame not right
after its original, a channel redefined); and, as a safeguard, a setpoint the
vectorised rules read otherwise than ``interpret_setpoint`` (asked once for each
kind of setpoint in the file).  Handled exactly: reboots, out-of-order samples,
other components of the vehicle, MAVLink 1 (mixed), signed frames (the replay has
no key: signatures are not checked, as in the guard pass), PX4 and ArduPilot rules,
unusable setpoints, mode changes, guard refreshes, setpoints before the vehicle or
its clock is known, a tlog cut or corrupt part-way (up to where the reader stops,
with its reason), foreign tlogs (MAVProxy's link bits).
"""

from __future__ import annotations

import os
import struct
import zlib
from collections import deque
from dataclasses import dataclass, field
from typing import Callable, Optional

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from ..estimation.calllog import RESTART, CallLog
from ..protocol.crc import _TABLE, CRC_EXTRA
from ..protocol.frames import Frame, split
from ..protocol.messages import SetPositionTargetLocalNed
from ..proxy.guard import SEVERITY, GuardOptions
from ..proxy.vehicle import (
    AUTOPILOT_ARDUPILOT,
    AUTOPILOT_INVALID,
    MAV_MODE_FLAG_SAFETY_ARMED,
    MAV_TYPE_GCS,
    autopilot_name,
    following_setpoints,
    interpret_setpoint,
    mode_name,
)
from .source import GUARD_IDENTITY, MCAP_MAGIC, SourceInfo, detect_format

__all__ = ["NotFast", "VehicleCalls", "Extraction", "extract"]


class NotFast(Exception):
    """The file holds something the fast path does not model: use the guard pass."""

    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason


@dataclass
class VehicleCalls:
    """One vehicle's engine calls and what the report says about it."""

    sysid: int
    autopilot: str
    log: CallLog
    counters: dict  # telemetry_samples, estimated, skipped, ... (VehicleReplay.counters)
    pauses: dict = field(default_factory=dict)  # reason -> count ("estimator_paused")
    ref_problems: dict = field(default_factory=dict)  # reason -> count ("reference_unusable")


@dataclass
class Extraction:
    """What a pass over the file (fast or through the guard) gives the engine and the report."""

    info: SourceInfo
    vehicles: dict  # sysid -> VehicleCalls
    events: list  # the guard's events, in order
    fast: bool = True  # made by ``extract`` (False: by the pass through the guard)


# entry kinds (source.py: GCS 0, VEHICLE 1, GUARD_SP 2)
_GCS, _VEHICLE, _GUARD_SP = 0, 1, 2
# what the pass acts on
_HB, _ATT, _LPN, _SP, _GSP = 0, 1, 2, 3, 4
_SETPOINT = 84
_PAD = 320  # zero bytes after the data: header and payload gathers never leave the buffer

# CRC_EXTRA by msgid (-1: unknown, the frame is checked by the protocol layer itself)
_EXTRA = np.full(1 << 16, -1, np.int16)
for _k, _x in CRC_EXTRA.items():
    _EXTRA[_k] = _x
_T8 = np.array(_TABLE, dtype=np.uint16)
# two CRC steps at once: with crc c and bytes b0, b1 the result depends on c ^ (b0 | b1 << 8) only
_x = np.arange(1 << 16, dtype=np.uint32)
_c1 = (_x >> 8) ^ _T8[_x & 0xFF]
_T16 = ((_c1 >> 8) ^ _T8[_c1 & 0xFF]).astype(np.uint16)
del _x, _c1

# payload layouts (messages.py, wire order)
_DT_HB = np.dtype([("custom_mode", "<u4"), ("type", "u1"), ("autopilot", "u1"), ("base_mode", "u1"),
                   ("system_status", "u1"), ("mavlink_version", "u1")])
_DT_STATE = np.dtype([("tb", "<u4"), ("a", "<f4", (3,)), ("b", "<f4", (3,))])  # ATTITUDE, LOCAL_POSITION_NED
_DT_SP = np.dtype([("tb", "<u4"), ("p", "<f4", (3,)), ("v", "<f4", (3,)), ("a", "<f4", (3,)), ("yaw", "<f4"),
                   ("yaw_rate", "<f4"), ("type_mask", "<u2"), ("target_system", "u1"),
                   ("target_component", "u1"), ("coordinate_frame", "u1")])


def extract(path: str, use_attitude: bool = True, progress: Optional[Callable[[int], None]] = None,
            options: Optional[GuardOptions] = None) -> Extraction:
    """The engine calls and report facts of ``path`` as the guard pass gives them; NotFast
    when the file needs the guard pass (see the module docstring)."""
    opts = options or GuardOptions()
    fmt = detect_format(path)
    info = SourceInfo(os.fspath(path), fmt, os.path.getsize(path))
    fr = _tlog(info) if fmt == "tlog" else _mcap(info)
    out = _Pass(fr, opts, use_attitude).run(info)
    if progress is not None:
        progress(info.size)
    return out


# -- frames -------------------------------------------------------------------------------

class _Frames:
    """Frames in one byte buffer, header fields as arrays, and the entries of the guard."""

    def __init__(self, buf, off: np.ndarray):
        self.buf = buf  # bytes-like, _PAD zero bytes past the data
        self.B = B = np.frombuffer(buf, np.uint8)
        self.off = off = off.astype(np.int64)
        mk = B[off]
        self.v2 = v2 = mk == 0xFD
        self.marker_ok = v2 | (mk == 0xFE)
        self.plen = B[off + 1].astype(np.int64)
        self.hl = np.where(v2, 10, 6)
        self.flags = np.where(v2, B[off + 2], 0)
        self.sysid = np.where(v2, B[off + 5], B[off + 3]).astype(np.int64)
        self.compid = np.where(v2, B[off + 6], B[off + 4]).astype(np.int64)
        self.seq = np.where(v2, B[off + 4], B[off + 2])
        m2 = B[off + 7].astype(np.int64) | B[off + 8].astype(np.int64) << 8
        self.msgid = np.where(v2, m2 | B[off + 9].astype(np.int64) << 16, B[off + 5])
        self.length = np.where(v2, 12 + self.plen + 13 * (self.flags & 1), 8 + self.plen)
        # entries (filled by the reader): kind, frame, receive time, replacement frame (-1: none)
        self.ekind = self.eframe = self.ewall = self.erepl = None

    def valid(self, sel: np.ndarray) -> np.ndarray:
        """For the frames ``sel``: exactly one frame by the protocol layer's rules (``split``)."""
        ok = self.marker_ok[sel] & ((self.flags[sel] & 0xFE) == 0)
        mid = self.msgid[sel]
        extra = np.where(mid < 1 << 16, _EXTRA[np.minimum(mid, (1 << 16) - 1)], -1)
        known = extra >= 0
        chk = np.flatnonzero(ok & known)
        ok[chk] = _crc_ok(self, sel[chk], extra[chk])
        for k in np.flatnonzero(ok & ~known).tolist():  # another dialect: split decides (overlap rule)
            o = int(self.off[sel[k]])
            items = split(bytes(self.buf[o:o + int(self.length[sel[k]])]))
            ok[k] = len(items) == 1 and type(items[0]) is Frame
        return ok

    def payload(self, sel: np.ndarray, dtype: np.dtype) -> np.ndarray:
        """The payloads of frames ``sel`` as a structured array (zero-padded / cut to size)."""
        size = dtype.itemsize
        if sel.size == 0:
            return np.zeros(0, dtype)
        M = _rows(self.B, self.off[sel] + self.hl[sel], size)
        M[np.arange(size) >= self.plen[sel][:, None]] = 0  # MAVLink 2 truncation: pad
        return M.view(dtype).reshape(-1)

    def payload_bytes(self, k: int) -> bytes:
        s = int(self.off[k] + self.hl[k])
        return bytes(self.buf[s:s + int(self.plen[k])])


def _rows(B: np.ndarray, start: np.ndarray, width: int) -> np.ndarray:
    """``B[s:s + width]`` for each s in ``start``, as the rows of a new array."""
    return sliding_window_view(B, width)[start]


def _crc_ok(fr: _Frames, idx: np.ndarray, extra: np.ndarray) -> np.ndarray:
    """CRC-16/MCRF4XX with CRC_EXTRA of frames ``idx``, checked against the frames' own.

    Frames of one covered length and start parity go together: each step reads one
    little-endian word of every frame (from the buffer's even or odd uint16 view) and
    does two CRC steps with one gather from the 65536-entry table."""
    B, buf = fr.B, fr.buf
    covered = fr.hl[idx] - 1 + fr.plen[idx]  # after the marker to the end of the payload
    first = fr.off[idx] + 1
    stop = first + covered
    want = B[stop].astype(np.uint16) | B[stop + 1].astype(np.uint16) << 8
    words = (np.frombuffer(buf, "<u2", len(buf) // 2), np.frombuffer(buf, "<u2", (len(buf) - 1) // 2, 1))
    ok = np.zeros(idx.size, bool)
    key = 2 * covered + (first & 1)
    order = np.argsort(key, kind="stable")
    keys, starts = np.unique(key[order], return_index=True)
    bounds = np.append(starts, order.size).tolist()
    for kk, a, b in zip(keys.tolist(), bounds[:-1], bounds[1:]):
        g = order[a:b]
        L = kk >> 1
        M = _rows(words[kk & 1], first[g] >> 1, L >> 1)  # the words from bytes first, first + 1 on
        crc = np.full(g.size, 0xFFFF, np.uint16)
        tmp = np.empty(g.size, np.uint16)
        for i in range(L >> 1):
            np.bitwise_xor(crc, M[:, i], out=tmp)
            np.take(_T16, tmp, out=crc)
        ex = extra[g].astype(np.uint16)
        if L & 1:  # the last covered byte and CRC_EXTRA make the last word
            crc = _T16[crc ^ (B[first[g] + L - 1] | ex << 8)]
        else:
            crc = (crc >> 8) ^ _T8[(crc ^ ex) & 0xFF]
        ok[g] = crc == want[g]
    return ok


# -- tlog ---------------------------------------------------------------------------------

#: recording.tlog.TLOG_TIME_MAX_US (not imported: the recording package loads the MCAP libraries)
_TLOG_TIME_MAX_US = 4_102_444_800 * 1_000_000


def _tlog(info: SourceInfo) -> _Frames:
    n = info.size
    buf = bytearray(n + _PAD)
    with open(info.path, "rb") as f:
        got = f.readinto(memoryview(buf)[:n])
    if got != n:
        raise NotFast("the file changed while it was read")
    # the records, as far as their lengths chain (the frames are checked below)
    starts = []
    app = starts.append
    p = 0
    lim = n - 11  # a record's length needs its first 11 bytes
    while p <= lim:
        m = buf[p + 8]
        if m == 0xFD:
            if buf[p + 10] & 1:  # signed: 13 more bytes
                q = p + 33 + buf[p + 9]
            else:
                q = p + 20 + buf[p + 9]
        elif m == 0xFE:
            q = p + 16 + buf[p + 9]
        else:
            break
        if q > n:
            break
        app(p)
        p = q
    S = np.array(starts, dtype=np.int64)
    fr = _Frames(buf, S + 8)
    B = fr.B
    ts = np.zeros(S.size, np.uint64)
    for k in range(8):
        ts = ts << np.uint64(8) | B[S + k].astype(np.uint64)
    good = (ts <= np.uint64(_TLOG_TIME_MAX_US)) & fr.valid(np.arange(S.size))
    bad = np.flatnonzero(~good)
    R = int(bad[0]) if bad.size else S.size
    stop = int(S[R]) if R < S.size else p
    if stop < n:  # where the reader stops, and why (in its own words)
        from ..recording.tlog import TLOG_TIME_MAX_US, _check_record

        t, _, reason = _check_record(bytes(buf[:n]), stop, n - stop, TLOG_TIME_MAX_US)
        if t is not None:
            raise NotFast(f"record at {stop}: the reader reads it, the index did not")
        info.error, info.error_offset = reason, stop
    fr.off, S, ts = fr.off[:R], S[:R], ts[:R]
    for name in ("v2", "plen", "hl", "flags", "sysid", "compid", "seq", "msgid", "length"):
        setattr(fr, name, getattr(fr, name)[:R])
    link = (ts & np.uint64(3)).astype(np.int64)
    wall = (ts & ~np.uint64(3)).astype(np.float64) * 1e-6  # clock.seconds(t_us & ~3)
    info.records = R
    if R:
        info.wall_start, info.wall_end = float(wall[0]), float(wall[-1])
        ls, first, cnt = np.unique(link, return_index=True, return_counts=True)
        info.links = {int(ls[i]): int(cnt[i]) for i in np.argsort(first)}
    # a link-1 setpoint (the GCS's original) with its forwarded form right after it on link 3
    sp = fr.msgid == _SETPOINT
    same = np.zeros(R, bool)
    if R > 1:
        a = np.arange(R - 1)
        same[:-1] = ((link[:-1] == 1) & sp[:-1] & (link[1:] == 3) & sp[1:]
                     & (B[fr.off[a]] == B[fr.off[a + 1]]) & (fr.seq[a] == fr.seq[a + 1])
                     & (fr.sysid[a] == fr.sysid[a + 1]) & (fr.compid[a] == fr.compid[a + 1]))
    consumed = np.zeros(R, bool)
    consumed[1:] = same[:-1]
    keep = ~consumed
    info.rewritten = int(same.sum())
    info.frames_v2 = int((fr.v2 & keep).sum())
    info.frames_v1 = int(keep.sum()) - info.frames_v2
    info.signed = int((fr.v2 & (fr.flags & 1 == 1) & keep).sum())
    guard_sp = sp & (link == 3) & (fr.sysid == GUARD_IDENTITY[0]) & (fr.compid == GUARD_IDENTITY[1])
    kind = np.where(sp, np.where(guard_sp, _GUARD_SP, _GCS), _VEHICLE)
    e = np.flatnonzero(keep)
    fr.ekind, fr.eframe, fr.ewall = kind[e], e, wall[e]
    fr.erepl = np.where(same[e], e + 1, -1)
    return fr


# -- MCAP ---------------------------------------------------------------------------------

_MAV_TOPICS = {"/mavlink/gcs_to_vehicle": 0, "/mavlink/vehicle_to_gcs": 1, "/mavlink/forwarded_to_vehicle": 2,
               "/mavlink/guard_to_vehicle": 3}
_Q = struct.Struct("<Q").unpack_from
_MSG = struct.Struct("<HIQ").unpack_from  # channel_id, sequence, log_time
_CHUNK = struct.Struct("<QQQII").unpack_from  # start, end, uncompressed size, crc, compression length


def _prefixed(d, q: int) -> tuple[str, int]:
    (n,) = struct.unpack_from("<I", d, q)
    return bytes(d[q + 4:q + 4 + n]).decode("utf-8"), q + 4 + n


def _mcap(info: SourceInfo) -> _Frames:
    """mavguard's MCAP: the raw frame channels in file order (``iter_mcap_messages(file_order=True)``)."""
    with open(info.path, "rb") as f:
        data = f.read()
    try:
        msgs = _McapWalk(data).run()
    except NotFast:
        raise
    except Exception as exc:  # noqa: BLE001 - corrupt (struct, zstd, lz4, utf-8...): the guard pass says how
        raise NotFast(f"MCAP: {type(exc).__name__}") from None
    return _mcap_frames(info, *msgs)


def _gather(D: np.ndarray, at: np.ndarray, dtype: str) -> np.ndarray:
    """The little-endian integers of type ``dtype`` at byte positions ``at`` of ``D``."""
    return _rows(D, at, np.dtype(dtype).itemsize).view(dtype).reshape(-1).astype(np.int64)


class _McapWalk:
    """The records of the file in order, as ``mcap_io._walk`` reads them, and the messages on
    the raw frame channels, chunk by chunk: (topic kind, sequence, log time, frames as rows,
    row offsets, lengths).

    A chunk's message indexes (the records after it) say where its messages are; they are
    used when the chunk's records are exactly those messages plus, in the gaps, records
    without messages (checked), else the chunk is walked record by record."""

    ROW = 300  # bytes kept of a message: more than any frame (a longer one is not one frame)

    def __init__(self, data: bytes):
        self.data = data
        self.kinds: dict[int, int] = {}  # channel id -> topic kind (4: other /mavlink/ topic, -1: no frames)
        self.topics: dict[int, str] = {}
        self.defined: dict[int, int] = {}  # channel id -> where in the chunk being read it was defined
        self.out: list = []

    def run(self) -> tuple:
        data = self.data
        n = len(data)
        if data[:8] != MCAP_MAGIC:
            raise NotFast("not an MCAP file")
        chunk, index = None, []  # a chunk's records, waiting for the message indexes after it
        p = 8
        while True:
            if p + 9 > n:
                raise NotFast("MCAP: the file ends without a footer")
            op = data[p]
            (ln,) = _Q(data, p + 1)
            end = p + 9 + ln
            if ln > n or end > n:
                raise NotFast("MCAP: a truncated record")
            if op == 0x07:  # MESSAGE_INDEX: the reader reads its pairs; they must fit the record
                if ln < 6 or 6 + 16 * -(-struct.unpack_from("<I", data, p + 11)[0] // 16) > ln:
                    raise NotFast("MCAP: a message index larger than its record")
                if chunk is not None:
                    index.append(p)
                p = end
                continue
            if chunk is not None:
                self.chunk(chunk, index)
                chunk, index = None, []
            if op == 0x06:  # CHUNK
                chunk = self.decompress(p, ln, end)
            elif op in (0x04, 0x05):  # a channel or a message outside chunks
                self.defined = {}
                self.take(data, self.walk(data, p, end))
            elif op == 0x0F:  # DATA_END: the data section's CRC (0: none), then the summary
                if ln < 4:
                    raise NotFast("MCAP: a short data end record")
                (dcrc,) = struct.unpack_from("<I", data, p + 9)
                if dcrc != 0 and zlib.crc32(data[:p]) != dcrc:
                    raise NotFast("MCAP: the data section fails its CRC")
                _summary(data, end, self.topics)
                break
            elif op == 0x02:
                raise NotFast("MCAP: a footer without a data end")
            else:
                _other(data, p, op, ln)
            p = end
        return tuple(list(x) for x in zip(*self.out)) if self.out else ([],) * 6

    def decompress(self, p: int, ln: int, end: int) -> bytes:
        """A CHUNK record's records, as ``stream_reader.get_chunk_data_stream`` gives them."""
        data = self.data
        if ln < 40:
            raise NotFast("MCAP: a short chunk record")
        _, _, usize, crc, clen = _CHUNK(data, p + 9)
        comp = data[p + 41:p + 41 + clen].decode("utf-8", "replace")
        (dlen,) = _Q(data, p + 41 + clen)
        s = p + 49 + clen
        if s + dlen > end:
            raise NotFast("MCAP: a chunk larger than its record")
        raw = data[s:s + dlen]
        if comp == "zstd":
            import zstandard

            d = zstandard.decompress(raw, usize)
        elif comp == "lz4":
            import lz4.frame

            d = lz4.frame.decompress(raw)
        elif comp == "":
            d = raw
        else:
            raise NotFast(f"MCAP: compression {comp!r}")
        if crc != 0 and zlib.crc32(d) != crc:
            raise NotFast("MCAP: a chunk fails its CRC")
        return d

    def walk(self, d, q: int, end: int, messages: bool = True):
        """The records in ``d[q:end]`` one by one (channels registered, read as breakup_chunk
        reads them); the raw frame messages as arrays (kind, seq, log time, position, length),
        or None when there is a message and ``messages`` is False."""
        kinds, topics = self.kinds, self.topics
        K, SEQ, LT, Q, LN = [], [], [], [], []
        while q < end:
            if q + 9 > end:
                raise NotFast("MCAP: a record runs past its chunk")
            op = d[q]
            (ln,) = _Q(d, q + 1)
            nxt = q + 9 + ln
            if nxt > end:
                raise NotFast("MCAP: a record runs past its chunk")
            if op == 0x05:  # MESSAGE
                if not messages:
                    return None
                if ln < 22:
                    raise NotFast("MCAP: a short message record")
                ch, seq, lt = _MSG(d, q + 9)
                k = kinds.get(ch)
                if k is None:
                    raise NotFast(f"MCAP: a message on unknown channel {ch}")
                if k >= 0:
                    K.append(k)
                    SEQ.append(seq)
                    LT.append(lt)
                    Q.append(q)
                    LN.append(ln)
            elif op == 0x04:  # CHANNEL (read by its fields, not its length)
                (cid,) = struct.unpack_from("<H", d, q + 9)
                topic, r = _prefixed(d, q + 13)
                _, r = _prefixed(d, r)
                (mlen,) = struct.unpack_from("<I", d, r)
                if r + 4 + mlen != nxt:
                    raise NotFast("MCAP: a channel record of unexpected length")
                if topics.setdefault(cid, topic) != topic:  # the reader names messages by the last definition
                    raise NotFast(f"MCAP: channel {cid} redefined")
                if cid not in kinds:
                    kinds[cid] = _MAV_TOPICS.get(topic, 4 if topic.startswith("/mavlink/") else -1)
                    self.defined[cid] = q
            elif op == 0x03 and d is not self.data:  # SCHEMA in a chunk: its fields must fill it
                _, r = _prefixed(d, q + 11)
                _, r = _prefixed(d, r)
                (dl,) = struct.unpack_from("<I", d, r)
                if r + 4 + dl != nxt:
                    raise NotFast("MCAP: a schema record of unexpected length")
            q = nxt
        return [np.array(x, dtype=np.int64) for x in (K, SEQ, LT, Q, LN)]

    def chunk(self, d: bytes, index: list) -> None:
        self.defined = {}
        got = self.indexed(d, index) if index else None
        if got is None:  # walk it record by record
            got = self.walk(d, 0, len(d))
        self.take(d, got)

    def indexed(self, d: bytes, index: list):
        """The chunk's messages where its message indexes say they are, or None if its records
        are not exactly those messages and, in the gaps between them, records without messages."""
        data, n = self.data, len(d)
        offs, chans = [], []
        for p in index:
            ch, rl = struct.unpack_from("<HI", data, p + 9)
            if rl % 16:
                return None
            offs.append(np.frombuffer(data, "<u8", rl // 8, p + 15)[1::2])
            chans.append(np.full(rl // 16, ch, np.int64))
        off = np.concatenate(offs)
        if off.size == 0 or int(off.max()) + 31 > n:
            return None
        off = off.astype(np.int64)
        order = np.argsort(off, kind="stable")
        off, ch = off[order], np.concatenate(chans)[order]
        D = np.frombuffer(d, np.uint8)
        ln = _gather(D, off + 1, "<u8")
        nxt = off + 9 + ln
        if (np.any(D[off] != 0x05) or np.any(ln < 22) or nxt[-1] > n or np.any(nxt[:-1] > off[1:])
                or np.any(_gather(D, off + 9, "<u2") != ch)):
            return None
        starts = np.concatenate([[0], nxt])
        stops = np.concatenate([off, [n]])
        gap = stops > starts
        for a, b in zip(starts[gap].tolist(), stops[gap].tolist()):
            if self.walk(d, a, b, messages=False) is None:  # a message the indexes do not list
                return None
        kind = np.full(off.size, -1, np.int64)
        for c in np.unique(ch).tolist():
            k = self.kinds.get(c)
            sel = ch == c
            if k is None or off[sel][0] < self.defined.get(c, -1):
                return None  # a message on a channel not defined yet: the walk says so
            kind[sel] = k
        m = kind >= 0
        o = off[m]
        return [kind[m], _gather(D, o + 11, "<u4"), _gather(D, o + 15, "<u8"), o, ln[m]]

    def take(self, d: bytes, got) -> None:
        """The frames of messages ``got`` into fixed-width rows (a message's data from q + 31)."""
        K, SEQ, LT, Q, LN = got
        if K.size == 0:
            return
        L = LN - 22
        w = int(min(L.max(), self.ROW))
        D = np.frombuffer(d, np.uint8)
        rows = D[np.minimum((Q + 31)[:, None] + np.arange(w), D.size - 1)]  # bytes past a message: never read
        self.out.append((K, SEQ, LT, rows.reshape(-1), np.arange(K.size) * w, L))


def _mcap_frames(info: SourceInfo, K: list, SEQ: list, LT: list, rows: list, roff: list,
                 lens: list) -> _Frames:
    """The frame messages as ``source._mcap`` turns them into entries."""
    from .source import _mcap_metadata

    info.metadata = _mcap_metadata(info.path)
    none = [np.zeros(0, np.int64)]
    base = np.cumsum([0] + [r.size for r in rows])
    fr = _Frames(np.concatenate(rows + [np.zeros(_PAD, np.uint8)]).tobytes(),
                 np.concatenate([o + b for o, b in zip(roff, base.tolist())] or none))
    K, SEQ, LT, lens = (np.concatenate(x or none) for x in (K, SEQ, LT, lens))
    wall = (LT // 1000).astype(np.float64) * 1e-6  # clock.seconds(log_time // 1000)
    R = K.size
    info.records = R
    if R:
        info.wall_start, info.wall_end = float(wall[0]), float(wall[-1])
    # source._msgid on the raw bytes
    rawid = np.where((fr.v2 & (lens >= 10)) | (~fr.v2 & fr.marker_ok & (lens >= 6)), fr.msgid, -1)
    sp = rawid == _SETPOINT
    guard_sp = (K == 3) & sp
    fwd = np.flatnonzero(K == 2)
    check = np.flatnonzero((K == 0) | (K == 1) | guard_sp | (K == 2))
    ok = fr.valid(check) & (fr.length[check] == lens[check])
    if not ok.all():
        raise NotFast("MCAP: a frame message that is not exactly one valid frame")
    gcs = np.flatnonzero(K == 0)
    if gcs.size > 1 and np.any(np.diff(SEQ[gcs]) <= 0):
        raise NotFast("MCAP: GCS frame sequences not increasing")
    # each forwarded frame right after the GCS setpoint it replaced (McapRecorder.rewrite)
    if fwd.size and (fwd[0] == 0 or np.any((K[fwd - 1] != 0) | ~sp[fwd - 1] | (SEQ[fwd - 1] != SEQ[fwd]))):
        raise NotFast("MCAP: a forwarded frame not right after its original")
    info.rewritten = int(fwd.size)
    fv = (K == 0) | (K == 1)
    info.frames_v2 = int((fr.v2 & fv).sum())
    info.frames_v1 = int(fv.sum()) - info.frames_v2
    info.signed = int((fr.v2 & (fr.flags & 1 == 1) & fv).sum())
    e = np.flatnonzero(fv | guard_sp)
    fr.ekind = np.where(K[e] == 0, _GCS, np.where(K[e] == 1, _VEHICLE, _GUARD_SP))
    fr.eframe, fr.ewall = e, wall[e]
    repl = np.full(R, -1, np.int64)
    repl[fwd - 1] = fwd
    fr.erepl = repl[e]
    return fr


def _other(data: bytes, p: int, op: int, ln: int) -> None:
    """Any other record of the data section (header, metadata, attachment...): the mcap
    library must read it within its length, as ``_walk``'s reader does."""
    import io

    from mcap import records as r
    from mcap.data_stream import ReadDataStream

    read = {0x01: r.Header.read, 0x03: r.Schema.read, 0x08: r.ChunkIndex.read, 0x09: r.Attachment.read,
            0x0A: r.AttachmentIndex.read, 0x0B: r.Statistics.read, 0x0C: r.Metadata.read,
            0x0D: r.MetadataIndex.read, 0x0E: r.SummaryOffset.read}.get(op)
    if read is None:
        return  # an unknown record: skipped by its length
    bio = io.BytesIO(data)
    bio.seek(p + 9)
    stream = ReadDataStream(bio)
    try:
        read(stream)
    except Exception as exc:  # noqa: BLE001 - whatever the reader trips on, the guard pass reports it
        raise NotFast(f"MCAP: record 0x{op:02x}: {type(exc).__name__}") from None
    if stream.count > ln:
        raise NotFast(f"MCAP: record 0x{op:02x} larger than its length")


def _summary(data: bytes, at: int, topics: dict) -> None:
    """The records after the data section, read by the mcap library as ``_walk`` does: no
    messages, no channel named otherwise than in the data section, a footer and the magic."""
    import io

    from mcap.records import Channel, Chunk, Message
    from mcap.stream_reader import StreamReader

    try:
        for rec in StreamReader(io.BytesIO(data[at:]), skip_magic=True, emit_chunks=True,
                                record_size_limit=len(data)).records:
            if isinstance(rec, (Chunk, Message)):
                raise NotFast("MCAP: messages after the data section")
            if isinstance(rec, Channel) and topics.get(rec.id, rec.topic) != rec.topic:
                raise NotFast(f"MCAP: channel {rec.id} redefined")
    except NotFast:
        raise
    except Exception as exc:  # noqa: BLE001 - whatever the reader trips on, the guard pass reports it
        raise NotFast(f"MCAP summary: {type(exc).__name__}") from None


# -- the pass -----------------------------------------------------------------------------

class _Pass:
    """Decode what the guard reads, then one sequential pass over the entries it acts on."""

    def __init__(self, fr: _Frames, opts: GuardOptions, use_attitude: bool):
        self.fr, self.opts, self.use_attitude = fr, opts, use_attitude

    def _select(self):
        fr = self.fr
        ek, ef = fr.ekind, fr.eframe
        mid = fr.msgid[ef]
        veh = ek == _VEHICLE
        hb_e = np.flatnonzero(veh & (mid == 0))
        hb = fr.payload(ef[hb_e], _DT_HB)
        real = (hb["autopilot"] != AUTOPILOT_INVALID) & (hb["type"] != MAV_TYPE_GCS)  # not a GCS, a guard...
        hb_e, hb = hb_e[real], hb[real]
        att_e = np.flatnonzero(veh & (mid == 30))
        lpn_e = np.flatnonzero(veh & (mid == 32))
        sysids = np.unique(fr.sysid[ef[np.concatenate([hb_e, att_e, lpn_e])]])
        if sysids.size != 1:
            raise NotFast(f"{sysids.size} vehicles")
        self.sysid = S = int(sysids[0])
        sp_e = np.flatnonzero(((ek == _GCS) & (mid == _SETPOINT)) | (ek == _GUARD_SP))
        repl = fr.erepl[sp_e]
        has = repl >= 0
        # setpoint rows: the setpoint entries, then the forwarded forms of the rewritten ones
        rows = np.concatenate([ef[sp_e], repl[has]])
        rrow = np.where(has, sp_e.size + np.cumsum(has) - 1, -1)
        sp = fr.payload(rows, _DT_SP)
        ts = sp["target_system"][:sp_e.size]
        to_it = (ts == S) | (ts == 0)  # Guard.target: the vehicle, or broadcast with one vehicle
        sp_e, rrow = sp_e[to_it], rrow[to_it]
        sp_row = np.flatnonzero(to_it)
        self.sp_frames = rows
        self._setpoints(sp)
        # the entries the pass acts on, in entry order
        kinds = [(hb_e, _HB, np.arange(hb_e.size)), (att_e, _ATT, np.arange(att_e.size)),
                 (lpn_e, _LPN, np.arange(lpn_e.size)),
                 (sp_e, np.where(ek[sp_e] == _GUARD_SP, _GSP, _SP), sp_row)]
        pos = np.concatenate([k[0] for k in kinds])
        kind = np.concatenate([np.broadcast_to(k[1], k[0].shape) for k in kinds])
        row = np.concatenate([k[2] for k in kinds])
        rep = np.concatenate([np.full(hb_e.size + att_e.size + lpn_e.size, -1, np.int64), rrow])
        o = np.argsort(pos, kind="stable")
        self.I = tuple(x.tolist() for x in (kind[o], row[o], pos[o], fr.ewall[pos[o]], rep[o]))
        self.hb = hb
        self.hb_compid = fr.compid[ef[hb_e]].tolist()
        # ATTITUDE and LOCAL_POSITION_NED
        att = fr.payload(ef[att_e], _DT_STATE)
        self.att_t = att["tb"].astype(np.float64) / 1000.0  # time_boot_ms / 1000.0
        self.att_ang = att["a"].astype(np.float64)
        self.att_rate = att["b"].astype(np.float64)
        self.att_compid = fr.compid[ef[att_e]].tolist()
        lpn = fr.payload(ef[lpn_e], _DT_STATE)
        self.lpn_t = lpn["tb"].astype(np.float64) / 1000.0
        self.lpn_p = lpn["a"].astype(np.float64)
        self.lpn_v = lpn["b"].astype(np.float64)
        self.lpn_compid = fr.compid[ef[lpn_e]].tolist()
        self._deadlines(lpn_e)

    def _setpoints(self, sp: np.ndarray) -> None:
        """``interpret_setpoint`` for every setpoint row, by PX4's rules (also those of an unknown
        autopilot) and ArduPilot's, checked against it once for each kind of setpoint."""
        m = sp["type_mask"].astype(np.int64)
        local = sp["coordinate_frame"] == 1
        gp, gv, ga = m & 0x007, m & 0x038, m & 0x1C0
        hp, hv, ha = gp == 0, gv == 0, ga == 0
        force = (m & 0x200) != 0
        fp, fv, fa = (np.isfinite(sp[k]).all(axis=1) for k in ("p", "v", "a"))
        finite = (~hp | fp) & (~hv | fv) & (~ha | fa)
        usable = local & ~(ha & force) & finite
        px4 = usable & ((gp == 0) | (gp == 0x007)) & ((gv == 0) | (gv == 0x038)) & ((ga == 0) | (ga == 0x1C0))
        px4 &= hp | hv | ha
        ardu = usable & (hp | hv | ha) & ~(hp & ~hv & ha)  # GUIDED's combinations
        self.sp_ok = (px4.tolist(), ardu.tolist())
        nan3 = np.full(3, np.nan)
        self.sp_pva = [np.where(h[:, None], sp[k].astype(np.float64), nan3)
                       for h, k in ((hp, "p"), (hv, "v"), (ha, "a"))]
        yaw = sp["yaw"].astype(np.float64)
        self.sp_yaw = np.where(((m & 0x400) != 0) | ~np.isfinite(yaw), np.nan, yaw)
        # what the outcome depends on: frame, type_mask, which groups and the yaw are finite
        self.sp_kind = (sp["coordinate_frame"].astype(np.int64) | m << 8 | fp << 24 | fv << 25 | fa << 26
                        | np.isfinite(yaw) << 27).tolist()
        self._why: dict = {}
        _, first = np.unique(self.sp_kind, return_index=True)
        for row in first.tolist():
            msg = self._message(row)
            for autopilot, ok in ((None, px4), (AUTOPILOT_ARDUPILOT, ardu)):
                ref, why = interpret_setpoint(msg, autopilot)
                if (ref is not None) != ok[row]:
                    raise NotFast(f"setpoint {row}: classified otherwise than by interpret_setpoint")
                if ref is None:
                    self._why[self.sp_kind[row], autopilot == AUTOPILOT_ARDUPILOT] = why
                    continue
                mine = [x[row] for x in self.sp_pva] + [self.sp_yaw[row]]
                theirs = [nan3 if x is None else x for x in (ref.position, ref.velocity, ref.acceleration)]
                if not all(np.array_equal(a, b, equal_nan=True) for a, b in
                           zip(mine, theirs + [np.nan if ref.yaw is None else ref.yaw])):
                    raise NotFast(f"setpoint {row}: decoded otherwise than by interpret_setpoint")

    def _message(self, row: int) -> SetPositionTargetLocalNed:
        return SetPositionTargetLocalNed.from_payload(self.fr.payload_bytes(int(self.sp_frames[row])))

    def why(self, row: int, autopilot) -> str:
        """Why setpoint ``row`` is unusable, in ``interpret_setpoint``'s words (found by _setpoints)."""
        return self._why[self.sp_kind[row], autopilot == AUTOPILOT_ARDUPILOT]

    def _deadlines(self, lpn_e: np.ndarray) -> None:
        """Per sample: the first later entry received at or after its ATTITUDE deadline (len: none)."""
        wall = self.fr.ewall
        D = wall[lpn_e] + self.opts.attitude_wait
        P = np.maximum.accumulate(wall) if wall.size else wall
        dpos = np.searchsorted(P, D, side="left")
        back = np.flatnonzero(P[lpn_e] >= D)  # an earlier entry already past this deadline
        if back.size > 1000:
            raise NotFast("receive times go back too often")
        for k in back.tolist():
            later = np.flatnonzero(wall[lpn_e[k] + 1:] >= D[k])
            dpos[k] = lpn_e[k] + 1 + later[0] if later.size else wall.size
        self.lpn_D = D.tolist()
        self.lpn_dpos = dpos.tolist()

    # -- the sequential pass ------------------------------------------------------------------
    def run(self, info: SourceInfo) -> Extraction:
        self._select()
        S = self.sysid
        use_att = self.use_attitude
        ref_timeout = self.opts.ref_timeout
        kinds, rows, poss, walls, reps = self.I
        att_t = self.att_t.tolist()
        lpn_t = self.lpn_t.tolist()
        lpn_D, lpn_dpos = self.lpn_D, self.lpn_dpos
        att_compid, lpn_compid, hb_compid = self.att_compid, self.lpn_compid, self.hb_compid
        hb = self.hb
        ok_px4, ok_ardu = self.sp_ok
        events: list = []
        # outputs: per step the sample, the last two ATTITUDE rows (-1: none; the nearer is
        # chosen in _log) and the reference object; per other call the time sent, the
        # reference object (RESTART) and the step it precedes
        st_lpn, st_att, st_prev, st_ref = [], [], [], []
        ev_t, ev_id, ev_before = [], [], []
        ref_rec: list = []  # reference object id -> setpoint row it was made from
        nan = float("nan")

        def event(kind, text, severity, t_vehicle, statustext=False, **fields):
            events.append({"event": kind, "severity": SEVERITY[severity], "text": text, "sysid": S,
                           "t_vehicle": t_vehicle, "statustext": statustext, **fields})

        def detect(reason, active, pause_reason, stepped, t_vehicle):
            """DetectStage.sample when it pauses (reason) or (re)starts: (active, pause_reason, stepped)."""
            if reason is not None:
                if active or pause_reason != reason:
                    if active:
                        event("estimator_paused", f"estimator paused: {reason}", "info", t_vehicle,
                              reason=reason)
                    return False, reason, stepped
                return active, pause_reason, stepped
            if not active:
                if stepped:  # the engine stepped since it last (re)started
                    ev_t.append(nan)
                    ev_id.append(RESTART)
                    ev_before.append(len(st_lpn))
                event("estimator_running", "estimator running (monitor)", "info", t_vehicle)
            return True, None, stepped

        def dispatch():
            """DetectStage.sample for the waiting sample: pause with a reason, or step."""
            nonlocal active, pause_reason, stepped
            reason = (idle_reason if not following else
                      (ref_problem or "no setpoint from the GCS yet") if w_ref < 0 else
                      "setpoints stopped" if w_ref_t is None or w_t - w_ref_t > ref_timeout else None)
            active, pause_reason, stepped = detect(reason, active, pause_reason, stepped, ck_t)
            if reason is None:
                st_lpn.append(w_row)
                st_att.append(att)
                st_prev.append(prev)
                st_ref.append(w_ref)
                stepped = True

        # the vehicle (VehicleState) and its detect-stage state
        exists = False
        compid = autopilot = mav_type = base_mode = custom_mode = None
        following, idle_reason = True, None
        ck_t = ck_wall = None  # VehicleClock
        speed = 1.0
        hist: deque = deque()
        ref, ref_t, ref_problem = -1, None, None
        att = prev = -1
        last = None
        active, pause_reason, stepped = False, "no telemetry yet", False
        n_samples = out_of_order = reboots = setpoints = unusable = 0
        # the sample waiting for its ATTITUDE: lpn row, t, ref, ref_t, deadline entry, deadline;
        # ready: Guard's check after the last entry found it ready (dispatched before the next
        # entry is handled: nothing it reads changes in between)
        w_row = w_ref = w_dpos = -1
        w_t = w_ref_t = w_D = None
        ready = False

        for kind, row, pos, wall, rep in zip(kinds, rows, poss, walls, reps):
            if w_row >= 0 and (ready or w_dpos <= pos):
                # Guard._dispatch_sample (deadline passed, or ready after the last entry) + DetectStage.sample
                if (following and w_ref >= 0 and w_ref_t is not None and not w_t - w_ref_t > ref_timeout
                        and active):
                    st_lpn.append(w_row)
                    st_att.append(att)
                    st_prev.append(prev)
                    st_ref.append(w_ref)
                else:
                    dispatch()
                w_row = -1
                ready = False
            if kind == _ATT:
                exists = True
                if compid is not None and att_compid[row] != compid:
                    continue
                t = att_t[row]
                p_ = att
                if p_ >= 0 and t <= att_t[p_]:
                    if att_t[p_] - t > 0.5:
                        p_ = -1  # reboot: the position stream will say so too
                    else:
                        continue
                prev, att = p_, row
                if w_row >= 0 and (t >= w_t or wall >= w_D):
                    ready = True
            elif kind == _SP:
                if not exists:
                    continue
                setpoints += 1
                ok = ok_ardu if autopilot == AUTOPILOT_ARDUPILOT else ok_px4
                now = None if ck_t is None else ck_t + max(0.0, wall - ck_wall) * speed  # VehicleClock.now
                if ok[row]:
                    if ref_problem is not None and ref < 0:
                        event("reference_usable", "setpoints usable as a reference again", "info", ck_t)
                    ref_problem = None
                    ref = len(ref_rec)
                    ref_rec.append(row)
                    ref_t = now
                else:
                    unusable += 1
                    why = self.why(row, autopilot)
                    if ref_problem != why:
                        event("reference_unusable", f"setpoint not usable as a reference: {why}", "warning",
                              ck_t, reason=why)
                    ref_problem = why
                    if not why.endswith("(rejected)"):
                        ref = -1
                sent = rep if rep >= 0 else row
                if ok[sent]:  # DetectStage.forwarded: what the vehicle was sent
                    ev_t.append(nan if now is None else now)
                    ev_id.append(len(ref_rec))
                    ref_rec.append(sent)
                    ev_before.append(len(st_lpn))
            elif kind == _LPN:
                exists = True
                if compid is not None and lpn_compid[row] != compid:
                    continue
                t = lpn_t[row]
                if last is not None and t <= last:
                    if last - t > 0.5:  # Guard._reboot: the waiting sample is dropped
                        reboots += 1
                        ck_t = ck_wall = None
                        hist.clear()
                        att = prev = -1
                        ref_t = None
                        ref, ref_problem = -1, None
                        w_row = -1
                        event("reboot", f"mavguard: vehicle rebooted (time_boot {last:.1f} -> {t:.1f} s)",
                              "warning", None, statustext=True)
                    else:
                        out_of_order += 1
                        continue
                last = t
                n_samples += 1
                if ck_t is None or t > ck_t:  # VehicleClock.update
                    ck_t, ck_wall = t, wall
                    hist.append((wall, t))
                    while len(hist) > 2 and wall - hist[0][0] > 3.0:
                        hist.popleft()
                    if len(hist) >= 2:
                        dw = wall - hist[0][0]
                        if dw > 0.2:
                            speed = max(1e-3, (t - hist[0][1]) / dw)
                if ref >= 0 and ref_t is None:
                    ref_t = t  # a setpoint that came before the vehicle clock was known
                if w_row >= 0:  # the previous sample: on what it has
                    dispatch()
                w_row, w_t, w_ref, w_ref_t, w_dpos, w_D = row, t, ref, ref_t, lpn_dpos[row], lpn_D[row]
                ready = not use_att or att < 0 or att_t[att] >= t or wall >= w_D
            elif kind == _GSP:
                if not exists:
                    continue
                ok = ok_ardu if autopilot == AUTOPILOT_ARDUPILOT else ok_px4
                if ok[row]:  # run._tell: a refresh the guard sent
                    ev_t.append(nan if ck_t is None else ck_t + max(0.0, wall - ck_wall) * speed)
                    ev_id.append(len(ref_rec))
                    ref_rec.append(row)
                    ev_before.append(len(st_lpn))
            else:  # HEARTBEAT of an autopilot
                exists = True
                if compid is not None and hb_compid[row] != compid:
                    continue
                h = hb[row]
                compid = hb_compid[row]
                autopilot, mav_type = int(h["autopilot"]), int(h["type"])
                base_mode, custom_mode = int(h["base_mode"]), int(h["custom_mode"])
                following = following_setpoints(autopilot, mav_type, base_mode, custom_mode)
                if not following:
                    armed = bool(base_mode & MAV_MODE_FLAG_SAFETY_ARMED)
                    idle_reason = (f"vehicle in {mode_name(autopilot, mav_type, custom_mode)}"
                                   f"{'' if armed else ', disarmed'}: not tracking setpoints")
        if w_row >= 0:  # Guard.done
            dispatch()

        vehicles = {}
        if autopilot is not None or st_lpn or ev_t:
            log = self._log(st_lpn, st_att, st_prev, st_ref, ev_t, ev_id, ev_before, ref_rec)
            pauses, probs = {}, {}
            for e in events:
                if e["event"] == "estimator_paused":
                    pauses[e["reason"]] = pauses.get(e["reason"], 0) + 1
                elif e["event"] == "reference_unusable":
                    probs[e["reason"]] = probs.get(e["reason"], 0) + 1
            armed = None if base_mode is None else bool(base_mode & MAV_MODE_FLAG_SAFETY_ARMED)
            counters = {"telemetry_samples": n_samples, "estimated": len(st_lpn), "skipped": 0,
                        "out_of_order": out_of_order, "reboots": reboots, "setpoints": setpoints,
                        "setpoints_unusable": unusable, "mode_last": mode_name(autopilot, mav_type, custom_mode),
                        "armed_last": armed}
            vehicles[S] = VehicleCalls(S, autopilot_name(autopilot), log, counters, pauses, probs)
        return Extraction(info, vehicles, events)

    def _log(self, st_lpn, st_att, st_prev, st_ref, ev_t, ev_id, ev_before, ref_rec) -> CallLog:
        """The calls as a CallLog, laid out as ``CallLog.from_calls`` lays out the guard pass's."""
        k = np.array(st_lpn, dtype=np.int64)
        a = np.array(st_att, dtype=np.int64)
        b = np.array(st_prev, dtype=np.int64)
        if not self.use_attitude:
            a[:] = -1
        sref = np.array(st_ref, dtype=np.int64)
        evid = np.array(ev_id, dtype=np.int64)
        evb = np.array(ev_before, dtype=np.int64)
        m = k.size
        t = self.lpn_t[k]
        # Guard._attach_attitude: the nearer in time of the last two ATTITUDEs (a tie: the newer)
        at = self.att_t
        older = (a >= 0) & (b >= 0)
        older[older] = np.abs(at[b[older]] - t[older]) < np.abs(at[a[older]] - t[older])
        a = np.where(older, b, a)
        att = np.full((m, 6), np.nan)
        has = np.flatnonzero(a >= 0)
        if has.size:  # AttitudeSample.at: angles + rates * dt, rates
            ar = a[has]
            dt = t[has] - self.att_t[ar]
            att[has, :3] = self.att_ang[ar] + self.att_rate[ar] * dt[:, None]
            att[has, 3:] = self.att_rate[ar]
        # the reference table: one row per Reference object, in the order of first use in the
        # calls (the other calls before sample k come before it)
        e = evid.size
        seq = np.empty(m + e, np.int64)
        seq[np.arange(e) + evb] = evid
        seq[np.arange(m) + np.searchsorted(evb, np.arange(m), side="right")] = sref
        pos = np.arange(seq.size)
        fw = seq != RESTART
        firstuse = np.full(len(ref_rec), seq.size, np.int64)
        firstuse[seq[fw][::-1]] = pos[fw][::-1]  # the last write wins: the earliest use
        used = seq[fw & (firstuse[np.where(fw, seq, 0)] == pos)]
        row_of = np.full(len(ref_rec), RESTART, np.int64)
        row_of[used] = np.arange(used.size)
        rec = np.array(ref_rec, dtype=np.int64)[used]
        p, v, acc = (x[rec] for x in self.sp_pva)
        ev_ref = np.where(evid == RESTART, RESTART, row_of[np.maximum(evid, 0)])
        return CallLog(p.reshape(-1, 3), v.reshape(-1, 3), acc.reshape(-1, 3), self.sp_yaw[rec], t,
                       self.lpn_p[k].reshape(-1, 3), self.lpn_v[k].reshape(-1, 3), att, row_of[sref],
                       np.array(ev_t, dtype=float), ev_ref, evb)
