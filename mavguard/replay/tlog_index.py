"""A tlog indexed at once: the records chained by their lengths, checked with numpy, and
read past bad records the way ``recording.tlog.TlogReader(resync=True)`` reads them.

The clean path is one pass: the records chained from the start (a Python loop over
the length bytes), every frame checked at once (``protocol.batch.FrameArray.valid``).
Where that pass finds a bad record, the reader's rules decide, with the same helpers:

1. a run of bad records, each a plausible record (timestamp, start marker, a frame that
   fits) whose timestamp is within the resync window (``RESYNC_WINDOW_US``, pymavlink's
   3 days) of the good record after the run (of the last good one at the file's end), is
   skipped record by record: another dialect's frames, or corrupted ones;
2. any other bad record: a scan from its next byte for a start marker whose 8
   preceding bytes are a timestamp within the resync window of the last good record's
   and whose frame is CRC-verified (``resync_candidate``); the pass goes on from there;
3. no such record to the end: the reading stops there, with the reader's reason.

``tests/replay/test_reader.py`` checks the two readings agree record for record.
"""

from __future__ import annotations

import numpy as np

from ..protocol.batch import PAD, FrameArray
from ..recording.tlog import (
    _MAX_RECORD,
    TLOG_TIME_MAX_US,
    TlogGap,
    check_record,
    gap_kind,
    near,
    resync_candidate,
    skipped_record,
)

__all__ = ["FileChanged", "read_index"]


class FileChanged(Exception):
    """The file's size changed while it was read."""


def _chain(buf, p: int, n: int) -> tuple[list, int]:
    """The records from ``p`` on, as far as their lengths chain (their frames are checked
    after): their starts, and where the chain stopped (``n`` at the file's end)."""
    starts = []
    app = starts.append
    lim = n - 11  # a record's length needs its first 11 bytes
    while p <= lim:
        m = buf[p + 8]
        if m == 0xFD:
            q = p + (33 if buf[p + 10] & 1 else 20) + buf[p + 9]  # signed: 13 more bytes
        elif m == 0xFE:
            q = p + 16 + buf[p + 9]
        else:
            break
        if q > n:
            break
        app(p)
        p = q
    return starts, p


def _timestamps(B: np.ndarray, S: np.ndarray) -> np.ndarray:
    ts = np.zeros(S.size, np.uint64)
    for k in range(8):
        ts = ts << np.uint64(8) | B[S + k].astype(np.uint64)
    return ts


def _segment(buf, n: int, p: int, last_t, gaps: list):
    """One stretch of records from ``p``, checked at once: (the frames, their timestamps,
    which to keep, where a scan must start or None, the last good timestamp).  A run of
    bad records that ``TlogReader(resync=True)`` skips whole (``_skip_run``: each a
    plausible record within the resync window of the good record after it) is skipped
    here too; the first bad record that is not in such a run ends the stretch."""
    starts, stop = _chain(buf, p, n)
    S = np.array(starts, dtype=np.int64)
    fr = FrameArray(buf, S + 8)
    ts = _timestamps(fr.B, S)
    good = (ts <= np.uint64(TLOG_TIME_MAX_US)) & fr.valid(np.arange(S.size))
    keep = good.copy()
    bad = np.flatnonzero(~good).tolist()
    R = S.size
    i = 0
    while i < len(bad):
        a = b = bad[i]
        while i + 1 < len(bad) and bad[i + 1] == b + 1:
            i += 1
            b += 1
        i += 1
        g = b + 1
        if g < R:
            ref = int(ts[g])
        elif stop == n:
            ref = int(ts[a - 1]) if a else last_t
        else:
            R = a  # the run reaches the chain's break: scan from its first record
            break
        run = [int(t) for t in ts[a:g].tolist()]
        if not all(t <= TLOG_TIME_MAX_US and near(t, ref) for t in run):
            R = a
            break
        for k in range(a, g):
            o = int(S[k])
            _, _, reason = check_record(buf, o, n - o, TLOG_TIME_MAX_US)
            gaps.append(skipped_record(buf, o, o + 8 + int(fr.length[k]), o, reason))
    kept = np.flatnonzero(keep[:R])
    if kept.size:
        last_t = int(ts[kept[-1]])
    scan_at = int(S[R]) if R < S.size else (stop if stop < n else None)
    return fr, ts, kept, scan_at, last_t


def _scan(buf, n: int, p: int, last_t) -> int:
    """From a bad record at ``p``: the next ``resync_candidate``, byte by byte from the next
    start marker on (``TlogReader``'s scan, on the whole file in memory), or -1."""
    q = p + 1
    while q + 16 <= n:
        a = buf.find(b"\xfd", q + 8, n)
        b = buf.find(b"\xfe", q + 8, n)
        if a < 0 and b < 0:
            return -1
        q = (b if a < 0 or (0 <= b < a) else a) - 8
        if resync_candidate(buf, q, min(n - q, _MAX_RECORD), last_t, TLOG_TIME_MAX_US):
            return q
        q += 1
    return -1


def read_index(path: str, n: int):
    """The tlog's good records, read the way ``TlogReader(resync=True)`` reads them: (the
    frames, their timestamps, the gaps skipped (``TlogGap``), and (reason, offset) where no
    record follows to the end, or None).  ``FileChanged`` if the file is not ``n`` bytes."""
    buf = bytearray(n + PAD)
    with open(path, "rb") as f:
        got = f.readinto(memoryview(buf)[:n])
    if got != n:
        raise FileChanged(path)
    gaps: list = []
    parts = []
    error = None
    p, last_t = 0, None
    while True:
        fr, ts, kept, scan_at, last_t = _segment(buf, n, p, last_t, gaps)
        parts.append((fr, ts, kept))
        if scan_at is None:
            break
        t, _, reason = check_record(buf, scan_at, n - scan_at, TLOG_TIME_MAX_US)
        if t is not None:  # the reader would read on: the index missed a rule
            raise AssertionError(f"tlog record at {scan_at}: the reader reads it, the index did not")
        q = _scan(buf, n, scan_at, last_t)
        if q < 0:
            if not reason.startswith("truncated"):
                reason = f"{reason}; no valid record after it (scanned {n - scan_at} bytes)"
            error = (reason, scan_at)
            break
        head = bytes(buf[scan_at:min(scan_at + 11, n)])
        gaps.append(TlogGap(scan_at, q - scan_at, reason, gap_kind(head, q - scan_at)))
        p = q
    if len(parts) == 1 and parts[0][2].size == len(parts[0][0]):
        return parts[0][0], parts[0][1], gaps, error  # a clean file: the one pass's arrays
    S = np.concatenate([f.off[k] for f, _, k in parts])
    return FrameArray(buf, S), np.concatenate([t[k] for _, t, k in parts]), gaps, error


