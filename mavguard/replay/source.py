"""Read a recorded flight (tlog or MCAP) back as the guard's typed events.

The daemon's forwarding loop hands the guard typed events (``proxy/events.py``):
what came from the GCS (with the rewritten form of any setpoint it replaced) and
what came from the vehicle, in arrival order, each stamped with the time it
arrived.  A replay builds the same events from a file, so the guard's own code
(``proxy.guard.Guard``) makes every decision about them exactly as it did live.  This
module only reads: it decides nothing the guard decides.

tlog (MAVProxy / QGroundControl / mavguard): one record per frame; the two low bits
of the timestamp are the link (MAVProxy's convention, which mavguard's recorder
follows: 0 from the vehicle, 3 to the vehicle; mavguard writes the GCS's original of
a rewritten setpoint on link 1 just before its forwarded form on link 3).  A setpoint
(SET_POSITION_TARGET_LOCAL_NED or _GLOBAL_INT) is a GCS frame wherever it was logged; every other
frame is read as the vehicle's (GCS heartbeats and the guard's own frames among
them are ignored by the guard as they are live).  MAVProxy tags only the frames it
receives from its master (0) and its own (3); what it forwards from a GCS keeps the
random low bits of its timestamp, which is why a setpoint is told apart by its
message id and sender, not by the link: a setpoint on link 3 from (255, 191), the
guard's identity, is the guard's refresh, so a GCS that uses compid 191 itself would
be misread.

The whole tlog is read into memory and indexed at once (``protocol.batch``): the
records chained by their lengths, every frame checked as ``split`` checks it, the
file ending where ``TlogReader`` would stop (with its reason), and only the frames of
the ids the guard reads (``Guard.GUARD_INTEREST``: its telemetry, the geodetic anchors a
global setpoint is converted with, the echo; and the setpoints, local and global)
decoded, into events that carry their messages (ATTITUDE, LOCAL_POSITION_NED and the
local setpoints as named tuples of their fields, ``RECORDS``); the others are counted.

MCAP (mavguard's ``--record``): frames by channel, read in the order they were
written (the order the guard handled them); a ``/mavlink/forwarded_to_vehicle`` frame
carries the MCAP sequence of the GCS frame it replaced.  Its events carry the frames
and the guard decodes them, as live.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Callable, Iterator, Optional

import numpy as np

from ..protocol.batch import FrameArray
from ..protocol.errors import ProtocolError
from ..protocol.frames import Frame, parse_frame, split
from ..protocol.globalpos import GLOBAL_DECODERS
from ..protocol.messages import DECODERS, Attitude, Heartbeat, LocalPositionNed, SetPositionTargetLocalNed
from ..proxy.clock import seconds
from ..proxy.events import (SETPOINT_IDS, GcsDatagram, GuardSetpoint, Setpoint, Telemetry, VehicleDatagram,
                            decode_setpoint)
from ..proxy.guard import GUARD_INTEREST
from .inventory import Contents, ContentsBuilder
from .tlog_index import FileChanged, read_index

__all__ = ["ReplayError", "SourceInfo", "batched", "detect_format", "events", "mcap_metadata", "GUARD_IDENTITY"]

MCAP_MAGIC = b"\x89MCAP0\r\n"
SETPOINT = SetPositionTargetLocalNed.MSG_ID
_SETPOINTS = np.array(sorted(SETPOINT_IDS))
#: every message class a tlog's events may carry, by id
_ALL_DECODERS = {**DECODERS, **GLOBAL_DECODERS}
#: who the guard is on the vehicle link (GuardOptions' defaults: the recording's own
#: identity when the MCAP metadata names it)
GUARD_IDENTITY = (255, 191)
BATCH = 4096  # events handed to the guard at a time
#: the messages a tlog's events carry as ``protocol.batch.record_type`` named tuples (the
#: same fields, made in a quarter of the time): the high-rate telemetry and the setpoints,
#: which the guard and the detect stage read field by field
RECORDS = frozenset((Attitude.MSG_ID, LocalPositionNed.MSG_ID, SETPOINT))


class ReplayError(ValueError):
    """The file cannot be replayed at all (missing, empty, not a flight log)."""


@dataclass
class SourceInfo:
    """What reading the file found, for the report."""

    path: str
    format: str
    size: int
    records: int = 0
    frames_v1: int = 0
    frames_v2: int = 0
    signed: int = 0
    garbage: int = 0  # tlog: byte runs that are no record; MCAP: non-frame runs in frames
    rewritten: int = 0
    guard_setpoints: int = 0  # setpoints the guard sent itself (correction refreshes): it compensated
    # what a tlog's reading skipped or could not verify (TlogGap kinds; docs/replay.md, Real logs)
    corrupt: int = 0  # whole records: bad CRC or flags (no other CRC_EXTRA fits), or timestamp
    truncated: int = 0  # records cut by the next one
    other_dialect: dict = field(default_factory=dict)  # msgid -> frames of another CRC_EXTRA
    unknown_ids: dict = field(default_factory=dict)  # msgid -> frames of ids the dialect lacks
    skipped_bytes: int = 0
    links: dict = field(default_factory=dict)
    wall_start: Optional[float] = None
    wall_end: Optional[float] = None
    error: Optional[str] = None  # where the file broke, if it did
    error_offset: Optional[int] = None
    metadata: dict = field(default_factory=dict)
    #: () -> inventory.Contents, the frames kept (what the log holds, for the report); built
    #: only when asked
    contents: Optional[Callable] = field(default=None, compare=False, repr=False)


def detect_format(path: str) -> str:
    try:
        with open(path, "rb") as f:
            head = f.read(8)
    except FileNotFoundError:
        raise ReplayError(f"{path}: no such file") from None
    except OSError as exc:
        raise ReplayError(f"{path}: {exc.strerror}") from None
    if not head:
        raise ReplayError(f"{path}: the file is empty")
    return "mcap" if head == MCAP_MAGIC else "tlog"


def events(path: str, progress: Optional[Callable[[int], None]] = None) -> tuple[SourceInfo, Iterator]:
    """(info, iterator of batches of guard events, in arrival order).  ``info`` fills in as
    the iterator runs; a broken file ends the iterator after its last good record and sets
    ``info.error``."""
    fmt = detect_format(path)
    info = SourceInfo(os.fspath(path), fmt, os.path.getsize(path))
    gen = _tlog(info, progress) if fmt == "tlog" else batched(_mcap(info, progress))
    return info, gen


def batched(stream: Iterator) -> Iterator[list]:
    """Events one by one -> lists of up to ``BATCH`` of them, in order."""
    batch = []
    for e in stream:
        batch.append(e)
        if len(batch) >= BATCH:
            yield batch
            batch = []
    if batch:
        yield batch


def _stamp(info: SourceInfo, wall: float) -> None:
    if info.wall_start is None:
        info.wall_start = wall
    info.wall_end = wall


# -- tlog -----------------------------------------------------------------------------

def _tlog_index(info: SourceInfo) -> tuple[FrameArray, np.ndarray]:
    """The file's good records and their timestamps (``tlog_index``); what was skipped is
    counted in ``info``, where the reading stopped is ``info.error``."""
    try:
        fr, ts, gaps, error = read_index(info.path, info.size)
    except FileChanged:
        raise ReplayError(f"{info.path}: the file changed while it was read") from None
    if error is not None:
        info.error, info.error_offset = error
    _count_gaps(info, gaps)
    return fr, ts


def _count_gaps(info: SourceInfo, gaps: list) -> None:
    """What was skipped, by kind (``TlogGap.kind``), into ``info``."""
    for g in gaps:
        info.skipped_bytes += g.length
        if g.kind == "other_dialect":
            info.other_dialect[g.msgid] = info.other_dialect.get(g.msgid, 0) + 1
        elif g.kind == "corrupt":
            info.corrupt += 1
        elif g.kind == "truncated":
            info.truncated += 1
        else:
            info.garbage += 1


def _tlog(info: SourceInfo, progress) -> Iterator:
    fr, ts = _tlog_index(info)
    R = len(fr)
    link = (ts & np.uint64(3)).astype(np.int64)
    wall = seconds((ts & ~np.uint64(3)).astype(np.float64))  # the guard's clock reading (proxy/clock.py)
    info.records = R
    if R:
        info.wall_start, info.wall_end = float(wall[0]), float(wall[-1])
        ls, first, cnt = np.unique(link, return_index=True, return_counts=True)
        info.links = {int(ls[i]): int(cnt[i]) for i in np.argsort(first)}
    # a link-1 setpoint (the GCS's original) with its forwarded form right after it on link 3
    sp = np.isin(fr.msgid, _SETPOINTS)
    same = np.zeros(R, bool)
    if R > 1:
        a = np.arange(R - 1)
        same[:-1] = ((link[:-1] == 1) & sp[:-1] & (link[1:] == 3) & sp[1:] & (fr.msgid[a] == fr.msgid[a + 1])
                     & (fr.B[fr.off[a]] == fr.B[fr.off[a + 1]]) & (fr.seq[a] == fr.seq[a + 1])
                     & (fr.sysid[a] == fr.sysid[a + 1]) & (fr.compid[a] == fr.compid[a + 1]))
    consumed = np.zeros(R, bool)
    consumed[1:] = same[:-1]
    keep = ~consumed
    info.rewritten = int(same.sum())
    info.frames_v2 = int((fr.v2 & keep).sum())
    info.frames_v1 = int(keep.sum()) - info.frames_v2
    info.signed = int((fr.signed & keep).sum())
    unknown = fr.msgid[~fr.known]  # read as records, their CRC unverified (pymavlink's UNKNOWN_n)
    if unknown.size:
        ids, cnt = np.unique(unknown, return_counts=True)
        info.unknown_ids = dict(zip(ids.tolist(), cnt.tolist()))
    info.contents = lambda: _contents(fr, wall, keep)
    guard_sp = sp & (link == 3) & (fr.sysid == GUARD_IDENTITY[0]) & (fr.compid == GUARD_IDENTITY[1])
    info.guard_setpoints = int((guard_sp & keep).sum())
    wanted = np.isin(fr.msgid, np.array(sorted(GUARD_INTEREST))) & ~sp
    take = np.flatnonzero((wanted | sp) & keep)
    # decode what the guard reads, one message class at a time (the high-rate telemetry, which
    # the guard reads field by field, as named tuples of the same fields); then the events in
    # file order
    mid_t = fr.msgid[take]
    M = [None] * take.size  # the messages of the frames ``take``
    for mid in np.unique(mid_t).tolist():
        at = np.flatnonzero(mid_t == mid)
        sel = take[at]
        dec = fr.records(sel, _ALL_DECODERS[mid]) if mid in RECORDS else fr.decode(sel, _ALL_DECODERS[mid])
        for i, m in zip(at.tolist(), dec):
            M[i] = m
    repl = np.flatnonzero(same) + 1  # the forwarded forms: (their bytes, decoded) by original
    sent: dict = {}
    for mid in np.unique(fr.msgid[repl]).tolist():
        r = repl[fr.msgid[repl] == mid]
        dec = fr.records(r, _ALL_DECODERS[mid]) if mid in RECORDS else fr.decode(r, _ALL_DECODERS[mid])
        sent.update(zip((r - 1).tolist(), zip(fr.frames(r), dec)))
    kind = np.where(sp, np.where(guard_sp, 2, 0), 1)[take].tolist()
    W = wall[take]
    T, TNS = W.tolist(), (W * 1e9).astype(np.int64).tolist()  # int(w * 1e9), as the live stamps
    signed = fr.signed[take].tolist()
    mid_l, sys_l, comp_l = mid_t.tolist(), fr.sysid[take].tolist(), fr.compid[take].tolist()
    K = take.tolist()
    VD, TM, GD, SP, GS = VehicleDatagram, Telemetry, GcsDatagram, Setpoint, GuardSetpoint
    for a in range(0, len(K), BATCH):
        b = min(a + BATCH, len(K))
        batch = []
        add = batch.append
        for kd, t, tns, mid, sy, co, m, k, sg in zip(kind[a:b], T[a:b], TNS[a:b], mid_l[a:b], sys_l[a:b],
                                                     comp_l[a:b], M[a:b], K[a:b], signed[a:b]):
            if kd == 1:
                add(VD(t, tns, None, (TM(mid, sy, co, m),)))
            elif kd == 0:
                fw = sent.get(k)
                add(GD(t, tns, None, [SP(None, m, sg) if fw is None else SP(None, m, sg, *fw)]))
            else:
                add(GS(t, tns, m))
        yield batch
        if progress is not None:
            progress(int(fr.off[K[b - 1]]))
    if progress is not None:
        progress(info.size)


def _contents(fr: FrameArray, wall: np.ndarray, keep: np.ndarray) -> Contents:
    """The kept frames as ``inventory.Contents`` rows (a rewritten setpoint once, as the GCS sent it)."""
    k = np.flatnonzero(keep)
    mid = fr.msgid[k]
    hb = np.flatnonzero(mid == Heartbeat.MSG_ID)
    return Contents(wall[k], mid, fr.sysid[k], fr.compid[k], fr.signed[k], hb, fr.decode(k[hb], Heartbeat))


# -- MCAP ------------------------------------------------------------------------------

def _items(info: SourceInfo, raw: bytes, wall: float, found: ContentsBuilder) -> list:
    items = split(raw)
    for it in items:
        if type(it) is Frame:
            found.add(wall, it)
            if it.version == 1:
                info.frames_v1 += 1
            else:
                info.frames_v2 += 1
            if it.signed:
                info.signed += 1
        else:
            info.garbage += 1
    return items


def _gcs(wall: float, t_ns: int, items: list, new: Optional[bytes] = None) -> GcsDatagram:
    sps = [Setpoint(it, new=new) for it in items if type(it) is Frame and it.msgid in SETPOINT_IDS]
    return GcsDatagram(wall, t_ns, items, sps)


def _mcap(info: SourceInfo, progress) -> Iterator:
    # mcap: slow to import, only an MCAP replay needs it
    from ..recording import McapReadError
    from ..recording.mcap_io import iter_mcap_messages

    info.metadata = mcap_metadata(info.path)
    found = ContentsBuilder()
    info.contents = found.build
    pending: dict[int, list] = {}  # MCAP sequence of a GCS setpoint -> [wall, t_ns, items, new]
    order: list[int] = []
    n = 0

    def flush(upto=None):
        while order and (upto is None or len(order) > upto):
            e = pending.pop(order.pop(0), None)
            if e is not None:
                yield _gcs(*e)

    try:
        for channel, msg in iter_mcap_messages(info.path, file_order=True):
            topic = channel.topic
            if not topic.startswith("/mavlink/"):
                continue
            n += 1
            info.records += 1
            wall = seconds(msg.log_time // 1000)
            _stamp(info, wall)
            if progress is not None and n % 4096 == 0:
                progress(int(info.size * min(1.0, n / max(1, info.records))))
            raw = bytes(msg.data)
            if topic == "/mavlink/forwarded_to_vehicle":
                e = pending.get(msg.sequence)
                if e is not None:
                    info.rewritten += 1
                    e[3] = raw
                continue
            if topic == "/mavlink/gcs_to_vehicle":
                items = _items(info, raw, wall, found)
                if _msgid(raw) in SETPOINT_IDS:
                    # hold it for its forwarded form (which follows it in log time)
                    yield from flush(upto=8)
                    pending[msg.sequence] = [wall, msg.log_time, items, None]
                    order.append(msg.sequence)
                else:
                    yield from flush()
                    yield _gcs(wall, msg.log_time, items)
                continue
            if topic == "/mavlink/guard_to_vehicle":
                if _msgid(raw) in SETPOINT_IDS:
                    info.guard_setpoints += 1
                    yield from flush()
                    try:
                        yield GuardSetpoint(wall, msg.log_time, decode_setpoint(parse_frame(raw)))
                    except ProtocolError:  # not a frame: the live guard sent none such
                        pass
                continue
            if topic == "/mavlink/vehicle_to_gcs":
                yield from flush()
                yield VehicleDatagram(wall, msg.log_time, _items(info, raw, wall, found))
    except McapReadError as exc:
        info.error = exc.reason
        info.error_offset = exc.offset
    yield from flush()
    if progress is not None:
        progress(info.size)


def mcap_metadata(path: str) -> dict:
    """The recorder's metadata records (best effort: a file without a summary has none)."""
    try:
        from mcap.reader import make_reader  # slow to import, only an MCAP replay needs it

        with open(path, "rb") as f:
            out = {}
            for rec in make_reader(f).iter_metadata():
                out[rec.name] = dict(rec.metadata)
            return out
    except Exception:  # a damaged file: the frames are still read
        return {}


def _msgid(raw: bytes) -> Optional[int]:
    if len(raw) >= 10 and raw[0] == 0xFD:
        return raw[7] | raw[8] << 8 | raw[9] << 16
    if len(raw) >= 6 and raw[0] == 0xFE:
        return raw[5]
    return None
