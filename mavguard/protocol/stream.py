"""Cut a byte stream (TCP, serial) into MAVLink frames, resynchronising on garbage.

UDP carries whole frames per datagram (``frames.split`` relies on it); a stream does
not: one ``recv`` may end in the middle of a frame, a serial line may lose or corrupt
bytes.  ``StreamFramer.feed(chunk)`` returns the whole frames the stream holds so far,
one ``bytes`` object per frame, and keeps the unfinished tail for the next chunk.

The rules are ``split``'s (frames.py), applied to the buffered bytes:

* a candidate at a 0xFD/0xFE marker whose CRC is bad (known msgid) or whose incompat
  flags carry an unknown bit is not a frame: its first byte is garbage and the scan
  resumes at the next byte (resynchronisation; a stray marker never swallows the
  frames behind it);
* a candidate that runs past the end of what was received is kept, not discarded,
  until the bytes that complete it arrive (at most one frame, 280 bytes, is held);
  a frame found inside those bytes goes out at once only if its CRC verifies (one
  with an unknown msgid may be the held frame's payload: it waits);
* bytes before the first marker are garbage.

Garbage is counted (``garbage_bytes``) and dropped: it is not forwarded, since a
stream peer expects frames, and a datagram peer would only count it as garbage too.
"""

from __future__ import annotations

from typing import Mapping

from .crc import CRC_EXTRA
from .frames import CrcStatus, Frame, GarbageReason, _probe, split

__all__ = ["StreamFramer", "MAX_FRAME"]

#: the longest MAVLink frame: v2 header 10 + payload 255 + CRC 2 + signature 13
MAX_FRAME = 280


class StreamFramer:
    """Reassemble MAVLink frames from a byte stream; one instance per connection."""

    __slots__ = ("_buf", "_skip", "crc_extra", "frames", "garbage_bytes", "bytes_in")

    def __init__(self, crc_extra: Mapping[int, int] = CRC_EXTRA):
        self._buf = b""
        self._skip = 0  # frames of the held bytes ending at or before this were emitted already
        self.crc_extra = crc_extra
        self.frames = 0
        self.garbage_bytes = 0
        self.bytes_in = 0

    @property
    def pending(self) -> int:
        """Bytes held for a frame not yet complete."""
        return len(self._buf)

    def reset(self) -> None:
        """Forget a partial frame (the connection was closed and reopened)."""
        self._buf = b""
        self._skip = 0

    def feed(self, chunk: bytes) -> list[bytes]:
        """The frames completed by ``chunk`` (each as its own ``bytes``), in order."""
        self.bytes_in += len(chunk)
        data = self._buf + chunk if self._buf else bytes(chunk)
        if not data:
            return []
        n = len(data)
        items = split(data, self.crc_extra)
        hold = self._hold_from(data, items)
        skip = self._skip
        out = []
        emitted_end = 0
        for it in items:
            if it.offset >= hold:
                # inside the span of a frame still arriving: only a CRC-verified frame goes
                # now (an unverifiable one may be that frame's payload); the rest waits
                if type(it) is Frame and it.crc_status is CrcStatus.OK and it.end > skip:
                    out.append(it.raw)
                    emitted_end = it.end
                continue
            if type(it) is Frame:
                if it.end > skip:
                    out.append(it.raw)
            else:
                self.garbage_bytes += min(it.end, hold) - it.offset
        if hold < n:
            self._buf = data[hold:]
            self._skip = max(emitted_end, skip) - hold if max(emitted_end, skip) > hold else 0
        else:
            self._buf = b""
            self._skip = 0
        self.frames += len(out)
        return out

    def _hold_from(self, data: bytes, items) -> int:
        """The first marker, in the garbage of the last MAX_FRAME bytes, whose frame is only
        cut short (it may complete with the next chunk); ``len(data)`` if none."""
        n = len(data)
        table = self.crc_extra
        lo = n - MAX_FRAME
        for it in items:
            if type(it) is Frame or it.end <= lo:
                continue
            q = max(it.offset, lo)
            hi = it.end
            while q < hi:
                a = data.find(b"\xfd", q, hi)
                b = data.find(b"\xfe", q, hi)
                if a < 0 and b < 0:
                    break
                q = b if a < 0 or (0 <= b < a) else a
                if _probe(data, q, n, table) is GarbageReason.TRUNCATED:
                    return q
                q += 1
        return n
