"""MCAP recordings of a guarded flight: ``McapRecorder`` and its readers.

The channel set, encodings and schemas are in ``schemas.py``.  Times: every MCAP
message's log_time and publish_time is the wall clock (``time.time_ns()``) at
which mavguard received or produced it, in integer nanoseconds, so raw frames
and decoded samples interleave correctly in Foxglove; the vehicle's clock is in
the JSON (``t_vehicle``).

Durability.  The file is chunked (zstd by default); a chunk is written when it
reaches ``chunk_size`` bytes or ``flush_interval_s`` after the last flush
(checked on every ``frame``/``record``), on ``flush()`` and on ``close()``.
``close()`` writes the summary and footer; it is idempotent and may be called
from a signal handler (see ``close``).  What a kill leaves:

- SIGINT/SIGTERM with ``close()`` in the handler (a ``signal.signal`` handler,
  raising ``SystemExit`` or not, or asyncio's ``loop.add_signal_handler``), or
  a KeyboardInterrupt that reaches a ``close()`` in a ``finally``: a complete file.
- SIGKILL, crash: a file without summary or footer whose complete chunks are all
  readable; the messages since the last flush (at most ``flush_interval_s`` of
  traffic or one chunk) are lost, and a chunk caught half-written ends the
  readable part.  ``iter_mcap_*`` read such a file up to its last complete
  record and then raise ``McapReadError`` with the offset; the mcap library's
  ``NonSeekingReader`` also reads it (and raises ``EndOfFile`` at the cut),
  while its seeking reader (``make_reader`` on a file) fails at once, looking
  for a footer.

Reading.  ``iter_mcap_messages`` first walks the file's records in order
(validating chunk CRCs) to find where the readable part ends, then yields the
messages before that point in log-time order (ties in file order), merging
chunks by their time ranges so memory stays bounded by the chunks that overlap
in time.  If the walk stopped early it then raises ``McapReadError(offset,
reason)``: the offset is the start of the first record it could not read.
"""

from __future__ import annotations

import heapq
import json
import os
import struct
import time
from typing import Any, BinaryIO, Callable, Iterable, Iterator, Mapping, Optional, Union

from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, Footer, Message, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer

from mavguard.protocol import Frame

from ._signals import DeferredClose, signals_deferred
from .jsonenc import dumps as _dumps
from .errors import McapReadError
from .schemas import (
    DEFAULT_DIALECT,
    FRAME_SCHEMA_ENCODING,
    FRAME_SCHEMA_NAME,
    FRAME_TOPICS,
    JSON_ENCODING,
    JSON_SCHEMA_ENCODING,
    MAVLINK_ENCODING,
    REQUIRED,
    SCHEMA_NAMES,
    SCHEMAS,
    TOPIC_DIRECTIONS,
    Direction,
)

__all__ = [
    "McapRecorder",
    "iter_mcap_messages",
    "iter_mcap_frames",
    "iter_mcap_records",
]

_MAGIC = b"\x89MCAP0\r\n"
_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
_U32 = 0xFFFFFFFF
_FORWARDED = Direction.FORWARDED_TO_VEHICLE.value

PathLike = Union[str, "os.PathLike[str]"]


# --- JSON -----------------------------------------------------------------------




# --- writing --------------------------------------------------------------------

class McapRecorder(DeferredClose):
    """Record raw frames and decoded guard data to one MCAP file.

    ``target`` is a path (created, truncated) or a binary stream (never closed).
    ``metadata`` (str -> str) is stored as an MCAP Metadata record named
    ``mavguard``.  Not thread-safe.

    Messages are queued in memory (one list append per call) and handed to the
    mcap writer in batches (at each flush, or every ``max_pending`` messages)
    with the SIGINT/SIGTERM/SIGHUP handlers deferred, so a signal handler that
    calls ``close()`` -- and then raises ``SystemExit`` or not -- never finds the
    writer half-way through a message.  ``chunk_size`` bounds a chunk's uncompressed bytes.
    """

    def __init__(
        self,
        target: Union[PathLike, BinaryIO],
        *,
        chunk_size: int = 256 * 1024,
        compression: str = "zstd",
        flush_interval_s: float = 0.5,
        max_pending: int = 4096,
        dialect: str = DEFAULT_DIALECT,
        metadata: Optional[Mapping[str, str]] = None,
        fsync: bool = False,
    ):
        if compression not in _COMPRESSION:
            raise ValueError(f"compression must be one of {sorted(_COMPRESSION)}")
        if chunk_size < 1024:
            raise ValueError("chunk_size below 1 KiB makes every message its own chunk")
        if isinstance(target, (str, os.PathLike)):
            self._file = open(target, "wb")
            self._owns = True
        else:
            self._file = target
            self._owns = False
        self.path = os.fspath(target) if self._owns else getattr(target, "name", None)
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=_COMPRESSION[compression])
        self._writer.start(profile="", library=f"mavguard; {LIBRARY_IDENTIFIER}")
        # Writer.flush (close the chunk in progress) is in recent mcap releases;
        # without it chunks close by size only, and flush() just flushes the stream.
        self._can_flush = hasattr(self._writer, "flush")
        frame_schema = self._writer.register_schema(
            FRAME_SCHEMA_NAME, FRAME_SCHEMA_ENCODING, dialect.encode())
        self._frame_channels: dict[str, int] = {}
        for direction in Direction:
            self._frame_channels[direction.value] = self._writer.register_channel(
                direction.topic, MAVLINK_ENCODING, frame_schema,
                {"direction": direction.value, "content": "one MAVLink v1/v2 frame per message, as on the wire"})
        self._json_channels: dict[str, int] = {}
        schema_ids: dict[str, int] = {}
        for topic, schema in SCHEMAS.items():
            name = SCHEMA_NAMES[topic]
            if name not in schema_ids:
                schema_ids[name] = self._writer.register_schema(
                    name, JSON_SCHEMA_ENCODING, json.dumps(schema, indent=1).encode())
            self._json_channels[topic] = self._writer.register_channel(topic, JSON_ENCODING, schema_ids[name])
        if metadata:
            self._writer.add_metadata("mavguard", {str(k): str(v) for k, v in metadata.items()})
        self._flush_interval = flush_interval_s
        self._max_pending = max_pending
        self._fsync = fsync
        self._pending: list[tuple[int, int, bytes, int]] = []
        self._seq: dict[int, int] = {}
        self._last_flush = time.monotonic()
        self._poisoned = False
        #: messages accepted per topic; calls refused after close
        self.counts: dict[str, int] = {t: 0 for t in (*FRAME_TOPICS.values(), *SCHEMAS)}
        self.dropped = 0

    # --- the two entry points --------------------------------------------------
    def frame(self, direction: Union[str, Direction], raw, t_ns: Optional[int] = None, *,
              replaces: Optional[int] = None) -> Optional[int]:
        """Record one raw frame (``bytes`` or ``protocol.Frame``) on ``direction``'s channel.

        Returns the message's MCAP ``sequence`` (per channel, from 1).  For
        ``forwarded_to_vehicle`` pass ``replaces=`` the sequence that the original
        GCS frame got; it becomes this message's sequence.  ``t_ns`` defaults to
        now.  After ``close`` the frame is dropped (counted in ``dropped``) and
        None is returned.
        """
        if self._closed:
            self.dropped += 1
            return None
        channel = self._frame_channels.get(direction)
        if channel is None:
            raise ValueError(f"unknown direction {direction!r}; one of {sorted(self._frame_channels)}")
        data = raw.raw if type(raw) is Frame else bytes(raw)
        n = len(data)
        if n < 8 or data[0] not in (0xFD, 0xFE):
            raise ValueError(f"not a MAVLink frame ({n} bytes, starting {data[:3].hex()})")
        if t_ns is None:
            t_ns = time.time_ns()
        if replaces is not None:
            if direction != _FORWARDED:
                raise ValueError("replaces= is only for forwarded_to_vehicle frames")
            seq = replaces & _U32
        else:
            seq = self._seq[channel] = (self._seq.get(channel, 0) + 1) & _U32
        self._busy = True
        try:
            self._pending.append((channel, t_ns, data, seq))
            self.counts[FRAME_TOPICS[direction]] += 1
            self._maybe_flush()
        finally:
            self._done()
        return seq

    def record(self, topic: str, payload: Mapping[str, Any], t_ns: Optional[int] = None,
               vehicle_time_s: Optional[float] = None) -> bool:
        """Record one decoded sample as JSON on ``topic`` (a key of ``schemas.SCHEMAS``).

        Checks the topic and that the payload has the schema's required keys
        (values are not validated).  ``vehicle_time_s`` is stored as
        ``t_vehicle``.  numpy arrays and scalars are converted; NaN/inf become
        null.  Returns False (and counts ``dropped``) after ``close``.
        """
        if self._closed:
            self.dropped += 1
            return False
        channel = self._json_channels.get(topic)
        if channel is None:
            raise ValueError(f"unknown topic {topic!r}; one of {sorted(self._json_channels)}")
        if not isinstance(payload, Mapping):
            raise TypeError(f"{topic}: payload must be a mapping, not {type(payload).__name__}")
        missing = [k for k in REQUIRED[topic] if k not in payload]
        if missing:
            raise ValueError(f"{topic}: payload lacks required keys {sorted(missing)}")
        if vehicle_time_s is not None:
            payload = {**payload, "t_vehicle": vehicle_time_s}
        data = _dumps(payload)
        if t_ns is None:
            t_ns = time.time_ns()
        seq = self._seq[channel] = (self._seq.get(channel, 0) + 1) & _U32
        self._busy = True
        try:
            self._pending.append((channel, t_ns, data, seq))
            self.counts[topic] += 1
            self._maybe_flush()
        finally:
            self._done()
        return True

    # --- conveniences -------------------------------------------------------------
    def rewrite(self, original, forwarded, t_ns: Optional[int] = None) -> Optional[int]:
        """A GCS frame and the frame forwarded in its place, both with the same log time."""
        if t_ns is None:
            t_ns = time.time_ns()
        seq = self.frame(Direction.GCS_TO_VEHICLE, original, t_ns)
        if seq is not None:
            self.frame(Direction.FORWARDED_TO_VEHICLE, forwarded, t_ns, replaces=seq)
        return seq

    def garbage(self, direction: Union[str, Direction], raw: bytes, t_ns: Optional[int] = None,
                reason: Optional[str] = None) -> bool:
        """Non-frame bytes seen (and forwarded) on ``direction``, to ``/guard/garbage``."""
        data = bytes(raw)
        return self.record("/guard/garbage", {
            "direction": str(Direction(direction)), "reason": reason, "length": len(data),
            "hex": data.hex()}, t_ns)

    def event(self, text: str, severity: int = 6, kind: str = "info", t_ns: Optional[int] = None,
              vehicle_time_s: Optional[float] = None) -> bool:
        """An alert / warning / restart to ``/guard/events`` (severity: MAV_SEVERITY)."""
        return self.record("/guard/events", {"severity": severity, "kind": kind, "text": text},
                           t_ns, vehicle_time_s)

    # --- flushing -----------------------------------------------------------------
    def _maybe_flush(self) -> None:
        if time.monotonic() - self._last_flush >= self._flush_interval:
            with signals_deferred():
                self._flush_now()
        elif len(self._pending) >= self._max_pending:
            with signals_deferred():
                self._drain()

    def _drain(self) -> None:
        """Hand the queued messages to the mcap writer (which closes chunks by size)."""
        pending, self._pending = self._pending, []
        add = self._writer.add_message
        try:
            for channel, t_ns, data, seq in pending:
                add(channel, t_ns, data, t_ns, seq)
        except BaseException:
            # Interrupted inside the writer (not by a deferred shutdown handler:
            # MemoryError, another signal's handler, ...): its chunk may hold half
            # a record.  Never finish this file; close keeps the complete chunks.
            self._poisoned = True
            raise

    def _flush_now(self) -> None:
        self._drain()
        if self._can_flush:
            self._writer.flush()
        self._file.flush()
        if self._fsync:
            _fsync(self._file)
        self._last_flush = time.monotonic()

    def flush(self) -> None:
        """Close the chunk in progress and write it out now (call it from a periodic timer)."""
        if self._closed or self._busy or self._poisoned:
            return
        self._busy = True
        try:
            with signals_deferred():
                self._flush_now()
        finally:
            self._done()

    # close(): DeferredClose; from a signal handler that interrupted ``frame``/``record``
    # it is deferred to the end of that call.  If the writer itself was interrupted by an
    # exception, the file is closed without a footer and keeps every complete chunk.
    def _finish(self) -> None:
        try:
            if not self._poisoned:
                with signals_deferred():
                    self._drain()
                    self._writer.finish()
        finally:
            try:
                self._file.flush()
                if self._fsync:
                    _fsync(self._file)
            finally:
                if self._owns:
                    self._file.close()

    def metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Store an MCAP Metadata record (e.g. the gains or scenario in use)."""
        if self._closed or self._busy or self._poisoned:
            return
        with signals_deferred():
            self._writer.add_metadata(name, {str(k): str(v) for k, v in data.items()})


def _fsync(f) -> None:
    try:
        os.fsync(f.fileno())
    except (AttributeError, OSError, ValueError):
        pass  # not a real file


# --- reading --------------------------------------------------------------------


class _Walk:
    """What the record walk found: schemas, channels, chunk positions, where it stopped."""

    def __init__(self):
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        #: (message_start_time, offset, channel ids) of every good chunk, in file order
        self.chunks: list[tuple[int, int, frozenset]] = []
        #: top-level (unchunked) messages: (offset, Message)
        self.loose: list[tuple[int, Message]] = []
        self.error: Optional[tuple[int, str]] = None


def _opname(opcode: int) -> str:
    try:
        return Opcode(opcode).name
    except ValueError:
        return f"unknown opcode 0x{opcode:02x}"


def _why(f, pos: int, size: int, exc: BaseException) -> str:
    """Explain why the record at ``pos`` could not be read."""
    if pos >= size:
        return "file ends without a footer (the writer did not finish: killed or crashed?)"
    if size - pos < 9:
        return f"truncated record header ({size - pos} of 9 bytes)"
    f.seek(pos)
    opcode, length = struct.unpack("<BQ", f.read(9))
    if pos + 9 + length > size:
        return (f"truncated {_opname(opcode)} record: needs {9 + length} bytes, "
                f"{size - pos} left")
    return f"corrupt {_opname(opcode)} record: {type(exc).__name__}: {exc}"


def _walk(path: str) -> _Walk:
    out = _Walk()
    size = os.path.getsize(path)
    with open(path, "rb") as f, open(path, "rb") as peek:
        head = f.read(8)
        if head != _MAGIC:
            if not head:
                out.error = (0, "not an MCAP file: empty")
            elif _MAGIC.startswith(head):
                out.error = (0, f"truncated MCAP magic ({len(head)} of 8 bytes)")
            else:
                out.error = (0, f"not an MCAP file: bad magic {head.hex()}")
            return out
        f.seek(0)
        records = StreamReader(f, emit_chunks=True, validate_crcs=True, record_size_limit=size).records
        pos = 8
        footer = False
        while True:
            try:
                rec = next(records)
            except StopIteration:
                return out
            except Exception as exc:  # EndOfFile, InvalidMagic, struct.error, a decompressor's ...
                if footer:
                    out.error = (pos, f"missing or bad trailing magic after the footer ({size - pos} "
                                      f"of 8 bytes): {type(exc).__name__}")
                else:
                    out.error = (pos, _why(peek, pos, size, exc))
                return out
            if isinstance(rec, Chunk):
                try:
                    inner = breakup_chunk(rec, validate_crc=True)
                except Exception as exc:
                    out.error = (pos, f"corrupt CHUNK record: {type(exc).__name__}: {exc}")
                    return out
                ids = set()
                for r in inner:
                    if isinstance(r, Message):
                        if r.channel_id not in out.channels:
                            out.error = (pos, f"CHUNK holds a message on unknown channel {r.channel_id}")
                            return out
                        ids.add(r.channel_id)
                    else:
                        _register(out, r)
                if ids:
                    out.chunks.append((rec.message_start_time, pos, frozenset(ids)))
            elif isinstance(rec, Message):
                if rec.channel_id not in out.channels:
                    out.error = (pos, f"message on unknown channel {rec.channel_id}")
                    return out
                out.loose.append((pos, rec))
            elif isinstance(rec, Footer):
                footer = True  # the generator reads the trailing magic next, then stops
            else:
                _register(out, rec)
            pos = f.tell()


def _register(out: _Walk, rec) -> None:
    if isinstance(rec, Schema):
        out.schemas[rec.id] = rec
    elif isinstance(rec, Channel):
        out.channels[rec.id] = rec


def _read_chunk(f, offset: int) -> list[Message]:
    f.seek(offset)
    chunk = next(StreamReader(f, skip_magic=True, emit_chunks=True).records)
    return [r for r in breakup_chunk(chunk) if isinstance(r, Message)]


def _iter(path: str, select: Callable[[Channel], bool], file_order: bool = False) -> Iterator[tuple[Channel, Message]]:
    walk = _walk(path)
    keep = {cid for cid, ch in walk.channels.items() if select(ch)}
    if file_order:
        yield from _iter_file_order(path, walk, keep)
        return
    heap: list = []
    for start, offset, ids in walk.chunks:
        if ids & keep:
            heap.append((start, offset, -1, None))
    for offset, msg in walk.loose:
        if msg.channel_id in keep:
            heap.append((msg.log_time, offset, 0, msg))
    heapq.heapify(heap)
    channels = walk.channels
    yielded = 0
    with open(path, "rb") as f:
        while heap:
            t, offset, index, msg = heapq.heappop(heap)
            if index < 0:
                for i, m in enumerate(_read_chunk(f, offset)):
                    if m.channel_id in keep:
                        heapq.heappush(heap, (m.log_time, offset, i, m))
                continue
            yielded += 1
            yield channels[msg.channel_id], msg
    if walk.error is not None:
        raise McapReadError(walk.error[0], walk.error[1], path, yielded)


def _iter_file_order(path: str, walk, keep: set) -> Iterator[tuple[Channel, Message]]:
    """Messages in the order they were written: chunk by chunk, and within a chunk."""
    items = [(offset, None) for _, offset, ids in walk.chunks if ids & keep]
    items += [(offset, msg) for offset, msg in walk.loose if msg.channel_id in keep]
    items.sort(key=lambda it: it[0])
    channels = walk.channels
    yielded = 0
    with open(path, "rb") as f:
        for offset, msg in items:
            if msg is not None:
                yielded += 1
                yield channels[msg.channel_id], msg
                continue
            for m in _read_chunk(f, offset):
                if m.channel_id in keep:
                    yielded += 1
                    yield channels[m.channel_id], m
    if walk.error is not None:
        raise McapReadError(walk.error[0], walk.error[1], path, yielded)


def _topic_set(topics: Optional[Iterable[str]]) -> Optional[set]:
    if topics is None:
        return None
    return {topics} if isinstance(topics, str) else set(topics)


def iter_mcap_messages(path: PathLike, topics: Optional[Iterable[str]] = None,
                       file_order: bool = False) -> Iterator[tuple[Channel, Message]]:
    """Yield ``(channel, message)`` (mcap record objects) of every channel, in log-time order
    (``file_order``: in the order they were written, which is the order the guard
    handled them; a frame the guard sends is stamped when it is sent, which can be
    later than frames received before it and handled after it).

    ``topics`` restricts the topics.  After the last readable message, raises
    ``McapReadError(offset, reason)`` if the file is truncated, corrupt or not
    MCAP.  ``message.sequence`` links a forwarded frame to the one it replaced.
    """
    wanted = _topic_set(topics)
    return _iter(os.fspath(path), lambda ch: wanted is None or ch.topic in wanted, file_order)


def iter_mcap_frames(path: PathLike) -> Iterator[tuple[int, str, bytes]]:
    """Yield ``(t_ns, direction, raw_frame)`` of every raw-frame channel, in log-time order.

    ``direction`` is e.g. ``"gcs_to_vehicle"`` (see ``schemas.Direction``).
    Raises ``McapReadError`` after the last readable frame of a broken file.
    """
    for channel, msg in _iter(os.fspath(path), lambda ch: ch.message_encoding == MAVLINK_ENCODING):
        direction = TOPIC_DIRECTIONS.get(channel.topic) or channel.metadata.get("direction", channel.topic)
        yield msg.log_time, direction, msg.data


def iter_mcap_records(path: PathLike, topics: Optional[Iterable[str]] = None) -> Iterator[tuple[str, int, dict]]:
    """Yield ``(topic, t_ns, payload)`` of the JSON channels, in log-time order.

    ``topics`` restricts the topics (raw-frame topics are never yielded here;
    use ``iter_mcap_frames``).  Raises ``McapReadError`` after the last
    readable record of a broken file.
    """
    wanted = _topic_set(topics)
    select = lambda ch: ch.message_encoding == JSON_ENCODING and (wanted is None or ch.topic in wanted)  # noqa: E731
    for channel, msg in _iter(os.fspath(path), select):
        yield channel.topic, msg.log_time, json.loads(msg.data)
