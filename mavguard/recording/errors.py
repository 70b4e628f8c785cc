"""Read errors that say where a recording broke, and a wrapper that keeps reading to it.

Every reader in this package follows one rule: it yields every good record it can
read, in order, and *then* raises a ``RecordingError`` whose ``offset`` is the byte
offset in the file where the readable part ends (the start of the first record it
could not read) and whose ``reason`` says why.  A file that is complete and valid
ends the iteration normally.

Callers who want "analyse what is readable, then say where the file broke" without
a ``try`` around the loop wrap the iterator in ``Salvage``::

    reader = Salvage(iter_tlog(path))
    for t_us, frame in reader:
        ...
    if reader.error is not None:
        print(f"{path}: stopped at byte {reader.error.offset}: {reader.error.reason}")
"""

from __future__ import annotations

from typing import Generic, Iterable, Iterator, Optional, TypeVar

__all__ = ["RecordingError", "TlogError", "McapReadError", "Salvage"]

T = TypeVar("T")


class RecordingError(Exception):
    """A recording could not be read past ``offset`` (bytes from the start of the file)."""

    def __init__(self, offset: int, reason: str, path: Optional[str] = None, records: int = 0):
        self.offset = offset
        self.reason = reason
        self.path = path
        #: how many good records were yielded before the error
        self.records = records
        where = f"{path}: " if path else ""
        super().__init__(f"{where}stopped at byte offset {offset} after {records} records: {reason}")


class TlogError(RecordingError):
    """A ``.tlog`` is truncated or corrupt at ``offset``."""


class McapReadError(RecordingError):
    """An MCAP file is truncated, corrupt, or not MCAP, at ``offset``."""


class Salvage(Generic[T]):
    """Iterate a reader, swallowing its ``RecordingError`` into ``.error``.

    ``count`` is the number of items yielded.  Any other exception propagates.
    Iterate once: the wrapped iterator is consumed.
    """

    def __init__(self, records: Iterable[T]):
        self._records = records
        self.error: Optional[RecordingError] = None
        self.count = 0

    def __iter__(self) -> Iterator[T]:
        try:
            for item in self._records:
                self.count += 1
                yield item
        except RecordingError as exc:
            self.error = exc
