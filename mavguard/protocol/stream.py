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
* bytes before the first marker are garbage.

Garbage is counted (``garbage_bytes``) and dropped: it is not forwarded, since a
stream peer expects frames, and a datagram peer would only count it as garbage too.
"""

from __future__ import annotations

from typing import Mapping

from .crc import CRC_EXTRA
from .frames import Frame, GarbageReason, _probe, split

__all__ = ["StreamFramer", "MAX_FRAME"]

#: the longest MAVLink frame: v2 header 10 + payload 255 + CRC 2 + signature 13
MAX_FRAME = 280


class StreamFramer:
    """Reassemble MAVLink frames from a byte stream; one instance per connection."""

    __slots__ = ("_buf", "crc_extra", "frames", "garbage_bytes", "bytes_in")

    def __init__(self, crc_extra: Mapping[int, int] = CRC_EXTRA):
        self._buf = b""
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

    def feed(self, chunk: bytes) -> list[bytes]:
        """The frames completed by ``chunk`` (each as its own ``bytes``), in order."""
        self.bytes_in += len(chunk)
        data = self._buf + chunk if self._buf else bytes(chunk)
        if not data:
            return []
        items = split(data, self.crc_extra)
        out = []
        tail = b""
        last = len(items) - 1
        for i, it in enumerate(items):
            if type(it) is Frame:
                out.append(it.raw)
                continue
            if i == last:
                keep = self._tail_start(data, it.offset, it.end)
                if keep is not None:
                    self.garbage_bytes += keep - it.offset
                    tail = data[keep:]
                    continue
            self.garbage_bytes += it.end - it.offset
        self._buf = tail
        self.frames += len(out)
        return out

    def _tail_start(self, data: bytes, lo: int, n: int):
        """The first marker in the trailing garbage [lo, n) whose frame is only cut short
        (it may complete with the next chunk), or None."""
        table = self.crc_extra
        q = max(lo, n - MAX_FRAME)
        while q < n:
            a = data.find(b"\xfd", q, n)
            b = data.find(b"\xfe", q, n)
            if a < 0 and b < 0:
                return None
            q = b if a < 0 or (0 <= b < a) else a
            if _probe(data, q, n, table) is GarbageReason.TRUNCATED:
                return q
            q += 1
        return None
