"""What a killed recorder leaves: a subprocess records a deterministic stream and is killed.

SIGTERM: the subprocess's handler calls ``close()`` and raises ``SystemExit`` (the
common pattern; the recorders defer or hold what a raising handler could break),
and the file must be complete.  SIGKILL: nothing runs, and the file must hold, with
no garbage, at least every record the subprocess had flushed when it reported.
"""

from __future__ import annotations

import io
import os
import signal
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from mavguard.protocol import build_frame
from mavguard.recording import McapRecorder, Salvage, TlogReader, TlogWriter, iter_mcap_frames, iter_tlog

ROOT = Path(__file__).resolve().parents[2]
T0_US = 1_700_000_000_000_000

CHILD = r'''
import signal, struct, sys
from mavguard.protocol import build_frame
from mavguard.recording import McapRecorder, TlogWriter

fmt, path = sys.argv[1], sys.argv[2]
T0_US = 1_700_000_000_000_000
if fmt == "tlog":
    rec = TlogWriter(path, flush_records=37, flush_interval_s=0.01)
    write = lambda raw, i: rec.write(raw, T0_US + i)
else:
    rec = McapRecorder(path, chunk_size=4096, flush_interval_s=0.01, max_pending=64)
    write = lambda raw, i: rec.frame("vehicle_to_gcs", raw, (T0_US + i) * 1000)

def on_term(signum, frame):
    rec.close()
    raise SystemExit(0)

signal.signal(signal.SIGTERM, on_term)
i = 0
while True:
    payload = struct.pack("<Iffffff", i, i * 0.5, 0.0, 0.0, 0.0, 0.0, float(i % 7))
    write(build_frame(30, payload, sysid=1, compid=1, seq=i & 0xFF), i)
    i += 1
    if i % 1000 == 0:
        rec.flush()
        print(i, flush=True)
'''


def expected_frame(i: int) -> bytes:
    """The i-th frame the child writes (ATTITUDE carrying its index)."""
    payload = struct.pack("<Iffffff", i, i * 0.5, 0.0, 0.0, 0.0, 0.0, float(i % 7))
    return build_frame(30, payload, sysid=1, compid=1, seq=i & 0xFF)


def run_and_kill(tmp_path: Path, fmt: str, sig: int, after: int = 5000) -> tuple[Path, int]:
    """Start the child, wait until it has flushed ``after`` frames, send ``sig``.

    Returns the file and the last flushed count the child reported.
    """
    script = tmp_path / "child.py"
    script.write_text(CHILD)
    path = tmp_path / f"flight.{fmt}"
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    proc = subprocess.Popen([sys.executable, str(script), fmt, str(path)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=ROOT, env=env)
    reported = 0
    deadline = time.monotonic() + 60
    try:
        while reported < after:
            line = proc.stdout.readline()
            if not line:
                raise AssertionError(f"child died: {proc.stderr.read()}")
            reported = int(line)
            assert time.monotonic() < deadline, "child too slow"
        proc.send_signal(sig)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    for line in proc.stdout:  # flushed counts printed before the signal landed
        reported = max(reported, int(line))
    if sig == signal.SIGTERM:
        assert proc.returncode == 0, proc.stderr.read()
    else:
        assert proc.returncode == -signal.SIGKILL
    return path, reported


def _tlog_frames(path):
    reader = TlogReader(path)
    got = []
    for t, raw in reader:
        assert t == T0_US + len(got)
        got.append(raw)
    return got, reader.error


def _mcap_frames(path):
    salvage = Salvage(iter_mcap_frames(path))
    got = []
    for t, direction, raw in salvage:
        assert t == (T0_US + len(got)) * 1000 and direction == "vehicle_to_gcs"
        got.append(raw)
    return got, salvage.error


def _check_prefix(got: list, at_least: int) -> None:
    assert len(got) >= at_least
    for i in (0, 1, at_least // 2, at_least - 1, len(got) - 1):
        assert got[i] == expected_frame(i), i
    assert got == [expected_frame(i) for i in range(len(got))]


@pytest.mark.slow  # kills a recording subprocess
@pytest.mark.parametrize("after", [2000, 7000])
@pytest.mark.parametrize("fmt", ["tlog", "mcap"])
def test_sigterm_with_close_in_the_handler_leaves_a_complete_file(tmp_path, fmt, after):
    path, reported = run_and_kill(tmp_path, fmt, signal.SIGTERM, after)
    got, error = (_tlog_frames if fmt == "tlog" else _mcap_frames)(path)
    assert error is None, error
    _check_prefix(got, reported)


@pytest.mark.slow  # kills a recording subprocess
def test_sigkill_tlog_is_readable_up_to_the_last_flushed_record(tmp_path):
    path, reported = run_and_kill(tmp_path, "tlog", signal.SIGKILL)
    got, error = _tlog_frames(path)
    _check_prefix(got, reported)
    # one write() per batch of whole records: the file ends on a record boundary
    # (unless the kill landed inside that system call, then only the tail is torn)
    if error is not None:
        assert "truncated" in error.reason
        assert os.path.getsize(path) - error.offset < 8 + 280  # only the last record


@pytest.mark.slow  # kills a recording subprocess
def test_sigkill_mcap_is_readable_up_to_its_last_complete_chunk(tmp_path):
    path, reported = run_and_kill(tmp_path, "mcap", signal.SIGKILL)
    got, error = _mcap_frames(path)
    _check_prefix(got, reported)
    assert error is not None  # no footer: the writer never finished
    assert "without a footer" in error.reason or "truncated" in error.reason
    assert error.offset <= os.path.getsize(path)


@pytest.mark.parametrize("other_thread", [False, True], ids=["one-thread", "two-threads"])
@pytest.mark.parametrize("how", ["sigterm-close-exit", "sigint-keyboardinterrupt"])
@pytest.mark.parametrize("fmt", ["tlog", "mcap"])
def test_a_raising_handler_during_a_flush_neither_duplicates_nor_tears(tmp_path, fmt, how, other_thread):
    """A signal arrives while a flush is writing, and its handler raises: either a SIGTERM
    handler that closes the recorder and exits, or Python's default SIGINT handler
    (KeyboardInterrupt) with ``close()`` in a ``finally``.

    The recorders defer the handler until the flush has accounted for what it
    wrote; without that, the close that follows wrote the same bytes a second
    time (tlog) or finished a chunk holding half a message (MCAP).  With a second
    thread alive the kernel may hand the signal to it, which is why masking the
    signal in the main thread would not do.
    """
    stop = threading.Event()
    if other_thread:
        threading.Thread(target=stop.wait, daemon=True).start()

    class Signalling(io.BytesIO):
        armed = 3  # the third write to the file gets the signal

        def write(self, data):
            n = super().write(data)
            self.armed -= 1
            if self.armed == 0:
                os.kill(os.getpid(), signum)
            return n

    f = Signalling()
    if fmt == "tlog":
        rec = TlogWriter(f, flush_records=25, flush_interval_s=3600)
        write = lambda raw, i: rec.write(raw, T0_US + i)  # noqa: E731
    else:
        rec = McapRecorder(f, chunk_size=1024, flush_interval_s=3600, max_pending=25)
        write = lambda raw, i: rec.frame("vehicle_to_gcs", raw, (T0_US + i) * 1000)  # noqa: E731

    def on_term(signum, frame):
        rec.close()
        raise SystemExit(0)

    if how == "sigterm-close-exit":
        signum, handler, raised = signal.SIGTERM, on_term, SystemExit
    else:
        signum, handler, raised = signal.SIGINT, signal.default_int_handler, KeyboardInterrupt
    old = signal.signal(signum, handler)
    accepted = 0
    try:
        with pytest.raises(raised):
            try:
                for i in range(10_000):
                    write(expected_frame(i), i)
                    accepted += 1
            finally:
                rec.close()
    finally:
        signal.signal(signum, old)
        stop.set()
    assert rec.closed and 0 < accepted < 10_000
    path = tmp_path / f"x.{fmt}"
    path.write_bytes(f.getvalue())
    if fmt == "tlog":
        got = [raw for _, raw in iter_tlog(path)]
    else:
        got = [raw for _, _, raw in iter_mcap_frames(path)]  # complete: raises on no footer
    # every accepted frame exactly once (the one being written when the signal hit included)
    assert got == [expected_frame(i) for i in range(len(got))]
    assert accepted <= len(got) <= accepted + 1


def test_deferred_signals_run_their_real_handler_once_afterwards():
    from mavguard.recording._signals import signals_deferred

    calls = []
    old = signal.signal(signal.SIGTERM, lambda signum, frame: calls.append(signum))
    try:
        with signals_deferred():
            os.kill(os.getpid(), signal.SIGTERM)
            for _ in range(1000):  # give the interpreter every chance to run a handler
                pass
            assert calls == []
        assert calls == [signal.SIGTERM]
        assert signal.getsignal(signal.SIGTERM) is not None and calls == [signal.SIGTERM]
        os.kill(os.getpid(), signal.SIGTERM)  # the real handler is back
        for _ in range(1000):
            pass
        assert calls == [signal.SIGTERM, signal.SIGTERM]
    finally:
        signal.signal(signal.SIGTERM, old)
