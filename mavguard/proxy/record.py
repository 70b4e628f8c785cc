"""Record: the flight to MCAP (``--record``) and to a tlog (``--tlog``).

MCAP (``mavguard.recording.McapRecorder``, channels in ``recording/schemas.py``):

* every raw frame on its own channel per direction: ``/mavlink/gcs_to_vehicle`` (as
  the GCS sent it), ``/mavlink/vehicle_to_gcs``, ``/mavlink/forwarded_to_vehicle`` (a
  rewritten setpoint; its MCAP sequence is the one of the GCS frame it replaced),
  ``/mavlink/guard_to_vehicle`` and ``/mavlink/guard_to_gcs`` (what the guard
  originated); non-frame bytes go to ``/guard/garbage``;
* decoded JSON channels: ``/guard/state`` (every LOCAL_POSITION_NED, with the
  attitude), ``/guard/reference`` (every GCS setpoint as the vehicle interprets it),
  ``/guard/forwarded`` (what was sent in its place), ``/guard/flag``,
  ``/guard/estimate`` (F_hat, u_c), ``/guard/residuals`` (e_p, x_tilde, r, bounds,
  sigma) per estimator step, ``/guard/status`` (each status period) and
  ``/guard/events`` (alerts).  All carry ``t_vehicle`` and ``sysid``.
* the model in force: the "mavguard" metadata record holds the configuration's
  (``model``, ``config_explicit``: the keys the user set), each vehicle's model as the
  guard applied it is a ``model`` event on ``/guard/events`` and a "mavguard.model"
  metadata record (sysid, t_vehicle, the JSON of every value and its source), and each
  ``/guard/status`` carries it per vehicle.

tlog (``mavguard.recording.TlogWriter``): every frame in arrival order, the link
number in the two low bits of the timestamp (MAVProxy's convention, ``msg._link`` in
pymavlink).  Links 0 and 3 are the vehicle link as it was flown, as docs/recording.md
recommends; 1 and 2 hold what a tlog of the vehicle link alone would lose:

    0  received from the vehicle (forwarded to the GCS unchanged)
    3  sent to the vehicle: the GCS's frames as forwarded (a rewritten setpoint in its
       forwarded form) and the guard's own frames (rate requests)
    1  the GCS's original of a rewritten setpoint, just before its link-3 form: the
       trusted reference, for a replay (not sent to the vehicle)
    2  frames the guard sent to the GCS (STATUSTEXT alerts)

Both files are closed by ``done`` (the daemon calls it on SIGINT/SIGTERM) and are
flushed every tick, so a kill loses at most a fraction of a second.
"""

from __future__ import annotations

import json
from typing import Optional

from mavguard.protocol.frames import Frame

from . import channels
from .clock import us_of
from .guard import GCS, _json_default, _nan_to_none

__all__ = ["RecordStage", "LINK_FROM_VEHICLE", "LINK_ORIGINAL", "LINK_TO_GCS", "LINK_TO_VEHICLE"]

LINK_FROM_VEHICLE, LINK_ORIGINAL, LINK_TO_GCS, LINK_TO_VEHICLE = 0, 1, 2, 3


class RecordStage:
    def __init__(self, mcap_path: Optional[str] = None, tlog_path: Optional[str] = None,
                 metadata: Optional[dict] = None, estimators=None):
        from mavguard.recording import Direction, McapRecorder, TlogWriter  # mcap: slow, only to record

        self.D = Direction
        self.mcap = McapRecorder(mcap_path, metadata=metadata) if mcap_path else None
        try:
            self.tlog = TlogWriter(tlog_path) if tlog_path else None
        except BaseException:
            if self.mcap is not None:
                self.mcap.close()
            raise
        self.estimators = estimators  # detect.Estimators: the flag channel says the engine's mode
        self.guard = None
        self.tlog_records = 0
        self.failed: Optional[str] = None
        self._final_counts: dict = {}

    def attach(self, guard) -> None:
        self.guard = guard

    def _ns(self, wall: float) -> int:
        return us_of(wall) * 1000  # the guard's clock is in epoch microseconds (clock.py)

    # -- raw frames --------------------------------------------------------------------
    def _raw(self, direction: int, dg) -> None:
        mc, tl = self.mcap, self.tlog
        t_ns, items = dg.t_ns, dg.items
        replaced = None
        if direction == GCS and dg.setpoints:
            replaced = {sp.frame: sp.new for sp in dg.setpoints if sp.new is not None}
        D = self.D
        dname = D.GCS_TO_VEHICLE if direction == GCS else D.VEHICLE_TO_GCS
        link = LINK_TO_VEHICLE if direction == GCS else LINK_FROM_VEHICLE
        t_us = t_ns // 1000
        for item in items:
            if type(item) is Frame:
                new = replaced.get(item) if replaced else None
                if mc is not None:
                    if new is None:
                        mc.frame(dname, item, t_ns)
                    else:
                        mc.rewrite(item, new, t_ns)
                if tl is not None:
                    if new is None:
                        tl.write(item, t_us, link=link)
                    else:
                        tl.write(item, t_us, link=LINK_ORIGINAL)
                        tl.write(new, t_us, link=LINK_TO_VEHICLE)
                        self.tlog_records += 1
                    self.tlog_records += 1
            elif mc is not None:
                mc.garbage(dname, item.raw, t_ns, item.reason.value)

    def _guard_frame(self, direction: int, data: bytes, t_ns: int) -> None:
        if self.mcap is not None:
            self.mcap.frame(self.D.GUARD_TO_GCS if direction == GCS else self.D.GUARD_TO_VEHICLE, data, t_ns)
        if self.tlog is not None:
            self.tlog.write(data, t_ns // 1000, link=LINK_TO_GCS if direction == GCS else LINK_TO_VEHICLE)
            self.tlog_records += 1

    # -- decoded channels ------------------------------------------------------------------
    def _state(self, v, msg, wall: float) -> None:
        if self.mcap is not None:
            doc, t = channels.state(v, msg)
            self.mcap.record("/guard/state", doc, self._ns(wall), t)

    def _reference(self, v, sp, ref, wall: float) -> None:
        if self.mcap is not None:
            doc, t = channels.reference(v, sp, ref, wall)
            self.mcap.record("/guard/reference", doc, self._ns(wall), t)

    def _forwarded(self, v, sp, wall: float) -> None:
        if self.mcap is not None:
            doc, t = channels.forwarded(v, sp, wall)
            self.mcap.record("/guard/forwarded", doc, self._ns(wall), t)

    def _estimate(self, v, out, smp) -> None:
        mc = self.mcap
        if mc is None:
            return
        now = self.guard.clock()
        t_ns = self._ns(now)
        docs, t = channels.estimate(v, out, smp, now, None if self.estimators is None else self.estimators.get(v.sysid))
        for topic, doc in docs:
            mc.record(topic, doc, t_ns, t)

    def _status(self, doc: dict) -> None:
        if self.mcap is not None:
            self.mcap.record("/guard/status", doc)

    def _event(self, ev: dict) -> None:
        if self.mcap is not None:
            doc, t = channels.event(ev)
            self.mcap.record("/guard/events", doc, None, t)
            if ev["event"] == "model" and ev.get("model") is not None:
                self.mcap.metadata("mavguard.model", {
                    "sysid": ev.get("sysid"), "t_vehicle": ev.get("t_vehicle"),
                    "structure": ev.get("structure"),
                    "model": json.dumps(_nan_to_none(ev["model"]), default=_json_default)})

    # -- housekeeping ----------------------------------------------------------------------
    def _tick(self, now: float) -> None:
        if self.tlog is not None:
            self.tlog.flush()
        if self.mcap is not None:
            self.mcap.flush()

    # -- hooks: an I/O error (a full disk) stops recording, never the forwarding -----------
    def _io_error(self, exc: OSError) -> None:
        if self.failed is not None:
            return
        self.failed = f"{type(exc).__name__}: {exc.strerror or exc}"
        for rec in (self.mcap, self.tlog):
            try:
                if rec is not None:
                    rec.close()
            except Exception:  # noqa: BLE001 - already failing
                pass
        self.mcap = self.tlog = None
        if self.guard is not None:
            self.guard.event("recording_failed", f"mavguard: recording stopped: {self.failed}"[:150],
                             "error", statustext=True)

    def _call(self, fn, *args) -> None:
        if self.mcap is None and self.tlog is None:
            return
        try:
            fn(*args)
        except OSError as exc:
            self._io_error(exc)

    def raw(self, *a):
        self._call(self._raw, *a)

    def guard_frame(self, *a):
        self._call(self._guard_frame, *a)

    def state(self, *a):
        self._call(self._state, *a)

    def reference(self, *a):
        self._call(self._reference, *a)

    def forwarded(self, *a):
        self._call(self._forwarded, *a)

    def estimate(self, *a):
        self._call(self._estimate, *a)

    def status(self, *a):
        self._call(self._status, *a)

    def event(self, *a):
        self._call(self._event, *a)

    def tick(self, *a):
        self._call(self._tick, *a)

    def counts(self) -> dict:
        out = dict(self._final_counts)
        if self.mcap is not None:
            c = dict(self.mcap.counts)
            out["mcap"] = {"path": self.mcap.path, "messages": sum(c.values()), "counts": c,
                           "dropped": self.mcap.dropped}
        if self.tlog is not None:
            out["tlog"] = {"path": self.tlog.path, "records": self.tlog.records, "dropped": self.tlog.dropped}
        return out

    def done(self) -> None:
        try:
            if self.mcap is not None:
                self.mcap.close()
        finally:
            if self.tlog is not None:
                self.tlog.close()
        if self.failed:
            self._final_counts["failed"] = self.failed
