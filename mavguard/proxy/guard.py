"""The guard's event stream: the typed events of the forwarding loop, dispatched to stages.

The forwarding loop (``loop.py``) sends every datagram first and then hands what it
saw to ``Guard.process`` as typed events (``events.py``: ``GcsDatagram``,
``VehicleDatagram``; in arrival order, both directions on one queue); a replay's
reader (``replay/reader.py``) makes the same events from a file, so the same code
makes every decision live and offline.  ``Guard`` decodes the few message ids the
stages need (``VEHICLE_INTEREST``; setpoints once, in ``events.Setpoint``), keeps
the per-vehicle state (``vehicle.py``) and calls the stages' hooks, mitmproxy style:
each stage is a small class whose methods are named after the hooks it handles, and
keeps what it needs per vehicle itself.

Hooks (all optional; ``v`` is a ``VehicleState``, ``wall`` the guard-clock time at
which the loop received the datagram):

    vehicle_created(v)                       a new sysid was seen
    heartbeat(v, msg, wall)                  HEARTBEAT from the vehicle's autopilot
    command_ack(v, msg, wall)                COMMAND_ACK from the vehicle
    param_value(v, msg, wall)                PARAM_VALUE from the vehicle's autopilot (asked for or not)
    reboot(v)                                the vehicle's clock went back: it rebooted
    state(v, msg, wall)                      every LOCAL_POSITION_NED
    sample(v, sample)                        the newest LOCAL_POSITION_NED, to estimate on
    estimate(v, out, sample)                 after the engine stepped (``Output``)
    reference(v, sp, ref, wall)              a GCS setpoint (``Setpoint``) to this vehicle, its reference
    forwarded(v, sp, wall)                   ... and what the vehicle was sent in its place (``sp.sent()``)
    guard_setpoint(v, msg, wall)             a setpoint the guard sent itself (a correction refresh)
    echo(v, msg, wall)                       POSITION_TARGET_LOCAL_NED from the vehicle's autopilot
    raw(direction, datagram)                 every datagram (only while recording)
    guard_frame(direction, data, t_ns)       a frame the guard originated (only while recording)
    event(ev)                                an alert / warning / state change (dict)
    status(doc)                              the periodic status (dict)
    describe(v, doc)                         add the stage's per-vehicle figures to a summary
    tick(now)                                periodic
    done()                                   shutdown: close files

The hot path has one hook of its own, called before the GCS datagram is sent:
``CompensateStage.transform(setpoint, now) -> bytes | None``.

Stages never touch sockets: frames the guard originates go through ``send`` into an
outbox that the forwarding loop drains (``connect`` gives the guard the loop's
wake-up and link counters).
"""

from __future__ import annotations

import json
import sys
import threading
from collections import deque
from dataclasses import dataclass
from typing import Callable, Optional

from mavguard.protocol.build import encode_message
from mavguard.protocol.errors import ProtocolError
from mavguard.protocol.frames import Frame
from mavguard.protocol.globalpos import GLOBAL_DECODERS, GlobalPositionInt, GpsGlobalOrigin, HomePosition, decode_global
from mavguard.protocol.messages import (Attitude, CommandAck, Heartbeat, LocalPositionNed, ParamValue,
                                       PositionTargetLocalNed, decode)
from mavguard.protocol.signing import Signer, Verdict, Verifier

from .autopilot import AUTOPILOT_INVALID, MAV_TYPE_GCS, SetpointContext, reference_holds
from .clock import now as clock_now
from .clock import us_of
from .events import GcsDatagram, GuardSetpoint, Telemetry, VehicleDatagram
from .geodesy import VehicleGeo
from .vehicle import AttitudeSample, VehicleState

__all__ = ["GCS", "VEHICLE", "Guard", "GuardOptions", "Sample", "HOOKS", "VEHICLE_INTEREST", "GUARD_INTEREST",
           "ECHO_IDS"]

# directions
GCS = 0
VEHICLE = 1

MSG_HEARTBEAT = Heartbeat.MSG_ID
MSG_ATTITUDE = Attitude.MSG_ID
MSG_LPN = LocalPositionNed.MSG_ID
MSG_ACK = CommandAck.MSG_ID
MSG_PARAM_VALUE = ParamValue.MSG_ID
#: the vehicle's geodetic anchors, for global and relative setpoints (``geodesy.VehicleGeo``)
GEO_IDS = frozenset((GlobalPositionInt.MSG_ID, GpsGlobalOrigin.MSG_ID, HomePosition.MSG_ID))
#: message ids from the vehicle that the stages need even without recording
VEHICLE_INTEREST = frozenset((MSG_HEARTBEAT, MSG_ATTITUDE, MSG_LPN, MSG_ACK, MSG_PARAM_VALUE))
#: the vehicle's echo of the target it flies (``echo.EchoStage``)
ECHO_IDS = frozenset((PositionTargetLocalNed.MSG_ID,))
#: ... and what the guard also reads, live and in a replay: the anchors a global setpoint is
#: converted with, and the echo
GUARD_INTEREST = VEHICLE_INTEREST | GEO_IDS | ECHO_IDS
# Commands after whose acceptance the vehicle may no longer track setpoints (it lands,
# returns, takes off, changes mode, starts a mission, disarms): the estimator pauses until
# the next HEARTBEAT shows the mode, instead of reading up to 1 s of a landing as an attack.
# (MAV_CMD_*; SET_MODE's own id, 11, is what ArduPilot's GCS_MAVLINK::handle_set_mode acks.)
MODE_COMMANDS = {11: "SET_MODE", 20: "NAV_RETURN_TO_LAUNCH", 21: "NAV_LAND", 22: "NAV_TAKEOFF",
                 176: "DO_SET_MODE", 300: "MISSION_START", 400: "COMPONENT_ARM_DISARM"}
MAV_RESULT_ACCEPTED, MAV_RESULT_IN_PROGRESS = 0, 5

HOOKS = ("vehicle_created", "heartbeat", "command_ack", "param_value", "reboot", "state", "sample", "estimate", "reference",
         "forwarded", "guard_setpoint", "echo", "raw", "guard_frame", "event", "status", "describe", "tick", "done")

MAX_VEHICLES = 32

SEVERITY = {"emergency": 0, "alert": 1, "critical": 2, "error": 3, "warning": 4, "notice": 5,
            "info": 6, "debug": 7}


@dataclass
class GuardOptions:
    mode: str = "monitor"  # monitor | compensate
    signing_key: Optional[bytes] = None
    signing_timestamp: int = 0  # the first signing timestamp (a restart: above the stored one, linksec.py)
    sysid: int = 255  # identity of the frames the guard sends to the vehicle
    compid: int = 191  # MAV_COMP_ID_ONBOARD_COMPUTER; to the GCS: (vehicle sysid, compid)
    request_rates: bool = True
    max_behind: float = 0.1  # vehicle s: samples older than this when processed, for as long -> fail-open
    stall: float = 0.25  # wall s: the estimator busy this long on one batch -> fail-open
    ref_timeout: float = 1.0  # vehicle s without a setpoint: the reference stopped
    attitude_wait: float = 0.002  # wall s to wait for the ATTITUDE of a sample's time
    recover_after: float = 1.0  # wall s of healthy estimation before compensation resumes
    alert_interval: float = 1.0  # wall s between STATUSTEXTs (burst of 3)
    status_interval: float = 1.0  # wall s between status lines (0: none)


@dataclass(slots=True)
class Sample:
    """One LOCAL_POSITION_NED to estimate on, with what held when it arrived."""

    t: float
    p: tuple
    v: tuple
    wall: float
    ref: object  # Reference or None
    ref_t: Optional[float]
    attitude: Optional[tuple] = None  # (roll, pitch, yaw, p, q, r) at t
    att_t: Optional[float] = None  # time of the ATTITUDE sample used


class Guard:
    """The stages' shared context (vehicles, identity, outbox) and the hook dispatcher."""

    def __init__(self, options: GuardOptions, stages: list, *, recording: bool = False,
                 log: Optional[Callable[[str], None]] = None,
                 clock: Optional[Callable[[], float]] = clock_now, use_attitude: bool = True):
        """``clock``: the guard's clock (``clock.now``); None: the events' own receive times
        (a replay: "now" is the receive time of the event being handled)."""
        self.opts = options
        self.stages = list(stages)
        self.recording = recording
        self._event_wall = 0.0
        self.clock = clock if clock is not None else (lambda: self._event_wall)
        self._on_event_clock = clock is None
        self.use_attitude = use_attitude
        self._log = log or (lambda line: print(line, file=sys.stderr, flush=True))
        self.vehicles: dict[int, VehicleState] = {}
        self._hooks = {h: [getattr(s, h) for s in self.stages if hasattr(s, h)] for h in HOOKS}
        for h, fns in self._hooks.items():
            bad = [type(s).__name__ for s in self.stages if hasattr(s, h) and not callable(getattr(s, h))]
            if bad:  # a stage's attribute named like a hook would be called on every event
                raise TypeError(f"stage {', '.join(bad)}: attribute {h!r} is a hook name but not callable")
        #: ``fn(v, reason) -> bool`` (newly failed open) of the stages that keep fail-open state
        self.on_fail_open: list = []
        #: ``fn(direction, msg) -> msg | None`` run on every message the guard originates, before
        #: it is encoded (the envelope clips the guard's own setpoints; None: not sent)
        self.outgoing: list = []
        for s in self.stages:
            if hasattr(s, "attach"):
                s.attach(self)
        key = options.signing_key
        ts0 = options.signing_timestamp
        self.signer_vehicle = Signer(key, link_id=1, initial_timestamp=ts0) if key else None
        self.signer_gcs = Signer(key, link_id=2, initial_timestamp=ts0) if key else None
        self.verifier = Verifier(key) if key else None
        self._seq: dict[tuple[int, int], int] = {}
        #: frames the guard originates: (direction, bytes); drained by the forwarding loop
        self.outbox: deque = deque()
        self._wake: Callable[[], None] = lambda: None
        self._link_stats: Callable[[], dict] = dict
        self._notices: deque = deque()  # fail-open requests from the hot path
        self._waiting: dict[int, Sample] = {}  # samples waiting for their ATTITUDE
        self._wait_deadline: dict[int, float] = {}
        self.busy_since: Optional[float] = None
        self.longest_batch = (0.0, 0)  # (wall s, entries): the longest the stages took at once
        self.overloaded = False
        self.counters = {"entries": 0, "entries_dropped": 0, "decode_errors": 0, "stage_errors": 0,
                         "fail_open_events": 0, "guard_frames_to_vehicle": 0,
                         "guard_frames_to_gcs": 0, "statustext_sent": 0, "vehicles_refused": 0}
        self._lock = threading.Lock()
        self._in_batch = False
        self._after: list = []
        self._stage_error_logged: set = set()
        #: sysid -> the vehicle's geodetic anchors and newest local position (what only the guard writes)
        self.geo: dict[int, VehicleGeo] = {}
        self._holds: dict[int, bool] = {}  # sysid -> the reference in force holds without a stream

    # -- the loop's side -------------------------------------------------------------
    def connect(self, wake: Callable[[], None], link_stats: Callable[[], dict]) -> None:
        """The forwarding loop's wake-up (call when the outbox has frames) and its
        link counters (for status and the summary)."""
        self._wake = wake
        self._link_stats = link_stats

    def wake(self) -> None:
        self._wake()

    def link_stats(self) -> dict:
        return self._link_stats()

    def overload(self, on: bool) -> None:
        """The stages cannot keep up (the queue is full): forward unchanged until cleared."""
        if on and not self.overloaded:
            for v in list(self.vehicles.values()):
                self.fail_open(v, "stages overloaded: queue full")
        self.overloaded = on

    def summary(self, v: VehicleState) -> dict:
        """``v``'s summary: what the guard knows and what each stage adds (``describe``)."""
        doc = v.summary()
        self.dispatch("describe", v, doc)
        return doc

    # -- dispatch -------------------------------------------------------------------
    def dispatch(self, hook: str, *args) -> None:
        for fn in self._hooks[hook]:
            try:
                fn(*args)
            except Exception:  # a stage's bug must not stop the others or the link
                self._stage_failed(fn, hook)

    def _stage_failed(self, fn, hook: str) -> None:
        """A stage's hook raised (called in its ``except``): counted, logged once per hook."""
        exc = sys.exc_info()[1]
        self.counters["stage_errors"] += 1
        name = f"{type(getattr(fn, '__self__', fn)).__name__}.{hook}"
        if name not in self._stage_error_logged:
            self._stage_error_logged.add(name)
            self.log({"event": "stage_error", "stage": name, "error": repr(exc)})

    def log(self, obj: dict) -> None:
        """One structured (JSON) log line on stderr."""
        try:
            self._log(json.dumps(obj, default=_json_default, allow_nan=False))
        except ValueError:
            self._log(json.dumps(_nan_to_none(obj), default=_json_default))

    def event(self, kind: str, text: str, severity: str = "info", v: Optional[VehicleState] = None,
              statustext: bool = False, **fields) -> None:
        """An event for the stages: logged, recorded, and sent to the GCS if ``statustext``."""
        ev = {"event": kind, "severity": SEVERITY[severity], "text": text,
              "sysid": None if v is None else v.sysid,
              "t_vehicle": None if v is None else v.clock.t, "statustext": statustext, **fields}
        self.dispatch("event", ev)

    # -- frames the guard sends ------------------------------------------------------
    def _next_seq(self, sysid: int, compid: int) -> int:
        k = (sysid, compid)
        s = self._seq.get(k, -1) + 1 & 0xFF
        self._seq[k] = s
        return s

    def send(self, direction: int, msg, sysid: Optional[int] = None,
             sent: Optional[Callable[[float, bytes], None]] = None) -> Optional[bytes]:
        """Queue a pymavlink message the guard originates towards the vehicle or the GCS.

        Towards the vehicle it comes from (``opts.sysid``, ``opts.compid``); towards the
        GCS from (the vehicle's sysid, ``opts.compid``), so a GCS shows it as a component
        of that vehicle.  Signed with the guard's key when one is given.

        The frame goes out after the frames of the batch being handled (the loop
        forwarded those before it handed them over); then it is stamped with the
        guard's clock, recorded with that stamp and ``sent(stamp, frame)`` is called, so the
        recording keeps the send order and a replay reads the time the stages used.
        """
        for fn in self.outgoing:
            msg = fn(direction, msg)
            if msg is None:
                return None
        o = self.opts
        sys_ = o.sysid if direction == VEHICLE or sysid is None else sysid
        signer = self.signer_vehicle if direction == VEHICLE else self.signer_gcs
        try:
            data = encode_message(msg, sysid=sys_, compid=o.compid, seq=self._next_seq(sys_, o.compid),
                                  signer=signer)
        except ProtocolError as exc:
            self.log({"event": "encode_error", "error": str(exc)})
            return None
        self.outbox.append((direction, data))
        if self.recording or sent is not None:
            def stamp():
                wall = self.clock()
                if self.recording:
                    self.dispatch("guard_frame", direction, data, us_of(wall) * 1000)
                if sent is not None:
                    sent(wall, data)
            self.after_batch(stamp)
        self.counters["guard_frames_to_vehicle" if direction == VEHICLE else "guard_frames_to_gcs"] += 1
        self.wake()
        return data

    # -- fail-open ---------------------------------------------------------------------
    def fail_open(self, v: VehicleState, reason: str) -> None:
        """Stop rewriting ``v``'s setpoints at once (any thread, the hot path too): the
        ``fail_open`` callables the stages registered run now (they must only set
        state), and the event follows with the next batch or ``flush_notices``."""
        for fn in self.on_fail_open:
            if fn(v, reason):
                self._notices.append((v.sysid, reason))

    def flush_notices(self) -> None:
        """Report the fail-opens requested since the last call (the stages' thread)."""
        while self._notices:
            sysid, reason = self._notices.popleft()
            v = self.vehicles.get(sysid)
            if v is not None:
                self.counters["fail_open_events"] += 1
                self.event("fail_open", f"mavguard: FAIL-OPEN, setpoints unchanged: {reason}"[:150],
                           "critical", v, statustext=True, reason=reason)

    def stalled(self, now: float) -> bool:
        """The stages are stuck on one batch or the queue overflowed: forward unchanged."""
        b = self.busy_since
        return self.overloaded or (b is not None and now - b > self.opts.stall)

    # -- vehicles ---------------------------------------------------------------------
    def vehicle(self, sysid: int) -> Optional[VehicleState]:
        """The state of ``sysid``, created on first sight (None beyond ``MAX_VEHICLES``)."""
        v = self.vehicles.get(sysid)
        if v is None:
            if len(self.vehicles) >= MAX_VEHICLES:
                self.counters["vehicles_refused"] += 1
                return None
            v = VehicleState(sysid)
            self.dispatch("vehicle_created", v)
            self.vehicles[sysid] = v
        return v

    def context(self, v: VehicleState, wall: float) -> SetpointContext:
        """``v`` as a setpoint arriving at ``wall`` finds it: its anchors, the vehicle time,
        its attitude (``autopilot.interpret`` reads the pose only for relative frames)."""
        geo = self.geo.get(v.sysid)
        if geo is None:
            geo = self.geo[v.sysid] = VehicleGeo()
        return SetpointContext(geo, v.clock.now(wall), v.attitude)

    def target(self, target_system: int) -> Optional[VehicleState]:
        """The vehicle a GCS message addresses (0: broadcast, meaningful with one vehicle)."""
        v = self.vehicles.get(target_system)
        if v is None and target_system == 0 and len(self.vehicles) == 1:
            v = next(iter(self.vehicles.values()))
        return v

    def _verified(self, frame: Frame, v: Optional[VehicleState]) -> bool:
        ver = self.verifier
        if ver is None:
            return True
        verdict = ver.verify(frame)
        if verdict is Verdict.OK:
            return True
        if v is not None:
            v.unverified += 1
            if v.unverified in (1, 100) or v.unverified % 1000 == 0:
                self.event("telemetry_unverified",
                           f"mavguard: telemetry {verdict.value}; not used",
                           "critical", v, statustext=True, count=v.unverified, msgid=frame.msgid)
        return False

    # -- the event stream ---------------------------------------------------------------
    def after_batch(self, fn: Callable[[], None]) -> None:
        """Run ``fn`` once the batch being handled is done (now, outside a batch).

        The loop forwarded every entry of a batch before handing it over, and sends what
        the stages queue in ``outbox`` after it: work that must follow the batch's
        frames in send order (recording a frame the guard sends, telling the engine what
        the vehicle was sent) goes here."""
        if self._in_batch:
            self._after.append(fn)
        else:
            fn()

    def process(self, batch) -> None:
        """Handle a batch of events from the forwarding loop or a reader (arrival order).

        Every decision depends on the events and their receive times only, never on
        when the batch is processed, so a replay of the recording (one event at a
        time, on the file's clock) makes the same ones: a sample waiting for its
        ATTITUDE is estimated on as soon as that ATTITUDE is handled, or before the
        first event received after its deadline, or when the next sample of its
        vehicle arrives; none is dropped (except the one waiting when the vehicle
        reboots: it is on the old clock).
        """
        t_start = self.busy_since = self.clock()
        self._in_batch = True
        counters = self.counters
        counters["entries"] += len(batch)
        try:
            if self._notices:
                self.flush_notices()
            on_event_clock = self._on_event_clock
            waiting = self._waiting  # the one dict, never rebound: an empty one is falsy
            run_waiting = self._run_waiting
            from_vehicle, from_gcs = self._from_vehicle, self._from_gcs
            for ev in batch:
                wall = ev.wall
                if on_event_clock:
                    self._event_wall = wall
                if waiting:
                    run_waiting(wall)  # deadlines that passed before this event arrived
                kind = type(ev)
                if kind is VehicleDatagram:
                    from_vehicle(ev)
                elif kind is GcsDatagram:
                    from_gcs(ev)
                elif kind is GuardSetpoint:
                    v = self.target(ev.msg.target_system)
                    if v is not None:
                        self.guard_setpoint(v, ev.msg, wall)
                else:
                    raise TypeError(f"not a guard event: {kind.__name__}")
                if waiting:
                    run_waiting(wall)
        finally:
            self._in_batch = False
            after, self._after = self._after, []
            for fn in after:
                try:
                    fn()
                except Exception as exc:  # a stage's bug must not stop the link
                    counters["stage_errors"] += 1
                    self.log({"event": "stage_error", "stage": "after_batch", "error": repr(exc)})
            self.busy_since = None
            took = self.clock() - t_start
            if took > self.longest_batch[0]:
                self.longest_batch = (took, len(batch))

    def guard_setpoint(self, v: VehicleState, msg, wall: float) -> None:
        """A setpoint the guard sent to ``v`` itself (a correction refresh), in force at
        the vehicle from ``wall`` on: live the compensate stage reports it when it is
        stamped, a replay reads it from the recording."""
        self.dispatch("guard_setpoint", v, msg, wall)

    def next_deadline(self) -> Optional[float]:
        return min(self._wait_deadline.values()) if self._wait_deadline else None

    def _run_waiting(self, now: float, force: bool = False) -> None:
        waiting = self._waiting
        if self.use_attitude and not force:
            # wait (briefly) only for an ATTITUDE stream that exists and lags this sample;
            # which samples are due is decided before any is handed on (handing one on
            # changes no other vehicle's attitude, sample or deadline)
            vehicles, deadline = self.vehicles, self._wait_deadline
            due = None
            for sysid, smp in waiting.items():
                att = vehicles[sysid].attitude
                if att is None or att.t >= smp.t or now >= deadline[sysid]:
                    if due is None:
                        due = [sysid]
                    else:
                        due.append(sysid)
            if due is None:
                return
        else:
            due = list(waiting)
        for sysid in due:
            self._dispatch_sample(sysid)

    def _dispatch_sample(self, sysid: int) -> None:
        smp = self._waiting.pop(sysid)
        self._wait_deadline.pop(sysid, None)
        v = self.vehicles[sysid]
        if self.use_attitude:
            # the nearest ATTITUDE in time (the newer on a tie), extrapolated
            best, prev = v.attitude, v.attitude_prev
            if best is None:
                best = prev
            elif prev is not None and abs(prev.t - smp.t) < abs(best.t - smp.t):
                best = prev
            if best is not None:
                smp.attitude = best.at(smp.t)
                smp.att_t = best.t
        for fn in self._hooks["sample"]:  # dispatch("sample", v, smp), without its *args
            try:
                fn(v, smp)
            except Exception:  # a stage's bug must not stop the others or the link
                self._stage_failed(fn, "sample")

    def idle(self, now: float) -> None:
        """Deadlines and periodic work when no event came (called by the loop)."""
        if self._on_event_clock:
            self._event_wall = now
        self.busy_since = now
        try:
            if self._notices:
                self.flush_notices()
            if self._waiting:
                self._run_waiting(now)
        finally:
            self.busy_since = None

    def tick(self, now: float) -> None:
        self.flush_notices()
        self.dispatch("tick", now)

    def done(self) -> None:
        if self._waiting:
            self._run_waiting(self.clock(), force=True)
        self.dispatch("done")

    def _from_gcs(self, dg: GcsDatagram) -> None:
        if self.recording:
            self.dispatch("raw", GCS, dg)
        for sp in dg.setpoints:
            msg = sp.message()
            if msg is None:
                self.counters["decode_errors"] += 1
                continue
            v = self.target(msg.target_system)
            if v is None:
                continue
            wall = dg.wall
            v.setpoints += 1
            v.sp_signed = sp.signed
            ctx = self.context(v, wall)
            ref, why = sp.interpretation(v.autopilot, ctx)
            if not why.endswith("(rejected)"):
                self._holds[v.sysid] = reference_holds(v.autopilot, ref)
            if ref is None:
                v.setpoints_unusable += 1
                if v.ref_problem != why:
                    self.event("reference_unusable", f"setpoint not usable as a reference: {why}",
                               "warning", v, reason=why)
                v.ref_problem = why
                if not why.endswith("(rejected)"):  # PX4 keeps its previous setpoint; otherwise unknown
                    v.ref = None
            else:
                if v.ref_problem is not None and v.ref is None:
                    self.event("reference_usable", "setpoints usable as a reference again", "info", v)
                v.ref_problem = None
                v.ref = ref
                v.ref_t = ctx.t  # v.clock.now(wall)
            if self._hooks["reference"]:
                self.dispatch("reference", v, sp, ref, wall)
            self.dispatch("forwarded", v, sp, wall)

    def _telemetry(self, items) -> list:
        """The frames of ``VEHICLE_INTEREST`` in a datagram's items, decoded."""
        out = []
        for item in items:
            if type(item) is not Frame or item.msgid not in GUARD_INTEREST:
                continue
            try:
                msg = decode_global(item) if item.msgid in GLOBAL_DECODERS else decode(item)
            except ProtocolError:
                self.counters["decode_errors"] += 1
                continue
            out.append(Telemetry(item.msgid, item.sysid, item.compid, msg, item))
        return out

    def _from_vehicle(self, dg: VehicleDatagram) -> None:
        if self.recording:
            self.dispatch("raw", VEHICLE, dg)
        tel = dg.telemetry
        if tel is None:
            tel = self._telemetry(dg.items)
        wall = dg.wall
        verify = self.verifier is not None
        state_hooks = self._hooks["state"]
        for tm in tel:
            mid, msg, sysid = tm.msgid, tm.msg, tm.sysid
            if mid == MSG_HEARTBEAT:
                if msg.autopilot == AUTOPILOT_INVALID or msg.type == MAV_TYPE_GCS:
                    continue  # a GCS, a companion, the guard itself: not a vehicle
                v = self.vehicle(sysid)
                if v is None or (v.compid is not None and tm.compid != v.compid):
                    continue
                if verify and not self._verified(tm.frame, v):
                    continue
                v.compid = tm.compid
                v.autopilot, v.mav_type = msg.autopilot, msg.type
                v.base_mode, v.custom_mode = msg.base_mode, msg.custom_mode
                v.transition = None
                self.dispatch("heartbeat", v, msg, wall)
                continue
            v = self.vehicles.get(sysid)
            if mid == MSG_ACK:
                if v is not None:
                    name = MODE_COMMANDS.get(msg.command)
                    if name is not None and msg.result in (MAV_RESULT_ACCEPTED, MAV_RESULT_IN_PROGRESS):
                        v.transition = name  # until the next HEARTBEAT says which mode it flies
                    self.dispatch("command_ack", v, msg, wall)
                continue
            if mid == MSG_PARAM_VALUE:
                # the autopilot's own parameters (not a camera's or a gimbal's), as trusted as its
                # telemetry: they set the model the estimator runs on
                if (v is not None and v.compid is not None and tm.compid == v.compid
                        and (not verify or self._verified(tm.frame, v))):
                    self.dispatch("param_value", v, msg, wall)
                continue
            if v is None:
                v = self.vehicle(sysid)
                if v is None:
                    continue
            if v.compid is not None and tm.compid != v.compid:
                continue  # another component's (a gimbal's ATTITUDE ...)
            if verify and not self._verified(tm.frame, v):
                continue
            if mid in GEO_IDS:
                self._geo_message(v, mid, msg)
                continue
            if mid in ECHO_IDS:
                self.dispatch("echo", v, msg, wall)
                continue
            t = msg.time_boot_ms / 1000.0
            if mid == MSG_ATTITUDE:
                v.attitude_rate.add(t)
                prev = v.attitude
                if prev is not None and t <= prev.t:
                    if prev.t - t > 0.5:
                        prev = None  # reboot: the position stream will say so too
                    else:
                        continue
                v.attitude_prev = prev
                v.attitude = AttitudeSample(t, (msg.roll, msg.pitch, msg.yaw),
                                            (msg.rollspeed, msg.pitchspeed, msg.yawspeed))
                continue
            # LOCAL_POSITION_NED
            last = v.last_sample_t
            if last is not None and t <= last:
                if last - t > 0.5:
                    self._reboot(v, t, last)
                else:
                    v.out_of_order += 1
                    continue
            v.last_sample_t = t
            v.samples += 1
            v.rate.add(t)
            v.clock.update(t, wall)
            if v.ref is not None and v.ref_t is None:
                v.ref_t = t  # a setpoint that came before the vehicle clock was known
            p, vel = (msg.x, msg.y, msg.z), (msg.vx, msg.vy, msg.vz)
            geo = self.geo.get(sysid)
            if geo is None:
                geo = self.geo[sysid] = VehicleGeo()
            geo.on_local_position(t, p, vel)
            if state_hooks:
                self.dispatch("state", v, msg, wall)
            waiting = self._waiting
            if sysid in waiting:
                self._dispatch_sample(sysid)  # the previous sample: on what it has
            ref = v.ref
            # a target the vehicle holds without a stream (an ArduPilot goto) stays fresh
            ref_t = t if ref is not None and self._holds.get(sysid) else v.ref_t
            waiting[sysid] = Sample(t, p, vel, wall, ref, ref_t)
            self._wait_deadline[sysid] = wall + self.opts.attitude_wait

    def _geo_message(self, v: VehicleState, mid: int, msg) -> None:
        geo = self.geo.get(v.sysid)
        if geo is None:
            geo = self.geo[v.sysid] = VehicleGeo()
        if mid == GlobalPositionInt.MSG_ID:
            geo.on_global_position(msg)
        elif mid == GpsGlobalOrigin.MSG_ID:
            geo.on_origin(msg)
        else:
            geo.on_home(msg)

    def _reboot(self, v: VehicleState, t: float, last: float) -> None:
        v.reboots += 1
        v.clock.reset()
        v.rate.reset()
        v.attitude_rate.reset()
        v.attitude = None
        v.attitude_prev = None
        v.ref_t = None  # the old stamps are on the old clock
        v.ref = None  # and a rebooted autopilot has forgotten the setpoint: wait for the next
        v.ref_problem = None
        self._holds.pop(v.sysid, None)
        if v.sysid in self.geo:
            self.geo[v.sysid].reset()  # the EKF may take another origin
        self._waiting.pop(v.sysid, None)
        self._wait_deadline.pop(v.sysid, None)
        self.dispatch("reboot", v)
        self.event("reboot", f"mavguard: vehicle rebooted (time_boot {last:.1f} -> {t:.1f} s)",
                   "warning", v, statustext=True)


def _json_default(o):
    tolist = getattr(o, "tolist", None)
    if tolist is not None:
        return tolist()
    raise TypeError(type(o).__name__)


def _nan_to_none(o):
    if isinstance(o, float):
        return o if o == o and o not in (float("inf"), float("-inf")) else None
    if isinstance(o, dict):
        return {k: _nan_to_none(x) for k, x in o.items()}
    if isinstance(o, (list, tuple)):
        return [_nan_to_none(x) for x in o]
    if hasattr(o, "tolist"):
        return _nan_to_none(o.tolist())
    return o
