"""Detect: one estimator per vehicle, stepped on the newest telemetry sample.

Per vehicle sysid an ``Engine`` (``mavguard.estimation``) runs on the vehicle's clock
(time_boot_ms).  It is stepped only while its model holds, i.e. while the vehicle is
tracking the GCS's setpoints:

* the vehicle is armed and in its setpoint mode (PX4 OFFBOARD, ArduPilot GUIDED),
* the trusted reference is known (a LOCAL_NED setpoint the autopilot accepts) and
  fresh (the last one came at most ``ref_timeout`` vehicle seconds ago).

Otherwise it pauses; when the conditions hold again it restarts cleanly (its
warm-up covers the transient).  A vehicle reboot (time_boot_ms going back) restarts
it too (the engine itself also restarts on a step back or a gap > 1 s).

What the vehicle is sent: every setpoint forwarded (rewritten or not) and every
refresh the guard sends itself is reported to the engine (``Engine.forwarded``), in
arrival order with the samples, so its observers expect what the vehicle really got.

Fail-open: whenever the correction cannot be trusted or delivered -- the engine
raised, it stayed more than ``max_behind`` vehicle seconds behind for as long, the stages
stalled, a signed setpoint could not be re-signed -- the vehicle goes fail-open: the
hot path forwards the GCS's setpoints unchanged (and the engine hears that through
``forwarded``, so its model stays true), and the alert stage says so.  After
``recover_after`` wall seconds of healthy estimation compensation resumes.  An
engine that raised is replaced by a fresh one; three errors within 10 s switch
estimation off for 5 s.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from typing import Callable, Optional

import numpy as np

from .autopilot import interpret_setpoint
from .vehicle import VehicleState

__all__ = ["DetectStage", "Estimator", "Estimators", "report_shows"]

#: the pause reason while the estimator waits for the vehicle's report of the setpoint in force
AWAIT = "waiting for the vehicle's report of the setpoint in force"
#: vehicle s: a report stream is live when a report came within this long (two periods of the
#: 1 Hz POSITION_TARGET_LOCAL_NED PX4 streams by default; the echo stage asks for 10 Hz), and a
#: start waits at most this long for one that shows a setpoint sent (docs/theory.md 15.7)
REPORT_STREAM = 2.0
#: time_boot_ms is truncated to the ms
STAMP = 0.001
#: float32's unit roundoff: a local setpoint reaches the report through float32 roundings only
F32_EPS = 2.0 ** -24
#: a global setpoint's local position as the guard computes it against the vehicle's own
#: (docs/proxy.md, "The conversion and its error"; docs/echo.md), horizontal and vertical [m]
GLOBAL_BOUND = np.array((0.0115, 0.0115, 0.0061))


def report_shows(rep, sent, within: float):
    """The setpoint sent (``sent``: (vehicle time, Reference), oldest first) that PX4's report
    ``rep`` (t, position, velocity, acceleration; NaN where absent) shows in force, or None.
    PX4 reports a setpoint's position as given (NaN without one); without a position, its
    velocity setpoint is the setpoint's velocity; with neither, its acceleration setpoint is
    the setpoint's (docs/mock_px4.md, "The echo").  Candidates: sent at most ``within``
    (ref_timeout: an older one has stopped) before the report; the match is to float32's
    resolution, a position also to a global frame's conversion bound."""
    t_e, pos, vel, acc = rep
    has_p = bool(np.isfinite(pos).all())
    for t_f, ref in reversed(sent):
        if t_f > t_e + STAMP:
            continue
        if t_f < t_e - within:
            break
        if ref.position is not None:
            if has_p and np.all(np.abs(pos - ref.position)
                                <= GLOBAL_BOUND + 2.0 * F32_EPS * np.maximum(np.abs(pos), 1.0)):
                return ref
            continue
        if has_p:
            continue
        want, got = (ref.velocity, vel) if ref.velocity is not None else (ref.acceleration, acc)
        if want is not None and np.all(np.abs(got - want) <= 2.0 * F32_EPS * np.maximum(np.abs(got), 1.0)):
            return ref
    return None


class Estimator:
    """One vehicle's estimator and what the detect and compensate stages share about it."""

    __slots__ = ("engine", "mode", "active", "started_t", "pause_reason", "out", "fail_open",
                 "healthy_since", "behind_since", "disabled_until", "errors", "error_times", "steps",
                 "step_cost", "paused_samples", "withheld", "sent", "report", "report_t", "resync", "wait_since")

    def __init__(self, engine, mode: str):
        self.engine = engine
        self.mode = mode  # what the engine is configured for: monitor | compensate
        self.active = False  # the engine is being stepped
        self.started_t: Optional[float] = None  # vehicle time of the (re)start: the warm-up runs from here
        self.pause_reason: Optional[str] = "no telemetry yet"
        self.out = None  # the last engine Output (None while paused)
        self.fail_open: Optional[str] = None  # reason, while forwarding unchanged despite compensate mode
        self.healthy_since: Optional[float] = None
        self.behind_since: Optional[float] = None  # guard clock when a run of late samples began
        self.disabled_until = 0.0  # guard clock: estimation off after repeated errors
        self.errors = 0
        self.error_times: list = []
        self.steps = 0
        self.paused_samples = 0  # samples handed over while paused (steps + these + errors: every sample)
        self.step_cost: deque = deque(maxlen=2000)
        # the vehicle's own report of its controller (POSITION_TARGET_LOCAL_NED) and what it
        # was sent, to start the velocity loop from what the vehicle does (docs/theory.md 15.7)
        self.sent: deque = deque(maxlen=256)  # (vehicle time sent, Reference)
        self.report = None  # the newest report: (t, position, velocity, acceleration), NaN where absent
        self.report_t: Optional[float] = None
        self.resync = True  # the next start waits for a report of the setpoint in force
        self.wait_since: Optional[float] = None  # vehicle time the other start conditions held
        self.withheld: Optional[str] = None  # why compensation is off on this estimate (proxy/mismatch.py)

    @property
    def compensating(self) -> bool:
        """The hot path may rewrite this vehicle's setpoints now."""
        out = self.out
        return (self.fail_open is None and self.withheld is None and self.mode == "compensate" and out is not None
                and out.compensating)


def _built(model_engine, mode: str, values: dict):
    """An engine for ``values``, with what its first noise update needs computed
    (``Engine.prepare``), so that the update costs the guard's thread nothing."""
    engine = model_engine(mode, values)
    prepare = getattr(engine, "prepare", None)
    if prepare is not None:
        prepare()
    return engine


def _said(done, how: str) -> str:
    if done is not None:
        done(how)
    return how


class _Build:
    """A vehicle model's engine built on a thread of its own (``Estimators.background``)."""

    __slots__ = ("values", "sources", "done", "engine", "error", "finished")

    def __init__(self, values: dict, sources: dict, done):
        self.values, self.sources, self.done = values, sources, done
        self.engine = None
        self.error: Optional[str] = None
        self.finished = threading.Event()

    def run(self, model_engine, mode: str) -> None:
        try:
            self.engine = _built(model_engine, mode, self.values)
        except Exception as exc:  # noqa: BLE001 - reported on the guard's thread
            self.error = f"{type(exc).__name__}: {exc}"
        finally:
            self.finished.set()


class Estimators:
    """The per-vehicle estimators: made by the detect stage, read by the compensate stage.

    ``model_engine(mode, values)``: an engine for a vehicle whose model differs from the
    configuration's (``values``: its [vehicle] values, ``config.GuardConfig.with_vehicle``);
    None (a replay's collecting pass): ``set_model`` records the model, the engine stays.
    ``base_model``: the values ``make_engine`` builds on, so that a vehicle confirming
    them costs no rebuild."""

    def __init__(self, make_engine: Callable[[str], object], mode: str,
                 model_engine: Optional[Callable[[str, dict], object]] = None,
                 base_model: Optional[dict] = None, background: bool = False):
        self.make_engine = make_engine
        self.model_engine = model_engine
        self.base_model = base_model
        self.mode = mode  # what the user asked for: monitor | compensate
        # build a vehicle's engine on a thread of its own (the daemon): the build and its
        # first noise response take 20-50 ms (more on a loaded machine), which on the
        # guard's thread would hold up the forwarding; a replay builds at once (its model
        # must take effect at the same event every time)
        self.background = background
        self.by_sysid: dict[int, Estimator] = {}
        self._models: dict[int, tuple[dict, dict]] = {}  # sysid -> (values, sources) in force
        # sysid -> the model waiting for an idle estimator: (values, sources, engine or None, done)
        self._pending: dict[int, tuple] = {}
        self._building: dict[int, _Build] = {}  # sysid -> the model being built in the background

    def _engine(self, sysid: int):
        m = self._models.get(sysid)
        if m is None or self.model_engine is None:
            return self.make_engine(self.mode)
        return self.model_engine(self.mode, m[0])

    # -- the vehicle's model ------------------------------------------------------------------
    def set_model(self, sysid: int, values: dict, sources: dict,
                  done: Optional[Callable[[str], None]] = None) -> str:
        """The vehicle ``sysid``'s model is now ``values`` ([vehicle] values), each key from
        ``sources[key]`` ("vehicle:...", "config", "default").  Its estimator is rebuilt on
        that model at once when it is idle; while it is handling an attack (a flag raised,
        compensation engaged) the rebuild waits for it to be idle (``apply_pending``), so a
        compensation in progress is never dropped.  Returns "applied", "deferred",
        "unchanged" (the same values: only the sources were updated), "recorded" (no
        ``model_engine``: nothing is rebuilt), "building" (``background``: the engine is
        being built off this thread; the old one runs until it is ready) or "failed: <why>"
        (the old engine stays).  ``done(how)`` is called, on the guard's thread, when a
        model that was deferred or building takes effect ("applied after deferral",
        "applied") or fails."""
        old = self._models.get(sysid)
        ref = old[0] if old is not None else self.base_model
        if ref is not None and ref == values:
            # back to the model in force: nothing waits, a build under way is dropped
            self._pending.pop(sysid, None)
            self._building.pop(sysid, None)
            self._models[sysid] = (values, sources)
            return "unchanged"
        if self.model_engine is None:
            self._models[sysid] = (values, sources)
            return "recorded"
        self._building.pop(sysid, None)  # superseded: its engine is never installed
        est = self.by_sysid.get(sysid)
        if est is not None and not self.idle(est):
            self._pending[sysid] = (values, sources, None, done)
            return "deferred"
        return self._rebuild(sysid, values, sources, done)

    def _rebuild(self, sysid: int, values: dict, sources: dict, done=None) -> str:
        self._pending.pop(sysid, None)
        if self.background:
            job = self._building[sysid] = _Build(values, sources, done)
            threading.Thread(target=job.run, args=(self.model_engine, self.mode),
                             name=f"mavguard-model-{sysid}", daemon=True).start()
            return "building"
        try:
            engine = _built(self.model_engine, self.mode, values)
        except Exception as exc:  # noqa: BLE001 - a vehicle's values must not take the guard down
            return f"failed: {type(exc).__name__}: {exc}"
        self._install(sysid, engine, values, sources)
        return "applied"

    def _install(self, sysid: int, engine, values: dict, sources: dict) -> None:
        self._models[sysid] = (values, sources)
        if sysid in self.by_sysid:
            self.new(sysid, engine)

    @staticmethod
    def idle(est: Estimator) -> bool:
        """Not handling an attack: paused, or stepping with flag 0 and no compensation engaged."""
        out = est.out
        return not est.active or out is None or (out.flag == 0 and not out.compensating)

    def waiting(self) -> bool:
        """A model waits for an idle estimator or for its build: the detect stage asks
        ``apply_pending`` before each sample."""
        return bool(self._pending or self._building)

    def apply_pending(self, sysid: int) -> Optional[str]:
        """On the guard's thread, before each sample: install a model whose background
        build finished, or rebuild on the deferred model, if the estimator is idle now.
        Returns what happened ("applied", "applied after deferral", "building", "failed:
        ..."; also handed to the model's ``done``), None when nothing changed."""
        est = self.by_sysid.get(sysid)
        busy = est is not None and not self.idle(est)
        job = self._building.get(sysid)
        if job is not None and job.finished.is_set():
            del self._building[sysid]
            if job.error is not None:
                return _said(job.done, f"failed: {job.error}")
            if busy:  # the estimator took up an attack meanwhile: the built engine waits
                self._pending[sysid] = (job.values, job.sources, job.engine, job.done)
                return None
            self._install(sysid, job.engine, job.values, job.sources)
            return _said(job.done, "applied")
        pend = self._pending.get(sysid)
        if pend is None or busy:
            return None
        values, sources, engine, done = pend
        if engine is None:
            how = self._rebuild(sysid, values, sources, done)
            if how != "applied":
                return how if how == "building" else _said(done, how)
        else:
            self._pending.pop(sysid, None)
            self._install(sysid, engine, values, sources)
        return _said(done, "applied after deferral")

    def model(self, sysid: int) -> Optional[tuple[dict, dict]]:
        """(values, sources) in force for ``sysid``; None: the configuration's (no vehicle model yet)."""
        return self._models.get(sysid)

    def pending_model(self, sysid: int) -> Optional[tuple[dict, dict]]:
        """(values, sources) of the model waiting (deferred or building) for ``sysid``."""
        job = self._building.get(sysid)
        if job is not None:
            return job.values, job.sources
        pend = self._pending.get(sysid)
        return None if pend is None else pend[:2]

    def new(self, sysid: int, engine=None) -> Estimator:
        old = self.by_sysid.get(sysid)
        est = Estimator(self._engine(sysid) if engine is None else engine, self.mode)
        if old is not None:  # a replacement after an error keeps the vehicle's history
            est.fail_open, est.healthy_since = old.fail_open, old.healthy_since
            est.disabled_until, est.errors, est.error_times = old.disabled_until, old.errors, old.error_times
            est.steps, est.step_cost, est.paused_samples = old.steps, old.step_cost, old.paused_samples
            est.sent, est.report, est.report_t = old.sent, old.report, old.report_t
        self.by_sysid[sysid] = est
        return est

    def get(self, sysid: int) -> Optional[Estimator]:
        return self.by_sysid.get(sysid)

    def compensating(self, sysid: int) -> bool:
        est = self.by_sysid.get(sysid)
        return est is not None and est.compensating


class DetectStage:
    def __init__(self, estimators: Estimators):
        self.estimators = estimators
        self.mode = estimators.mode
        self.guard = None

    def attach(self, guard) -> None:
        self.guard = guard
        guard.on_fail_open.append(self.fail_open)

    def fail_open(self, v: VehicleState, reason: str) -> bool:
        """Guard.fail_open: forward ``v``'s setpoints unchanged from now on (any thread)."""
        est = self.estimators.get(v.sysid)
        if est is None or est.fail_open is not None:
            return False
        est.fail_open = reason
        est.healthy_since = None
        return True

    # -- hooks ---------------------------------------------------------------------
    def vehicle_created(self, v: VehicleState) -> None:
        self.estimators.new(v.sysid)

    def reboot(self, v: VehicleState) -> None:
        est = self.estimators.get(v.sysid)
        if est is not None:
            est.behind_since = None

    def describe(self, v: VehicleState, doc: dict) -> None:
        est = self.estimators.get(v.sysid)
        if est is None:
            return
        out = est.out
        cost = sorted(est.step_cost)
        doc.update({
            "engine_mode": est.mode, "flag": None if out is None else out.flag,
            "compensated": None if out is None else out.compensated,
            "F_hat": None if out is None else [round(float(x), 6) for x in out.F_hat],
            "steps": est.steps, "samples_paused": est.paused_samples,
            "restarts": getattr(est.engine, "restarts", 0), "errors": est.errors,
            "fail_open": est.fail_open, "paused": None if est.active else est.pause_reason,
            "step_cost_us": None if not cost else {
                "mean": round(1e6 * sum(cost) / len(cost), 1),
                "p50": round(1e6 * cost[len(cost) // 2], 1),
                "p99": round(1e6 * cost[min(len(cost) - 1, int(0.99 * len(cost)))], 1)}})

    def _pause(self, v: VehicleState, est: Estimator, reason: str) -> None:
        if est.active or est.pause_reason != reason:
            if est.active:
                self.guard.event("estimator_paused", f"estimator paused: {reason}", "info", v, reason=reason)
            est.active = False
            est.pause_reason = reason
            est.out = None  # nothing to compensate with while paused

    # -- what the vehicle is sent ------------------------------------------------------
    def forwarded(self, v: VehicleState, sp, wall: float) -> None:
        """Every setpoint that went to the vehicle (the GCS's, as forwarded): the engine's
        observers expect the vehicle to execute what it was actually sent (Engine.forwarded),
        so a correction that was not delivered is never assumed delivered."""
        ref, _ = sp.sent_interpretation(v.autopilot)
        self._tell(v, ref, wall)

    def guard_setpoint(self, v: VehicleState, msg, wall: float) -> None:
        """A correction the guard sent itself: in force at the vehicle from when it was sent,
        read in the guard's context then (a global frame needs the origin, an offset or
        body frame the pose), as a replay reads it from the recording."""
        ref, _ = interpret_setpoint(msg, v.autopilot, self.guard.context(v, wall))
        self._tell(v, ref, wall)

    def _tell(self, v: VehicleState, ref, wall: float) -> None:
        est = self.estimators.by_sysid.get(v.sysid)
        if ref is None or est is None:
            return
        t = v.clock.now(wall)
        if t is not None:
            est.sent.append((t, ref))
        try:
            est.engine.forwarded(ref, t)
        except Exception as exc:  # noqa: BLE001 - the estimator must never take the link down
            self._error(v, est, exc, self.guard.clock())

    # -- the sample -------------------------------------------------------------------
    def sample(self, v: VehicleState, smp) -> None:
        g = self.guard
        ests = self.estimators
        est = ests.by_sysid.get(v.sysid)
        if est is None:
            return
        if ests.waiting():
            est = self._apply_model(v, est)
        opts = g.opts
        now = g.clock()
        reason = None
        if now < est.disabled_until:
            reason = "estimator off after repeated errors"
        elif v.transition is not None:
            reason = f"{v.transition} accepted: the mode is changing"
        elif not v.following:
            reason = f"vehicle in {v.mode}{'' if v.armed else ', disarmed'}: not tracking setpoints"
        elif smp.ref is None:
            reason = v.ref_problem or "no setpoint from the GCS yet"
        elif smp.ref_t is None or smp.t - smp.ref_t > opts.ref_timeout:
            reason = "setpoints stopped"
            # the vehicle still flies the setpoint in force: its velocity loop integrates on
            est.engine.coast(smp.t, smp.p, smp.v)
        if reason is None and not est.active:
            reason = self._await_report(v, est, smp)
        if reason is not None:
            est.paused_samples += 1
            track = getattr(est.engine, "track", None)  # (a replay's collecting pass has none)
            if track is not None:
                track(smp.t, smp.p, smp.v)
            if reason is not AWAIT:
                # the vehicle may fly what the guard does not see: start again from its report
                est.resync, est.wait_since = True, None
            self._pause(v, est, reason)
            return
        if not est.active:
            if est.engine.t is not None:
                est.engine.restart()
            est.active = True
            est.pause_reason = None
            est.started_t = smp.t
            g.event("estimator_running", f"estimator running ({est.mode})", "info", v)
        # behind? the age of the sample, in vehicle time, when its processing starts.
        # Fail-open only when the samples stay late while the estimator works through
        # them for max_behind (vehicle time, on the guard's clock): a process that
        # stalled (a scheduling hiccup on a loaded machine, a collection) finds a burst
        # of late samples and estimates on them in a few ms; the estimate is current
        # again by the next setpoint, and dropping the correction then would only let
        # the attack through.  An estimator that cannot keep up stays late.
        age = (now - smp.wall) * v.clock.speed
        if age > opts.max_behind:
            if est.behind_since is None:
                est.behind_since = now
            if est.mode == "compensate":
                est.healthy_since = None
                if est.fail_open is None and (now - est.behind_since) * v.clock.speed >= opts.max_behind:
                    g.fail_open(v, f"estimator {age * 1000:.0f} ms behind the telemetry")
                    g.flush_notices()
        else:
            est.behind_since = None
        att = smp.attitude if g.use_attitude else None
        t0 = time.perf_counter()
        try:
            out = est.engine.step(smp.t, smp.p, smp.v, smp.ref, att)
            if not math.isfinite(sum(out.u_c.tolist()) + sum(out.F_hat.tolist())):
                raise FloatingPointError("non-finite estimate")  # (or absurdly large: 1e308)
        except Exception as exc:  # the estimator must never take the link down
            self._error(v, est, exc, now)
            return
        est.step_cost.append(time.perf_counter() - t0)
        est.steps += 1
        est.out = out
        if out.restarted:
            est.started_t = out.t  # the engine restarted itself (a gap, time back): warm-up again
        if est.fail_open is not None:
            self._recover(v, est, now)
        if g._hooks["estimate"]:
            g.dispatch("estimate", v, out, smp)

    # -- the vehicle's report of its controller ----------------------------------------
    def echo(self, v: VehicleState, msg, wall: float) -> None:
        """POSITION_TARGET_LOCAL_NED: what the vehicle's position controller ran on and made
        of it (PX4: the setpoint's position as given, the velocity setpoint after the P loop
        and its limits, the acceleration setpoint after the velocity PID; NaN, its type_mask
        bit set, where not controlled)."""
        est = self.estimators.by_sysid.get(v.sysid)
        if est is None or msg.coordinate_frame != 1:  # MAV_FRAME_LOCAL_NED
            return
        m = msg.type_mask
        vals = (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz, msg.afx, msg.afy, msg.afz)
        r = np.array([math.nan if m & (1 << i) else float(x) for i, x in enumerate(vals)])
        t = msg.time_boot_ms / 1000.0
        est.report, est.report_t = (t, r[:3], r[3:6], r[6:9]), t

    def _await_report(self, v: VehicleState, est: Estimator, smp) -> Optional[str]:
        """Before the estimator starts after a pause, while the vehicle reports its controller:
        wait for a report made since the other start conditions held that shows a setpoint
        the guard sent in force (``report_shows``), and start the velocity loop from it
        (``Engine.resync``, docs/theory.md 15.7).  Over a pause the vehicle may have flown a
        setpoint the guard does not see (PX4's offboard-loss failsafe after COM_OF_LOSS_T, a
        mode its 1 Hz HEARTBEAT has not shown yet), and its integrator with it.  None: start
        now; else the pause reason (``AWAIT``)."""
        if not est.resync or getattr(est.engine, "loop", None) is None:
            return None
        t = smp.t
        if est.wait_since is None:
            est.wait_since = t
        if est.report_t is None or t - est.report_t > REPORT_STREAM:
            est.resync = False  # no report streaming: start on the integrator held (section 15)
            return None
        rep = est.report
        if rep[0] >= est.wait_since - STAMP:
            ref = report_shows(rep, est.sent, self.guard.opts.ref_timeout)
            if ref is not None:
                est.engine.resync(rep[0], rep[2], rep[3], ref, t, smp.p, smp.v)
                est.resync = False
                return None
        if t - est.wait_since > REPORT_STREAM:
            est.resync = False  # reports that show no setpoint sent: start as before
            self.guard.event("estimator_unsynced", "estimator started without the vehicle's report of the "
                             "setpoint in force", "info", v)
            return None
        return AWAIT

    def _apply_model(self, v: VehicleState, est: Estimator) -> Estimator:
        """A vehicle model that waited for the estimator to be idle, or for its build: in
        force from this sample if it is ready and the estimator idle (the params stage
        says so, through the model's ``done``)."""
        if self.estimators.apply_pending(v.sysid) is None:
            return est
        return self.estimators.get(v.sysid)

    def _error(self, v: VehicleState, est: Estimator, exc: Exception, now: float) -> None:
        g = self.guard
        est.errors += 1
        est.error_times = [t for t in est.error_times if now - t < 10.0] + [now]
        g.log({"event": "estimator_error", "sysid": v.sysid, "t_vehicle": v.clock.t, "error": repr(exc)})
        if self.mode == "compensate":
            est.healthy_since = None
            if est.fail_open is None:
                g.fail_open(v, f"estimator error: {type(exc).__name__}")
                g.flush_notices()
        else:
            g.event("estimator_error", f"mavguard: estimator error {type(exc).__name__}", "error", v,
                    statustext=True, error=repr(exc))
        est = self.estimators.new(v.sysid)  # its state may be broken: a fresh one (warm-up again)
        if len(est.error_times) >= 3:
            est.disabled_until = now + 5.0
            est.error_times = []
            g.event("estimator_disabled", "mavguard: estimator off 5 s after repeated errors", "critical",
                    v, statustext=True)

    def _recover(self, v: VehicleState, est: Estimator, now: float) -> None:
        if est.fail_open is None or self.mode != "compensate":
            return
        if est.healthy_since is None:
            est.healthy_since = now
            return
        g = self.guard
        if g.opts.signing_key is None and v.sp_signed:
            return  # the GCS signs its setpoints and the guard has no key: nothing to resume
        if now - est.healthy_since >= g.opts.recover_after and not g.stalled(now):
            reason = est.fail_open
            est.fail_open = None
            est.healthy_since = None
            g.event("fail_open_cleared", "mavguard: compensation resumed", "notice", v, statustext=True,
                    after=reason)
