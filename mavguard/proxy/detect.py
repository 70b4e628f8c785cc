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
import time
from collections import deque
from typing import Callable, Optional

from .autopilot import interpret_setpoint
from .vehicle import VehicleState

__all__ = ["DetectStage", "Estimator", "Estimators"]


class Estimator:
    """One vehicle's estimator and what the detect and compensate stages share about it."""

    __slots__ = ("engine", "mode", "active", "started_t", "pause_reason", "out", "fail_open",
                 "healthy_since", "behind_since", "disabled_until", "errors", "error_times", "steps",
                 "step_cost")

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
        self.step_cost: deque = deque(maxlen=2000)

    @property
    def compensating(self) -> bool:
        """The hot path may rewrite this vehicle's setpoints now."""
        out = self.out
        return self.fail_open is None and self.mode == "compensate" and out is not None and out.compensating


class Estimators:
    """The per-vehicle estimators: made by the detect stage, read by the compensate stage."""

    def __init__(self, make_engine: Callable[[str], object], mode: str):
        self.make_engine = make_engine
        self.mode = mode  # what the user asked for: monitor | compensate
        self.by_sysid: dict[int, Estimator] = {}

    def new(self, sysid: int) -> Estimator:
        old = self.by_sysid.get(sysid)
        est = Estimator(self.make_engine(self.mode), self.mode)
        if old is not None:  # a replacement after an error keeps the vehicle's history
            est.fail_open, est.healthy_since = old.fail_open, old.healthy_since
            est.disabled_until, est.errors, est.error_times = old.disabled_until, old.errors, old.error_times
            est.steps, est.step_cost = old.steps, old.step_cost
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
            "steps": est.steps, "restarts": getattr(est.engine, "restarts", 0), "errors": est.errors,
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
        """A correction the guard sent itself: in force at the vehicle from when it was sent."""
        ref, _ = interpret_setpoint(msg, v.autopilot)
        self._tell(v, ref, wall)

    def _tell(self, v: VehicleState, ref, wall: float) -> None:
        est = self.estimators.get(v.sysid)
        if ref is None or est is None:
            return
        try:
            est.engine.forwarded(ref, v.clock.now(wall))
        except Exception as exc:  # noqa: BLE001 - the estimator must never take the link down
            self._error(v, est, exc, self.guard.clock())

    # -- the sample -------------------------------------------------------------------
    def sample(self, v: VehicleState, smp) -> None:
        g = self.guard
        est = self.estimators.get(v.sysid)
        if est is None:
            return
        opts = g.opts
        now = g.clock()
        reason = None
        if now < est.disabled_until:
            reason = "estimator off after repeated errors"
        elif not v.following:
            reason = f"vehicle in {v.mode}{'' if v.armed else ', disarmed'}: not tracking setpoints"
        elif smp.ref is None:
            reason = v.ref_problem or "no setpoint from the GCS yet"
        elif smp.ref_t is None or smp.t - smp.ref_t > opts.ref_timeout:
            reason = "setpoints stopped"
        if reason is not None:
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
        self._recover(v, est, now)
        g.dispatch("estimate", v, out, smp)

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
