"""The forwarding loop: the product's heartbeat.

One thread owns both sockets and does, per datagram, only this::

    GCS -> vehicle:  split, for a setpoint ask the compensate stage (a look-up unless
                     compensating), send (the original bytes object when nothing was
                     replaced), queue what the stages need
    vehicle -> GCS:  send first, then split and queue what the stages need

Everything else -- decoding, the estimator, alerts, recording, status -- runs in the
*stages* (``guard.py``), off the hot path.  Two ways to run them (``pipeline``):

* ``"inline"`` (default): in the forwarding thread, but only once the link has been
  quiet for ``idle_gap`` (200 us) -- so a burst of telemetry is forwarded before the
  estimator starts -- or when a telemetry sample has waited ``sample_defer`` (300 us;
  the estimate and its correction must not lag), or any entry ``max_defer`` (2 ms).  A
  datagram that arrives while a stage runs (an estimator step: ~0.2-0.3 ms, at 50 Hz
  about 1 % of the time) waits for it.
* ``"thread"``: a worker thread takes the queued entries in batches
  (``queue.SimpleQueue``).  CPython's GIL still serialises the two threads, so a
  datagram that arrives during a step waits for the interpreter's switch interval
  (lowered to ``switch_interval``, 200 us, for this process) and every queued entry
  costs a thread wake-up in the hot path.

In both, at most ``max_queue`` entries wait (beyond: dropped, counted, the vehicles go
fail-open) and every telemetry sample is estimated on, in arrival order.
docs/proxy.md has the measurements behind the default.  Frames the stages originate
(STATUSTEXT, rate requests) are put in ``guard.outbox`` and sent by this loop, so
only this thread touches the sockets.
"""

from __future__ import annotations

import os
import queue
import select
import sys
import threading
from typing import Optional

from mavguard.protocol.frames import Frame, join, split
from mavguard.protocol.messages import LocalPositionNed

from .clock import now as clock_now, now_us, seconds
from .events import SETPOINT_IDS, GcsDatagram, Setpoint, VehicleDatagram
from .guard import GUARD_INTEREST, VEHICLE, Guard

__all__ = ["Forwarder", "StopFlag", "PIPELINES"]

PIPELINES = ("thread", "inline")
_MSG_LPN = LocalPositionNed.MSG_ID
_STOP = object()


class StopFlag:
    """Set from a signal handler or another thread; the loop ends within one poll."""

    def __init__(self):
        self.reason: Optional[str] = None

    def set(self, reason: str) -> None:
        if self.reason is None:
            self.reason = reason

    def __bool__(self) -> bool:
        return self.reason is not None


class Forwarder:
    def __init__(self, gcs, vehicle, guard: Guard, compensate=None, *, pipeline: str = "inline",
                 recording: bool = False, max_queue: int = 20000, switch_interval: float = 2e-4,
                 tick_interval: float = 0.1, batch: int = 64, idle_gap: float = 2e-4,
                 max_defer: float = 2e-3, sample_defer: float = 3e-4):
        if pipeline not in PIPELINES:
            raise ValueError(f"pipeline must be one of {PIPELINES}")
        self.gcs = gcs
        self.vehicle = vehicle
        self.guard = guard
        self.compensate = compensate
        self.pipeline = pipeline
        self.recording = recording
        self.max_queue = max_queue
        self.switch_interval = switch_interval
        self.tick_interval = tick_interval
        self.batch = batch
        self.idle_gap = idle_gap
        self.max_defer = max_defer
        self.sample_defer = sample_defer
        self._inline_first = 0.0
        self._sample_at: Optional[float] = None
        self.longest_gap = 0.0  # wall s: the longest the loop was away from its sockets  # a telemetry sample waits for the estimator since
        self.frames_gcs = 0
        self.frames_vehicle = 0
        self.datagrams_gcs = 0
        self.datagrams_vehicle = 0
        self.garbage_bytes = 0
        self.rewritten = 0
        self.sent_guard_vehicle = 0
        self.sent_guard_gcs = 0
        self.entries_dropped = 0
        self._inline: list = []
        self._q: "queue.SimpleQueue" = queue.SimpleQueue()
        self._worker: Optional[threading.Thread] = None
        self._worker_error: Optional[BaseException] = None
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        self._woken = False
        guard.connect(self._wake, self.stats)

    @property
    def wakeup_fd(self) -> int:
        """A descriptor whose write wakes the loop (``signal.set_wakeup_fd``)."""
        return self._wake_w

    # -- helpers --------------------------------------------------------------------
    def _wake(self) -> None:
        if not self._woken:
            self._woken = True
            try:
                os.write(self._wake_w, b"\0")
            except (BlockingIOError, OSError):
                pass

    def stats(self) -> dict:
        return {"frames_gcs_to_vehicle": self.frames_gcs, "frames_vehicle_to_gcs": self.frames_vehicle,
                "datagrams_gcs_to_vehicle": self.datagrams_gcs,
                "datagrams_vehicle_to_gcs": self.datagrams_vehicle,
                "setpoints_rewritten": self.rewritten, "garbage_bytes": self.garbage_bytes,
                "guard_frames_to_vehicle": self.sent_guard_vehicle, "guard_frames_to_gcs": self.sent_guard_gcs,
                "entries_dropped": self.entries_dropped,
                "gcs_link": self.gcs.counters(), "vehicle_link": self.vehicle.counters()}

    def _enqueue(self, entry) -> None:
        if self.pipeline == "inline":
            if not self._inline:
                self._inline_first = entry.wall
            self._inline.append(entry)
            return
        q = self._q
        if q.qsize() >= self.max_queue:
            self.entries_dropped += 1
            self.guard.overload(True)
            return
        q.put(entry)

    # -- the hot path -------------------------------------------------------------------
    def _from_gcs(self) -> None:
        us = now_us()
        now = seconds(us)
        t_ns = us * 1000
        transform = self.compensate.transform if self.compensate is not None and self.compensate.enabled else None
        send = self.vehicle.send
        recording = self.recording
        recv = self.gcs.recv_one
        for _ in range(self.batch):
            data = recv()
            if data is None:
                break
            items = split(data)
            sps = None
            n = 0
            for it in items:
                if type(it) is Frame:
                    n += 1
                    if it.msgid in SETPOINT_IDS:
                        sp = Setpoint(it)
                        if transform is not None:
                            sp.new = transform(sp, now)
                        if sps is None:
                            sps = []
                        sps.append(sp)
                else:
                    self.garbage_bytes += it.end - it.offset
            repl = None if sps is None else {sp.frame: sp.new for sp in sps if sp.new is not None}
            if not repl:
                send(data)
            else:
                send(join(items, repl))
                self.rewritten += len(repl)
            self.frames_gcs += n
            self.datagrams_gcs += 1
            if sps is not None or recording:
                self._enqueue(GcsDatagram(now, t_ns, items, sps or []))

    def _from_vehicle(self) -> None:
        us = now_us()
        now = seconds(us)
        t_ns = us * 1000
        send = self.gcs.send
        recording = self.recording
        interest = GUARD_INTEREST
        recv = self.vehicle.recv_one
        for _ in range(self.batch):
            data = recv()
            if data is None:
                break
            send(data)
            items = split(data)
            want = recording
            n = 0
            for it in items:
                if type(it) is Frame:
                    n += 1
                    mid = it.msgid
                    if mid in interest:
                        want = True
                        if mid == _MSG_LPN and self._sample_at is None:
                            self._sample_at = now
                else:
                    self.garbage_bytes += it.end - it.offset
            self.frames_vehicle += n
            self.datagrams_vehicle += 1
            if want:
                self._enqueue(VehicleDatagram(now, t_ns, items))

    def _flush_outbox(self) -> None:
        box = self.guard.outbox
        while box:
            direction, data = box.popleft()
            if direction == VEHICLE:
                self.vehicle.send(data)
                self.sent_guard_vehicle += 1
            else:
                self.gcs.send(data)
                self.sent_guard_gcs += 1

    # -- the stages' thread -------------------------------------------------------------
    def _work(self) -> None:
        g = self.guard
        q = self._q
        next_tick = clock_now() + self.tick_interval
        try:
            while True:
                now = clock_now()
                deadline = g.next_deadline()
                until = next_tick if deadline is None else min(next_tick, deadline)
                try:
                    first = q.get(timeout=max(0.0, until - now))
                except queue.Empty:
                    first = None
                batch = []
                stop = first is _STOP
                if first is not None and not stop:
                    batch.append(first)
                    while len(batch) < 4096:
                        try:
                            e = q.get_nowait()
                        except queue.Empty:
                            break
                        if e is _STOP:
                            stop = True
                            break
                        batch.append(e)
                if batch:
                    g.process(batch)
                    if g.overloaded and q.qsize() < self.max_queue // 2:
                        g.overload(False)
                now = clock_now()
                if not batch:
                    g.idle(now)
                if now >= next_tick:
                    next_tick = now + self.tick_interval
                    g.tick(now)
                if stop:
                    return
        except BaseException as exc:  # the link stays up; the stages are gone: fail-open everything
            self._worker_error = exc
            g.overload(True)
            g.log({"event": "stages_crashed", "error": repr(exc)})

    # -- the loop ------------------------------------------------------------------------
    def run(self, stop: StopFlag, duration: Optional[float] = None) -> str:
        g = self.guard
        start = clock_now()
        end = None if duration is None else start + duration
        gfd, vfd, wfd = self.gcs.fileno(), self.vehicle.fileno(), self._wake_r
        fds = [vfd, gfd, wfd]
        inline = self.pipeline == "inline"
        old_switch = sys.getswitchinterval()
        if not inline:
            sys.setswitchinterval(self.switch_interval)
            self._worker = threading.Thread(target=self._work, name="mavguard-stages", daemon=True)
            self._worker.start()
        next_tick = start + self.tick_interval
        from_gcs, from_vehicle = self._from_gcs, self._from_vehicle
        gap, defer, sdefer = self.idle_gap, self.max_defer, self.sample_defer
        last_rx = t_back = start
        _select = select.select
        try:
            while not stop:
                now = clock_now()
                if end is not None and now >= end:
                    stop.set("duration")
                    break
                if inline:
                    if self._inline:
                        # the stages wait for a quiet moment (a burst passes first), at most ``defer``,
                        # or ``sdefer`` when a telemetry sample waits for the estimator
                        due = min(last_rx + gap, self._inline_first + defer)
                        if self._sample_at is not None:
                            due = min(due, self._sample_at + sdefer)
                        timeout = max(0.0, due - now)
                    else:
                        dl = g.next_deadline()
                        timeout = max(0.0, (next_tick if dl is None else min(next_tick, dl)) - now)
                else:
                    timeout = 0.2
                if now - t_back > self.longest_gap:
                    self.longest_gap = now - t_back  # select return -> next select: the loop's work
                try:
                    ready, _, _ = _select(fds, (), (), timeout)
                except InterruptedError:
                    continue
                t_back = clock_now()
                if ready:
                    for fd in ready:
                        if fd == vfd:
                            from_vehicle()
                        elif fd == gfd:
                            from_gcs()
                        else:
                            self._woken = False
                            try:
                                while os.read(wfd, 4096):
                                    pass
                            except (BlockingIOError, OSError):
                                pass
                    last_rx = clock_now()
                if g.outbox:
                    self._flush_outbox()
                if inline:
                    now = clock_now()
                    pending = self._inline
                    sa = self._sample_at
                    if pending and (now - last_rx >= gap or now - self._inline_first >= defer
                                    or (sa is not None and now - sa >= sdefer) or len(pending) >= 512):
                        self._inline = []
                        self._sample_at = None
                        g.process(pending)
                    elif not pending:
                        g.idle(now)
                    if now >= next_tick:
                        next_tick = now + self.tick_interval
                        g.tick(now)
                    if g.outbox:
                        self._flush_outbox()
        finally:
            self._shutdown(inline)
            sys.setswitchinterval(old_switch)
        return stop.reason or "stopped"

    def _shutdown(self, inline: bool) -> None:
        g = self.guard
        if inline:
            if self._inline:
                batch, self._inline = self._inline, []
                g.process(batch)
        elif self._worker is not None:
            self._q.put(_STOP)
            self._worker.join(timeout=10.0)
        if g.outbox:
            self._flush_outbox()

    def close(self) -> None:
        for fd in (self._wake_r, self._wake_w):
            try:
                os.close(fd)
            except OSError:
                pass
