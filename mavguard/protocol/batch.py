"""Many frames in one buffer at once: header fields as arrays, CRC checks and decoding vectorised.

A recording holds hundreds of thousands of frames; a replay reads the header of
each and decodes the few the guard needs.  ``FrameArray`` does that over numpy
arrays instead of one ``split`` per frame, with the same rules as ``frames.split``:

* a frame is valid when its start marker is 0xFD or 0xFE, its incompatibility flags
  hold no bit but signing, and its CRC (CRC-16/MCRF4XX over the header after the
  marker and the payload, then CRC_EXTRA) matches; a message id without a known
  CRC_EXTRA is handed to ``split`` itself, which decides for it;
* ``decode(sel, cls)`` gives the messages of frames ``sel`` as ``messages`` objects,
  MAVLink 2's zero-truncated payloads padded as ``Message.from_payload`` pads them (a
  class with its own ``from_payload``, PARAM_VALUE's and STATUSTEXT's strings, through it);
  ``records(sel, cls)`` the same fields as named tuples, for a reader that reads them by name.

It decides nothing about what the frames mean: that is the guard's.
"""

from __future__ import annotations

from collections import namedtuple
from itertools import repeat

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from .crc import CRC_EXTRA, TABLE
from .frames import Frame, split
from .messages import Message

__all__ = ["FrameArray", "PAD", "record_type"]

#: zero bytes the caller leaves after the data: header and payload gathers never leave the buffer
PAD = 320

# CRC_EXTRA by msgid (-1: unknown, the frame is checked by ``split``)
_EXTRA = np.full(1 << 16, -1, np.int16)
for _k, _x in CRC_EXTRA.items():
    _EXTRA[_k] = _x
_T8 = np.array(TABLE, dtype=np.uint16)
# two CRC steps at once: with crc c and bytes b0, b1 the result depends on c ^ (b0 | b1 << 8) only
_x = np.arange(1 << 16, dtype=np.uint32)
_c1 = (_x >> 8) ^ _T8[_x & 0xFF]
_T16 = ((_c1 >> 8) ^ _T8[_c1 & 0xFF]).astype(np.uint16)
del _x, _c1


_RECORDS: dict = {}


def record_type(cls):
    """A named tuple with the fields of the message class ``cls`` (in its wire order) and
    its ``MSG_ID`` and ``NAME``: what ``FrameArray.records`` makes."""
    r = _RECORDS.get(cls)
    if r is None:
        if cls.from_payload.__func__ is not Message.from_payload.__func__:
            raise TypeError(f"{cls.__name__} converts its fields (from_payload): decode it")
        r = namedtuple(f"{cls.__name__}Record", cls.__slots__)
        r.MSG_ID, r.NAME = cls.MSG_ID, cls.NAME
        _RECORDS[cls] = r
    return r


def rows(B: np.ndarray, start: np.ndarray, width: int) -> np.ndarray:
    """``B[s:s + width]`` for each s in ``start``, as the rows of a new array."""
    return sliding_window_view(B, width)[start]


class FrameArray:
    """Frames starting at byte offsets ``off`` of ``buf`` (``PAD`` zero bytes past the data)."""

    def __init__(self, buf, off: np.ndarray):
        self.buf = buf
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

    def __len__(self) -> int:
        return int(self.off.size)

    def take(self, n: int) -> None:
        """Keep the first ``n`` frames only."""
        for name in ("off", "v2", "marker_ok", "plen", "hl", "flags", "sysid", "compid", "seq", "msgid",
                     "length"):
            setattr(self, name, getattr(self, name)[:n])

    @property
    def known(self) -> np.ndarray:
        """The frames whose msgid has a CRC_EXTRA here (the others' CRC cannot be checked)."""
        mid = self.msgid
        return (mid < 1 << 16) & (_EXTRA[np.minimum(mid, (1 << 16) - 1)] >= 0)

    @property
    def signed(self) -> np.ndarray:
        return self.v2 & (self.flags & 1 == 1)

    def valid(self, sel: np.ndarray) -> np.ndarray:
        """For the frames ``sel``: exactly one frame by the protocol layer's rules (``split``)."""
        ok = self.marker_ok[sel] & ((self.flags[sel] & 0xFE) == 0)
        mid = self.msgid[sel]
        extra = np.where(mid < 1 << 16, _EXTRA[np.minimum(mid, (1 << 16) - 1)], -1)
        known = extra >= 0
        chk = np.flatnonzero(ok & known)
        ok[chk] = self._crc_ok(sel[chk], extra[chk])
        for k in np.flatnonzero(ok & ~known).tolist():  # another dialect: split decides (overlap rule)
            o = int(self.off[sel[k]])
            items = split(bytes(self.buf[o:o + int(self.length[sel[k]])]))
            ok[k] = len(items) == 1 and type(items[0]) is Frame
        return ok

    def _crc_ok(self, idx: np.ndarray, extra: np.ndarray) -> np.ndarray:
        """CRC-16/MCRF4XX with CRC_EXTRA of frames ``idx``, checked against the frames' own.

        Frames of one covered length and start parity go together: each step reads one
        little-endian word of every frame (from the buffer's even or odd uint16 view) and
        does two CRC steps with one gather from the 65536-entry table."""
        B, buf = self.B, self.buf
        covered = self.hl[idx] - 1 + self.plen[idx]  # after the marker to the end of the payload
        first = self.off[idx] + 1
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
            M = rows(words[kk & 1], first[g] >> 1, L >> 1)  # the words from bytes first, first + 1 on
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

    def decode(self, sel: np.ndarray, cls) -> list:
        """The payloads of frames ``sel`` decoded as ``cls`` (a ``messages.Message``)."""
        st = cls._STRUCT
        size = st.size
        if sel.size == 0:
            return []
        M = rows(self.B, self.off[sel] + self.hl[sel], size).copy()
        M[np.arange(size) >= self.plen[sel][:, None]] = 0  # MAVLink 2 truncation: pad
        data = M.tobytes()
        if cls.from_payload.__func__ is not Message.from_payload.__func__:  # its own (strings: to str)
            fp = cls.from_payload
            return [fp(data[k:k + size]) for k in range(0, len(data), size)]
        return [cls(*t) for t in st.iter_unpack(data)]

    def records(self, sel: np.ndarray, cls) -> list:
        """The payloads of frames ``sel`` as ``record_type(cls)`` named tuples: the fields
        ``decode`` gives, by the same struct, for a reader that only reads them by name
        (a tuple is made in a quarter of the time of the frozen dataclass)."""
        if sel.size == 0:
            return []
        st = cls._STRUCT
        size = st.size
        M = rows(self.B, self.off[sel] + self.hl[sel], size).copy()
        M[np.arange(size) >= self.plen[sel][:, None]] = 0  # MAVLink 2 truncation: pad
        return list(map(tuple.__new__, repeat(record_type(cls)), st.iter_unpack(M.tobytes())))

    def frame(self, k: int) -> bytes:
        o = int(self.off[k])
        return bytes(self.buf[o:o + int(self.length[k])])

    def frames(self, sel: np.ndarray) -> list:
        """``frame(k)`` for each k in ``sel``."""
        buf = self.buf
        return [bytes(buf[o:o + n]) for o, n in zip(self.off[sel].tolist(), self.length[sel].tolist())]
