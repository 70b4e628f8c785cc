"""Defer the shutdown signals' Python handlers while a recorder flushes.

A Python signal handler runs in the main thread between any two bytecodes.  A
handler that raises (``sys.exit`` in a SIGTERM handler, the default
KeyboardInterrupt on SIGINT) in the middle of a flush would leave the recorder
with bytes on disk that it still counts as pending (written a second time by
the close that follows) or with half a record inside the mcap writer.

So, around a flush, SIGINT / SIGTERM / SIGHUP get a stand-in handler that only
notes the signal; afterwards the real handlers are put back and called for what
was noted, in order -- when the recorder is consistent again.  Masking the
signals (``pthread_sigmask``) is not enough: it only covers the calling thread,
and a process-directed signal taken by any other thread (asyncio's executor,
for one) still runs the Python handler in the main thread.

Details:

- a handler that is a Python callable (yours, ``signal.default_int_handler``,
  asyncio's no-op whose real work goes through the wakeup fd, which keeps
  working) is called directly with ``(signum, None)``;
- ``SIG_DFL`` is re-raised with ``signal.raise_signal`` after the real handler is
  back (the default action happens, just a flush later); ``SIG_IGN`` stays ignored;
- a handler installed outside Python (``getsignal`` gives None) is left alone;
- outside the main thread nothing is done: no Python handler can run there.

Cost: a dozen ``signal.signal`` calls per flush (a batch of records), about ten
microseconds; nothing per record.
"""

from __future__ import annotations

import signal
import threading
from abc import ABC, abstractmethod
from contextlib import contextmanager

__all__ = ["signals_deferred", "DeferredClose"]

_SIGNALS = tuple(s for s in (getattr(signal, n, None) for n in ("SIGINT", "SIGTERM", "SIGHUP"))
                 if s is not None)


@contextmanager
def signals_deferred():
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught: list[int] = []

    def note(signum, frame):
        caught.append(signum)

    saved = []
    try:
        for s in _SIGNALS:
            old = signal.getsignal(s)
            if old is None or old is signal.SIG_IGN:
                continue
            signal.signal(s, note)
            saved.append((s, old))
        yield
    finally:
        for s, old in saved:
            signal.signal(s, old)
        handlers = dict(saved)
        for signum in caught:
            handler = handlers[signum]
            if callable(handler):
                handler(signum, None)
            elif handler == signal.SIG_DFL:
                signal.raise_signal(signum)


class DeferredClose(ABC):
    """The close both recorders share: safe to call from a signal handler.

    A writing method marks itself busy (``self._busy = True``, then ``_done()`` in its
    ``finally``); a ``close`` that a handler calls meanwhile is deferred to that
    ``_done``, so the file always ends at a record boundary (and a handler that then
    raises still gets the close).  Subclasses write their ending in ``_finish``.
    """

    _closed = False
    _busy = False
    _close_pending = False

    def _done(self) -> None:
        self._busy = False
        if self._close_pending:
            self._close_now()

    def close(self) -> None:
        """Write everything out and close; idempotent, and safe from a signal handler."""
        if self._closed:
            return
        if self._busy:
            self._close_pending = True
            return
        self._close_now()

    def _close_now(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._close_pending = False
        self._finish()

    @abstractmethod
    def _finish(self) -> None:
        """Write the ending and close the file (the flags are already set)."""

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()
