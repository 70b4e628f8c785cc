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

import time
from typing import Callable

import numpy as np

from .vehicle import VehicleState, interpret_setpoint

__all__ = ["DetectStage"]


class DetectStage:
    def __init__(self, make_engine: Callable[[str], object], mode: str):
        self.make_engine = make_engine
        self.mode = mode  # what the user asked for: monitor | compensate
        self.guard = None
        self._errors: dict[int, list] = {}

    def attach(self, guard) -> None:
        self.guard = guard

    # -- engines -------------------------------------------------------------------
    def _set_engine(self, v: VehicleState, mode: str) -> None:
        v.engine = self.make_engine(mode)
        v.engine_mode = mode
        v.out = None
        v.active = False

    def vehicle_created(self, v: VehicleState) -> None:
        self._set_engine(v, self.mode)

    def _pause(self, v: VehicleState, reason: str) -> None:
        if v.active or v.pause_reason != reason:
            g = self.guard
            if v.active:
                g.event("estimator_paused", f"estimator paused: {reason}", "info", v, reason=reason)
            v.active = False
            v.pause_reason = reason
            v.out = None  # nothing to compensate with while paused

    # -- what the vehicle is sent ------------------------------------------------------
    def forwarded(self, v: VehicleState, sp, rewritten: bool, wall: float) -> None:
        """Every setpoint that went to the vehicle (the GCS's, as forwarded): the engine's
        observers expect the vehicle to execute what it was actually sent (Engine.forwarded),
        so a correction that was not delivered is never assumed delivered."""
        ref, _ = interpret_setpoint(sp, v.autopilot)
        if ref is not None and v.engine is not None:
            try:
                v.engine.forwarded(ref, v.clock.now(wall))
            except Exception as exc:  # noqa: BLE001 - the estimator must never take the link down
                self._error(v, exc, self.guard.clock())

    # -- the sample -------------------------------------------------------------------
    def sample(self, v: VehicleState, smp) -> None:
        g = self.guard
        opts = g.opts
        now = g.clock()
        reason = None
        if now < v.disabled_until:
            reason = "estimator off after repeated errors"
        elif not v.following:
            reason = f"vehicle in {v.mode}{'' if v.armed else ', disarmed'}: not tracking setpoints"
        elif smp.ref is None:
            reason = v.ref_problem or "no setpoint from the GCS yet"
        elif smp.ref_t is None or smp.t - smp.ref_t > opts.ref_timeout:
            reason = "setpoints stopped"
        if reason is not None:
            self._pause(v, reason)
            return
        if not v.active:
            if v.engine.t is not None:
                v.engine.restart()
            v.active = True
            v.pause_reason = None
            v.started_t = smp.t
            g.event("estimator_running", f"estimator running ({v.engine_mode})", "info", v)
        # behind? the age of the sample, in vehicle time, when its processing starts.
        # Fail-open only when the samples stay late while the estimator works through
        # them for max_behind (vehicle time, on the guard's clock): a process that
        # stalled (a scheduling hiccup on a loaded machine, a collection) finds a burst
        # of late samples and estimates on them in a few ms; the estimate is current
        # again by the next setpoint, and dropping the correction then would only let
        # the attack through.  An estimator that cannot keep up stays late.
        age = (now - smp.wall) * v.clock.speed
        if age > opts.max_behind:
            if v.behind_since is None:
                v.behind_since = now
            if v.engine_mode == "compensate":
                v.healthy_since = None
                if v.fail_open is None and (now - v.behind_since) * v.clock.speed >= opts.max_behind:
                    g.fail_open(v, f"estimator {age * 1000:.0f} ms behind the telemetry")
                    g._take_notices()
        else:
            v.behind_since = None
        att = smp.attitude if g.use_attitude else None
        t0 = time.perf_counter()
        try:
            out = v.engine.step(smp.t, smp.p, smp.v, smp.ref, att)
            if not (np.all(np.isfinite(out.u_c)) and np.all(np.isfinite(out.F_hat))):
                raise FloatingPointError("non-finite estimate")
        except Exception as exc:  # the estimator must never take the link down
            self._error(v, exc, now)
            return
        v.step_cost.append(time.perf_counter() - t0)
        v.steps += 1
        v.out = out
        self._recover(v, now)
        g.dispatch("estimate", v, out, smp)

    def _error(self, v: VehicleState, exc: Exception, now: float) -> None:
        g = self.guard
        v.errors += 1
        errs = [t for t in self._errors.get(v.sysid, []) if now - t < 10.0] + [now]
        self._errors[v.sysid] = errs
        g.log({"event": "estimator_error", "sysid": v.sysid, "t_vehicle": v.clock.t, "error": repr(exc)})
        if self.mode == "compensate":
            v.healthy_since = None
            if v.fail_open is None:
                g.fail_open(v, f"estimator error: {type(exc).__name__}")
                g._take_notices()
        else:
            g.event("estimator_error", f"mavguard: estimator error {type(exc).__name__}", "error", v,
                    statustext=True, error=repr(exc))
        self._set_engine(v, self.mode)  # its state may be broken: a fresh one (warm-up again)
        if len(errs) >= 3:
            v.disabled_until = now + 5.0
            self._errors[v.sysid] = []
            g.event("estimator_disabled", "mavguard: estimator off 5 s after repeated errors", "critical",
                    v, statustext=True)

    def _recover(self, v: VehicleState, now: float) -> None:
        if v.fail_open is None or self.mode != "compensate":
            return
        if v.healthy_since is None:
            v.healthy_since = now
            return
        g = self.guard
        if g.opts.signing_key is None and v.sp_signed:
            return  # the GCS signs its setpoints and the guard has no key: nothing to resume
        if now - v.healthy_since >= g.opts.recover_after and not g.stalled(now):
            reason = v.fail_open
            v.fail_open = None
            v.fail_open_since = None
            v.healthy_since = None
            g.event("fail_open_cleared", "mavguard: compensation resumed", "notice", v, statustext=True,
                    after=reason)
