"""Read a recorded flight (tlog or MCAP) back as the guard's entry stream.

The daemon's forwarding loop hands the guard *entries*: what came from the GCS
(with the rewritten form of any setpoint it replaced) and what came from the
vehicle, in arrival order, each stamped with the time it arrived.  A replay builds
the same entries from a file, so the guard's own code (``proxy.guard.Guard``)
interprets them exactly as it did live.

tlog (MAVProxy / QGroundControl / mavguard): one record per frame; the two low bits
of the timestamp are the link (MAVProxy's convention, which mavguard's recorder
follows: 0 from the vehicle, 3 to the vehicle; mavguard writes the GCS's original of
a rewritten setpoint on link 1 just before its forwarded form on link 3).  A setpoint
(SET_POSITION_TARGET_LOCAL_NED) is a GCS frame wherever it was logged; every other
frame is read as the vehicle's (GCS heartbeats and the guard's own frames among
them are ignored by the guard as they are live).  MAVProxy tags only the frames it
receives from its master (0) and its own (3); what it forwards from a GCS keeps the
random low bits of its timestamp, which is why a setpoint is told apart by its
message id and sender, not by the link: a setpoint on link 3 from (255, 191), the
guard's identity, is the guard's refresh, so a GCS that uses compid 191 itself would
be misread.

MCAP (mavguard's ``--record``): frames by channel, read in the order they were
written (the order the guard handled them); a ``/mavlink/forwarded_to_vehicle`` frame
carries the MCAP sequence of the GCS frame it replaced.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Callable, Iterator, Optional

from ..protocol import Frame, split
from ..proxy.clock import seconds
from ..proxy.guard import GCS, VEHICLE

MCAP_MAGIC = b"\x89MCAP0\r\n"
SETPOINT = 84
#: an entry kind of the replay only: a setpoint the guard itself sent to the vehicle
#: (a correction refresh); (GUARD_SP, t_ns, wall, frame)
GUARD_SP = 2
#: who the guard is on the vehicle link (GuardOptions' defaults: the recording's own
#: identity when the MCAP metadata names it)
GUARD_IDENTITY = (255, 191)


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
    garbage: int = 0
    rewritten: int = 0
    links: dict = field(default_factory=dict)
    wall_start: Optional[float] = None
    wall_end: Optional[float] = None
    error: Optional[str] = None  # where the file broke, if it did
    error_offset: Optional[int] = None
    metadata: dict = field(default_factory=dict)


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


def _items(info: SourceInfo, raw: bytes) -> list:
    items = split(raw)
    for it in items:
        if type(it) is Frame:
            if it.version == 1:
                info.frames_v1 += 1
            else:
                info.frames_v2 += 1
            if it.signed:
                info.signed += 1
        else:
            info.garbage += 1
    return items


def entries(path: str, progress: Optional[Callable[[int], None]] = None) -> tuple[SourceInfo, Iterator]:
    """(info, iterator of guard entries).  ``info`` fills in as the iterator runs; a
    broken file ends the iterator after its last good record and sets ``info.error``."""
    fmt = detect_format(path)
    info = SourceInfo(os.fspath(path), fmt, os.path.getsize(path))
    gen = _tlog(info, progress) if fmt == "tlog" else _mcap(info, progress)
    return info, gen


def _stamp(info: SourceInfo, wall: float) -> None:
    if info.wall_start is None:
        info.wall_start = wall
    info.wall_end = wall


def _tlog(info: SourceInfo, progress) -> Iterator:
    from ..recording import TlogReader

    reader = TlogReader(info.path)
    held = None  # a link-1 setpoint waiting for its forwarded form
    n = 0
    for t_us, raw in reader:
        n += 1
        info.records += 1
        link = t_us & 3
        info.links[link] = info.links.get(link, 0) + 1
        wall = seconds(t_us & ~3)  # the guard's clock reading (proxy/clock.py)
        _stamp(info, wall)
        if progress is not None and n % 4096 == 0:
            progress(reader.offset)
        msgid = _msgid(raw)
        if held is not None:
            h_wall, h_raw, h_items = held
            held = None
            if link == 3 and msgid == SETPOINT and _same_frame(h_raw, raw):
                info.rewritten += 1
                yield (GCS, int(h_wall * 1e9), h_wall, h_items, {h_items[0]: raw})
                continue
            yield (GCS, int(h_wall * 1e9), h_wall, h_items, None)
        items = _items(info, raw)
        if msgid == SETPOINT:
            if link == 1 and len(items) == 1 and type(items[0]) is Frame:
                held = (wall, raw, items)
                continue
            if link == 3 and _sender(raw) == GUARD_IDENTITY:
                yield (GUARD_SP, int(wall * 1e9), wall, raw)
                continue
            yield (GCS, int(wall * 1e9), wall, items, None)
        else:
            yield (VEHICLE, int(wall * 1e9), wall, items)
    if held is not None:
        yield (GCS, int(held[0] * 1e9), held[0], held[2], None)
    if reader.error is not None:
        info.error = reader.error.reason
        info.error_offset = reader.error.offset
    if progress is not None:
        progress(info.size)


def _mcap(info: SourceInfo, progress) -> Iterator:
    # mcap: slow to import, only an MCAP replay needs it
    from ..recording import McapReadError
    from ..recording.mcap_io import iter_mcap_messages

    info.metadata = _mcap_metadata(info.path)
    pending: dict[int, tuple] = {}  # MCAP sequence of a GCS setpoint -> its entry, until its forward
    order: list[int] = []
    n = 0

    def flush(upto=None):
        while order and (upto is None or len(order) > upto):
            seq = order.pop(0)
            e = pending.pop(seq, None)
            if e is not None:
                yield e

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
                    pending[msg.sequence] = e[:4] + ({e[3][0]: raw},)
                continue
            if topic == "/mavlink/gcs_to_vehicle":
                items = _items(info, raw)
                if _msgid(raw) == SETPOINT:
                    # hold it for its forwarded form (which follows it in log time)
                    yield from flush(upto=8)
                    pending[msg.sequence] = (GCS, msg.log_time, wall, items, None)
                    order.append(msg.sequence)
                else:
                    yield from flush()
                    yield (GCS, msg.log_time, wall, items, None)
                continue
            if topic == "/mavlink/guard_to_vehicle":
                if _msgid(raw) == SETPOINT:
                    yield from flush()
                    yield (GUARD_SP, msg.log_time, wall, raw)
                continue
            if topic == "/mavlink/vehicle_to_gcs":
                yield from flush()
                yield (VEHICLE, msg.log_time, wall, _items(info, raw))
    except McapReadError as exc:
        info.error = exc.reason
        info.error_offset = exc.offset
    yield from flush()
    if progress is not None:
        progress(info.size)


def _mcap_metadata(path: str) -> dict:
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


def _sender(raw: bytes) -> tuple:
    if raw[0] == 0xFD and len(raw) >= 7:
        return raw[5], raw[6]
    if raw[0] == 0xFE and len(raw) >= 5:
        return raw[3], raw[4]
    return (None, None)


def _same_frame(a: bytes, b: bytes) -> bool:
    """Same sender, sequence and message: a setpoint and its rewritten form."""
    if not a or not b or a[0] != b[0]:
        return False
    if a[0] == 0xFD:
        return a[4:7] == b[4:7]  # seq, sysid, compid
    return a[2:5] == b[2:5]
