"""Telemetry logs (``.tlog``) as MAVProxy and QGroundControl write and read them.

Format (no header, no record markers, no index)::

    record := timestamp(8 bytes, big-endian uint64, microseconds since the Unix epoch)
              frame(one MAVLink v1 or v2 frame, signed or not, exactly as on the wire)
    file   := record*

Both directions are interleaved in the order they were seen.  MAVProxy puts the
link number in the two low bits of the timestamp (``(usec & ~3) | link``, 3 for
what it sent to the vehicle) and pymavlink's reader reports them as
``msg._link``; ``TlogWriter.write(..., link=n)`` does the same.  MAVProxy never
writes non-frame bytes into a tlog (its BAD_DATA goes to a separate raw log), and
neither does ``TlogWriter``: it refuses anything that is not exactly one frame.

Reading.  A tlog has no markers, so the reader trusts the framing and checks each
record: the timestamp must be plausible (at most ``TLOG_TIME_MAX_US``, 2100-01-01),
the next byte a start marker (0xFD / 0xFE), and the frame must pass the protocol
layer's ``split`` (length, incompat flags, CRC for a known msgid; a msgid of
another dialect passes unverified).  The first record that fails stops the
reader: it has yielded every record before it and raises ``TlogError`` whose
``offset`` is where the failing record starts.  A file of random bytes fails at
offset 0 (a random 8-byte prefix is plausible with probability ~2e-4 and must
then be followed by a marker and a frame that fits).

``TlogReader(..., resync=True)`` goes on after a bad record, as pymavlink does
(``mavutil.mavlogfile``: a frame that fails is BAD_DATA and its bytes are consumed;
after BAD_DATA, ``scan_timestamp`` moves byte by byte to a timestamp within three
days of the last good one; the generated parser's ``__parse_char_legacy`` skips to
the next 0xFE / 0xFD), with two rules of its own:

1. a run of whole records whose frames fail (another dialect's CRC_EXTRA, a bad
   CRC), each with a plausible timestamp within three days of the good record that
   ends the run, is skipped record by record: the structure held (``_skip_run``);
2. otherwise it scans from the byte after the bad record's start for the next start
   marker whose 8 preceding bytes are a timestamp within three days of the last good
   record's and whose frame is CRC-verified (``_scan``); only there does it resume, so
   noise never yields frames.

Every skipped run is reported in ``reader.gaps`` with its kind (``TlogGap``);
``error`` is then only where no record follows to the end of the file.

Durability (``TlogWriter``).  Records are assembled in memory and written with
one ``write`` system call per batch of whole records, so the file on disk ends at
a record boundary unless the process dies inside that call.  A batch is written
when ``flush_records`` records are pending, when ``flush_interval_s`` has passed
since the last write (checked on each ``write``), on ``flush()`` and on
``close()``.  So:

- ``close()`` (also from a SIGINT/SIGTERM handler, see ``close``): everything.
- SIGKILL, crash: every record written before the last flush; at most
  ``flush_records`` records or ``flush_interval_s`` seconds of traffic are lost.
  When traffic stops the interval is not checked: call ``flush()`` from a periodic
  timer (the proxy's status tick) to bound the loss in time as well.
- Power loss: only what the OS wrote back, unless ``fsync=True`` (fsync after
  every flush; costs milliseconds per flush on real storage).
"""

from __future__ import annotations

import os
import struct
import time
from typing import BinaryIO, Iterator, NamedTuple, Optional, Union

from mavguard.protocol import CrcStatus, Frame, split
from mavguard.protocol.crc import CRC_EXTRA, TABLE, x25

from ._signals import DeferredClose, signals_deferred
from .errors import TlogError

__all__ = [
    "TLOG_TIME_MAX_US",
    "check_record",
    "MAVPROXY_LINK_OUT",
    "TlogWriter",
    "TlogReader",
    "TlogGap",
    "GAP_KINDS",
    "RESYNC_WINDOW_US",
    "iter_tlog",
]

#: Timestamps above this (2100-01-01 00:00:00 UTC, in us) are not plausible.
TLOG_TIME_MAX_US = 4_102_444_800 * 1_000_000
#: MAVProxy's link number (low two timestamp bits) for frames it sent to the vehicle.
MAVPROXY_LINK_OUT = 3
#: Largest record: timestamp + v2 header + 255 payload bytes + CRC + signature.
_MAX_RECORD = 8 + 10 + 255 + 2 + 13
#: pymavlink's resync window (``mavutil.mavlogfile.scan_timestamp``: 3 days).
RESYNC_WINDOW_US = 3 * 24 * 3600 * 1_000_000
_BLOCK = 1 << 20

_pack_t = struct.Struct(">Q").pack
_unpack_t = struct.Struct(">Q").unpack_from

PathLike = Union[str, "os.PathLike[str]"]


def _frame_len(data, at: int) -> int:
    """Length of the frame whose start marker is at ``data[at]`` from its header, or -1.

    ``data`` must hold at least three bytes from ``at`` (marker, len, incompat).
    """
    m = data[at]
    if m == 0xFD:
        return 12 + data[at + 1] + (13 if data[at + 2] & 0x01 else 0)
    if m == 0xFE:
        return 8 + data[at + 1]
    return -1


def _frame_problem(frame: bytes) -> Optional[str]:
    """None if ``frame`` is exactly one frame (the protocol layer's rules), else why not."""
    items = split(frame)
    if len(items) == 1 and type(items[0]) is Frame:
        return None
    first = items[0]
    if type(first) is Frame:
        return "frame followed by extra bytes"
    return first.reason.value


class TlogWriter(DeferredClose):
    """Append (timestamp, frame) records to a ``.tlog``.

    ``target`` is a path (created, or truncated) or a binary file object
    (written to and flushed, never closed).  There is no append mode on purpose:
    a file a killed writer left may end in a torn record, and appending after it
    would bury that tear in the middle, where a reader stops; write one file per
    session.  Not thread-safe: one writer per thread, as the proxy's loop is.
    """

    def __init__(
        self,
        target: Union[PathLike, BinaryIO],
        *,
        flush_records: int = 100,
        flush_interval_s: float = 0.2,
        fsync: bool = False,
    ):
        if flush_records < 1:
            raise ValueError("flush_records must be >= 1")
        if flush_interval_s < 0:
            raise ValueError("flush_interval_s must be >= 0")
        if isinstance(target, (str, os.PathLike)):
            self._file = open(target, "wb", buffering=0)
            self._owns = True
        else:
            self._file = target
            self._owns = False
        self.path = os.fspath(target) if self._owns else getattr(target, "name", None)
        self._flush_records = flush_records
        self._flush_interval = flush_interval_s
        self._fsync = fsync
        self._buf = bytearray()
        self._pending = 0
        self._last_flush = time.monotonic()
        #: records accepted, bytes written to the file (flushed), writes refused after close
        self.records = 0
        self.bytes_written = 0
        self.dropped = 0

    # --- writing ------------------------------------------------------------
    def write(self, frame, t_us: Optional[int] = None, *, link: Optional[int] = None) -> bool:
        """Append one record; ``frame`` is a ``protocol.Frame`` or the bytes of one frame.

        ``t_us`` defaults to now (Unix epoch, microseconds); ``link`` (0..3) replaces
        its two low bits, MAVProxy's link tag.  Raises ``ValueError`` for bytes that
        are not exactly one valid frame (a tlog cannot hold anything else) or a
        timestamp outside 0..``TLOG_TIME_MAX_US``.  After ``close`` the record is
        dropped and counted in ``dropped`` and False is returned: a shutdown
        signal must not turn into an exception in the forwarding path.
        """
        if self._closed:
            self.dropped += 1
            return False
        if type(frame) is Frame:
            raw = frame.raw
        else:
            raw = bytes(frame)
            n = len(raw)
            if n < 8 or _frame_len(raw, 0) != n:
                raise ValueError(f"not one MAVLink frame ({n} bytes, starting {raw[:3].hex()})")
            problem = _frame_problem(raw)
            if problem is not None:
                raise ValueError(f"not a valid MAVLink frame: {problem}")
        if t_us is None:
            t_us = time.time_ns() // 1000
        elif not 0 <= t_us <= TLOG_TIME_MAX_US:
            raise ValueError(f"timestamp {t_us} us outside 0..{TLOG_TIME_MAX_US} (Unix epoch, us)")
        if link is not None:
            if not 0 <= link <= 3:
                raise ValueError("link must be 0..3")
            t_us = (t_us & ~3) | link
        self._busy = True
        try:
            self._buf += _pack_t(t_us) + raw  # one in-place op: a signal never sees half a record
            self.records += 1
            self._pending += 1
            if self._pending >= self._flush_records or (
                time.monotonic() - self._last_flush >= self._flush_interval
            ):
                self._write_out()
        finally:
            self._done()
        return True

    def _write_out(self) -> None:
        """Write the pending whole records (shutdown handlers deferred: file and buffer agree)."""
        with signals_deferred():
            self._write_pending()

    def _write_pending(self) -> None:
        buf = self._buf
        if buf:
            data = memoryview(bytes(buf))  # a copy: no export of buf outlives an error
            done = 0
            try:
                while done < len(data):
                    n = self._file.write(data[done:])
                    if n is None:  # a file object that does not report: it took everything
                        n = len(data) - done
                    elif n <= 0:
                        raise OSError(f"write() accepted {n} bytes")
                    done += n
            finally:
                del buf[:done]
                self.bytes_written += done
        self._pending = 0
        self._last_flush = time.monotonic()
        if not self._owns:
            self._file.flush()
        if self._fsync:
            try:
                os.fsync(self._file.fileno())
            except (AttributeError, OSError, ValueError):
                pass  # not a real file (e.g. BytesIO)

    def flush(self) -> None:
        """Write every pending record to the file now (and fsync if configured)."""
        if self._closed:
            return
        if self._busy:  # called from a signal handler inside write(): it flushes anyway
            return
        self._busy = True
        try:
            self._write_out()
        finally:
            self._done()

    # close(): DeferredClose; from a signal handler that interrupted ``write`` it is
    # deferred until that record is complete, so the file ends at a record boundary.
    def _finish(self) -> None:
        try:
            self._write_out()
        finally:
            if self._owns:
                self._file.close()


# --- reading -------------------------------------------------------------------


class TlogGap(NamedTuple):
    """A byte run the resynchronising reader skipped.

    ``kind``: "other_dialect" (one whole record whose frame's CRC matches another
    CRC_EXTRA than this dialect's for its msgid: a message of an older or other
    dialect; ``msgid`` and ``crc_extra`` say which), "corrupt" (one whole record whose
    frame fails its CRC or flags, or whose timestamp is implausible, the records
    around it intact), "truncated" (a record whose frame is cut: the next record
    starts inside it) or "garbage" (bytes that are no record).
    """

    offset: int
    length: int
    reason: str
    kind: str = "garbage"
    msgid: Optional[int] = None
    crc_extra: Optional[int] = None


GAP_KINDS = ("other_dialect", "corrupt", "truncated", "garbage")


class _Source:
    """Buffered reading with the file offset of every buffer position."""

    __slots__ = ("f", "buf", "pos", "base", "eof")

    def __init__(self, f):
        self.f = f
        self.buf = b""
        self.pos = 0  # index into buf
        try:
            self.base = f.tell()  # file offset of buf[0]
        except (AttributeError, OSError, ValueError):
            self.base = 0  # a pipe: offsets count from where reading began
        self.eof = False

    def ensure(self, k: int) -> int:
        """Make at least ``k`` bytes available from ``pos`` unless at EOF; return how many."""
        avail = len(self.buf) - self.pos
        while avail < k and not self.eof:
            chunk = self.f.read(max(_BLOCK, k))
            if not chunk:
                self.eof = True
                break
            self.base += self.pos
            self.buf = self.buf[self.pos :] + chunk
            self.pos = 0
            avail = len(self.buf)
        return avail

    @property
    def offset(self) -> int:
        return self.base + self.pos


def check_record(buf: bytes, p: int, avail: int, max_t: int):
    """Examine the record at ``buf[p]``: ``(t_us, end, None)`` or ``(None, None, reason)``.

    The caller guarantees ``avail`` bytes from ``p`` and that ``avail`` covers a
    whole record unless the file ends first.
    """
    if avail < 8:
        return None, None, f"truncated record: {avail} of 8 timestamp bytes"
    (t,) = _unpack_t(buf, p)
    if t > max_t:
        return None, None, f"implausible timestamp {t} us (0x{t:016x}): not a record boundary"
    if avail < 11:
        if avail == 8:
            return None, None, "truncated record: timestamp without a frame"
        if buf[p + 8] not in (0xFD, 0xFE):
            return None, None, f"no MAVLink start marker after the timestamp (0x{buf[p + 8]:02x})"
        return None, None, f"truncated record: frame header cut after {avail - 8} bytes"
    flen = _frame_len(buf, p + 8)
    if flen < 0:
        return None, None, f"no MAVLink start marker after the timestamp (0x{buf[p + 8]:02x})"
    end = p + 8 + flen
    if end - p > avail:
        return None, None, f"truncated record: frame of {flen} bytes, only {avail - 8} left"
    problem = _frame_problem(buf[p + 8 : end])
    if problem is not None:
        return None, None, f"invalid frame after the timestamp: {problem}"
    return t, end, None


def near(t: int, ref: Optional[int]) -> bool:
    """``t`` within pymavlink's resync window (3 days) of ``ref`` (any ``t`` without one)."""
    return ref is None or abs(t - ref) <= RESYNC_WINDOW_US


def record_head(buf, p: int, avail: int, max_t: int) -> Optional[tuple[int, int]]:
    """``(t_us, end)`` when ``buf[p:]`` starts like a record -- a plausible timestamp, a
    start marker, a frame that fits in ``avail`` -- whatever its frame's CRC; else None."""
    if avail < 11:
        return None
    (t,) = _unpack_t(buf, p)
    flen = _frame_len(buf, p + 8)
    if t > max_t or flen < 0 or 8 + flen > avail:
        return None
    return t, p + 8 + flen


_INV_T8 = {v >> 8: i for i, v in enumerate(TABLE)}  # the high bytes of the table are distinct


def other_crc_extra(frame: bytes) -> Optional[int]:
    """The CRC_EXTRA, other than this dialect's, under which ``frame``'s CRC is right, or None.

    The CRC is the x25 of the header after the marker and the payload, then one step
    with CRC_EXTRA; for a given state exactly one extra byte gives a stored CRC, so a
    frame of another dialect's definition (same msgid, another CRC_EXTRA) is told from
    one corrupted in transit.  A corrupted frame passes with probability 1/256.
    """
    if len(frame) < 8 or frame[0] not in (0xFD, 0xFE) or (frame[0] == 0xFD and frame[2] & 0xFE):
        return None
    hl = 10 if frame[0] == 0xFD else 6
    stop = hl + frame[1]
    if stop + 2 > len(frame):
        return None
    msgid = frame[7] | frame[8] << 8 | frame[9] << 16 if hl == 10 else frame[5]
    mine = CRC_EXTRA.get(msgid)
    if mine is None:
        return None
    c = x25(frame[1:stop])
    want = frame[stop] | frame[stop + 1] << 8
    i = _INV_T8.get((want ^ (c >> 8)) >> 8)
    if i is None or (c >> 8) ^ TABLE[i] != want:
        return None
    extra = i ^ (c & 0xFF)
    return None if extra == mine else extra


def skipped_record(buf, p: int, end: int, offset: int, reason: str) -> TlogGap:
    """The gap for one whole record at ``buf[p:end]`` (file offset ``offset``) skipped for ``reason``."""
    frame = bytes(buf[p + 8:end])
    extra = other_crc_extra(frame)
    if extra is None:
        return TlogGap(offset, end - p, reason, "corrupt")
    msgid = frame[7] | frame[8] << 8 | frame[9] << 16 if frame[0] == 0xFD else frame[5]
    return TlogGap(offset, end - p, f"msgid {msgid} with CRC_EXTRA {extra}, not {CRC_EXTRA[msgid]}",
                   "other_dialect", msgid, extra)


def gap_kind(head: bytes, length: int) -> str:
    """What a scan skipped, from its first 11 bytes ``head`` and its ``length``: one whole
    record ("corrupt": it ends where the next good record starts), a record cut by the
    next one ("truncated") or bytes that are no record ("garbage")."""
    if len(head) < 11 or head[8] not in (0xFD, 0xFE):
        return "garbage"
    rec = 8 + _frame_len(head, 8)
    if rec == length:
        return "corrupt"
    return "truncated" if rec > length and _unpack_t(head, 0)[0] <= TLOG_TIME_MAX_US else "garbage"


def resync_candidate(buf, q: int, avail: int, last_t: Optional[int], max_t: int) -> bool:
    """Where a scan may resume: a record at ``buf[q]`` whose timestamp is within the
    resync window of the last good record's and whose frame is CRC-verified."""
    t, end, _ = check_record(buf, q, avail, max_t)
    return t is not None and near(t, last_t) and split(buf[q + 8:end])[0].crc_status is CrcStatus.OK


def _skip_run(src: _Source, last_t: Optional[int], max_t: int) -> Optional[list]:
    """At a bad record: the run of whole records with bad frames up to the next good record
    (or the exact end of the file), each a plausible record whose timestamp is within the
    resync window of that good record's (of ``last_t`` at the end), as gaps; ``src.pos``
    then at the good record.  None (``src.pos`` unchanged) when the bytes are not such a run."""
    r, run = 0, []
    while True:
        avail = src.ensure(r + _MAX_RECORD)
        buf, p0 = src.buf, src.pos
        left = avail - r
        if left == 0:
            ref = last_t
            break
        t, _, reason = check_record(buf, p0 + r, left, max_t)
        if t is not None:
            ref = t
            break
        head = record_head(buf, p0 + r, left, max_t)
        if head is None:
            return None
        run.append((r, head, reason))
        r = head[1] - p0
    if not all(near(head[0], ref) for _, head, _ in run):
        return None
    off = src.offset
    gaps = [skipped_record(buf, p0 + ri, head[1], off + ri, reason) for ri, head, reason in run]
    src.pos = p0 + r
    return gaps


def _scan(src: _Source, last_t: Optional[int], max_t: int) -> bool:
    """Advance ``src.pos`` past a bad record to the next ``resync_candidate``, byte by byte
    from the next start marker on as pymavlink's parser does; False at EOF."""
    src.pos += 1
    while True:
        avail = src.ensure(_MAX_RECORD)
        if avail < 8 + 8:
            src.pos += avail
            return False
        buf, p = src.buf, src.pos
        hi = p + avail
        a = buf.find(b"\xfd", p + 8, hi)
        b = buf.find(b"\xfe", p + 8, hi)
        if a < 0 and b < 0:
            if src.eof:
                src.pos = hi
                return False
            src.pos = hi - 8  # keep the last 8 bytes: they may be a timestamp
            src.ensure(_MAX_RECORD + 8)
            continue
        k = b if a < 0 or (0 <= b < a) else a
        src.pos = k - 8
        avail = src.ensure(_MAX_RECORD)
        if resync_candidate(src.buf, src.pos, avail, last_t, max_t):
            return True
        src.pos += 1


class _Progress:
    __slots__ = ("records", "offset")

    def __init__(self):
        self.records = 0
        self.offset = 0  # end of the last good record


def _read(source, resync: bool, gaps: Optional[list], max_t: int, progress: _Progress) -> Iterator[tuple[int, bytes]]:
    if isinstance(source, (str, os.PathLike)):
        path = os.fspath(source)
        with open(path, "rb") as f:
            yield from _read_file(f, path, resync, gaps, max_t, progress)
    else:
        yield from _read_file(source, getattr(source, "name", None), resync, gaps, max_t, progress)


def _read_file(f, path, resync, gaps, max_t, progress: _Progress) -> Iterator[tuple[int, bytes]]:
    src = _Source(f)
    last_t: Optional[int] = None
    while True:
        avail = src.ensure(_MAX_RECORD)
        if avail == 0:
            return
        buf, p = src.buf, src.pos
        t, end, reason = check_record(buf, p, avail, max_t)
        if t is None:
            start = src.offset
            if resync:
                run = _skip_run(src, last_t, max_t)
                if run is not None:
                    gaps += run
                    continue
                head = bytes(src.buf[src.pos:src.pos + 11])
                if _scan(src, last_t, max_t):
                    length = src.offset - start
                    gaps.append(TlogGap(start, length, reason, gap_kind(head, length)))
                    continue
                if not reason.startswith("truncated"):
                    reason = f"{reason}; no valid record after it (scanned {src.offset - start} bytes)"
            raise TlogError(start, reason, path, progress.records)
        frame = buf[p + 8 : end]
        src.pos = end
        last_t = t
        progress.records += 1
        progress.offset = src.base + end
        yield t, frame


def iter_tlog(source: Union[PathLike, BinaryIO], *, max_time_us: int = TLOG_TIME_MAX_US) -> Iterator[tuple[int, bytes]]:
    """Yield ``(t_us, frame_bytes)`` for every record, in file order.

    Stops at the first record that is truncated or not a valid record: after
    yielding every record before it, raises ``TlogError(offset, reason)`` with
    the offset where that record starts.  A complete file ends normally (an
    empty file has no records).  ``t_us`` is returned as stored, link bits included.
    """
    return _read(source, False, None, max_time_us, _Progress())


class TlogReader:
    """Iterate a tlog's records and keep the error instead of raising it.

    After the loop, ``error`` is None for a complete file or the ``TlogError``
    that ended it; ``count`` is the number of records yielded and ``offset`` the
    end of the last one.  With ``resync=True`` a bad record does not end the
    loop: the reader skips whole records whose frames fail while the structure
    holds, else scans to the next record with a CRC-verified frame and a timestamp
    within three days of the last good one (the module's docstring), and lists what
    it skipped in ``gaps``; ``error`` is then only a truncated tail (or bytes with no
    record up to the end).
    """

    def __init__(self, source: Union[PathLike, BinaryIO], *, resync: bool = False,
                 max_time_us: int = TLOG_TIME_MAX_US):
        self.source = source
        self.resync = resync
        self.max_time_us = max_time_us
        self.error: Optional[TlogError] = None
        self.gaps: list[TlogGap] = []
        self.count = 0
        self.offset = 0

    def __iter__(self) -> Iterator[tuple[int, bytes]]:
        self.error, self.gaps, self.count, self.offset = None, [], 0, 0
        progress = _Progress()
        try:
            for t, frame in _read(self.source, self.resync, self.gaps, self.max_time_us, progress):
                self.count += 1
                self.offset = progress.offset
                yield t, frame
        except TlogError as exc:
            self.error = exc
