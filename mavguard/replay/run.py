"""``mavguard replay``: a recorded flight through the daemon's own guard, offline.

The events of the file (``source.py``) go through ``proxy.guard.Guard`` with the
daemon's detect stage, on a clock that is the file's own receive times, so every
decision the live guard made about a sample -- which vehicle, which reference
(type_mask, hold between messages, stale after ``ref_timeout``), which ATTITUDE,
pause while the vehicle is not tracking setpoints, restart on a reboot -- is made
again by the same code.  The engine calls it would have made are collected and run
with ``Engine.run_log`` (the same results as stepping, faster): the same flags at the
same vehicle timestamps and the same F_hat to round-off, given the same
configuration and mode (an MCAP recording carries both).
"""

from __future__ import annotations

import gc
import time
from dataclasses import dataclass, field
from typing import Callable, Optional

import numpy as np

from ..estimation.calllog import RESTART, CallLog, CallRecorder
from ..estimation.engine import Engine
from ..proxy.detect import DetectStage, Estimators
from ..proxy.guard import Guard, GuardOptions
from ..proxy.params import ParamsStage
from .analysis import Track
from .source import SourceInfo, events

_ZERO = np.zeros(3)


class _Out:
    """What a collecting engine returns to the detect stage (nothing to compensate with)."""

    F_hat = _ZERO
    u_c = _ZERO
    compensating = False
    compensated = False
    restarted = False
    flag = 0


class _Collect(CallRecorder):
    """Stands in for the engine during the pass through the guard: records its calls
    (``CallRecorder``: as columns, the CallLog they make is ``log()``)."""

    def __init__(self, mode: str):
        super().__init__()
        self.mode = mode
        self.t: Optional[float] = None
        self.restarts = 0

    def step(self, t, p, v, ref, attitude=None):
        CallRecorder.step(self, t, p, v, ref, attitude)
        self.t = t
        return _Out

    def restart(self) -> None:
        CallRecorder.restart(self)
        self.t = None
        self.restarts += 1


class _Events:
    """Keeps the guard's events (pauses, reboots, unusable references) for the report."""

    def __init__(self):
        self.events: list[dict] = []

    def event(self, ev: dict) -> None:
        self.events.append(ev)


@dataclass
class VehicleReplay:
    sysid: int
    autopilot: str
    track: Optional[Track]
    counters: dict
    pauses: dict = field(default_factory=dict)  # reason -> count
    ref_problems: dict = field(default_factory=dict)
    mode: str = "monitor"
    engine_us: float = 0.0


@dataclass
class VehicleCalls:
    """One vehicle's engine calls and what the report says about it."""

    sysid: int
    autopilot: str
    log: CallLog
    counters: dict  # telemetry_samples, estimated, ... (VehicleReplay.counters)
    pauses: dict = field(default_factory=dict)  # reason -> count ("estimator_paused")
    ref_problems: dict = field(default_factory=dict)  # reason -> count ("reference_unusable")


@dataclass
class Replay:
    info: SourceInfo
    vehicles: dict  # sysid -> VehicleReplay
    events: list
    wall_s: float
    mode: str


def _options() -> GuardOptions:
    """The guard's options in a replay."""
    return GuardOptions(mode="monitor", request_rates=False, status_interval=0.0)


def replay(path: str, engine_config: Callable[[str], object], mode: Optional[str] = None,
           use_attitude: bool = True, progress: Optional[Callable[[int], None]] = None) -> Replay:
    """Run the file's events through the guard and the engine.

    ``engine_config(mode)`` gives the EngineConfig for "monitor" or "compensate";
    ``mode`` None: compensate when the file holds rewritten setpoints or the guard's own
    correction refreshes (the live guard compensated: a one-shot goto is only refreshed,
    never rewritten), else what the recording's metadata says, else monitor.
    """
    t0 = time.perf_counter()
    # the cyclic collector is off throughout, as in the guard pass: the call log's columns
    # and the engine's runs make few cycles and many short-lived containers while the pass's
    # records (the references, the samples) are alive, which each collection walks again
    collecting = gc.isenabled()
    gc.disable()
    try:
        info, calls, evs = guard_pass(path, use_attitude, progress)
        run_mode = mode
        if run_mode is None:
            live = (info.metadata.get("mavguard") or {}).get("mode") if info.metadata else None
            run_mode = ("compensate" if info.rewritten or info.guard_setpoints else
                        live if live in ("monitor", "compensate") else "monitor")
        vehicles = {}
        for sysid, vc in calls.items():
            track, us = _run_engine_log(vc.log, engine_config(run_mode), sysid)
            vehicles[sysid] = VehicleReplay(sysid, vc.autopilot, track, vc.counters, vc.pauses, vc.ref_problems,
                                            run_mode, us)
    finally:
        if collecting:
            gc.enable()
    return Replay(info, vehicles, evs, time.perf_counter() - t0, run_mode)


def guard_pass(path: str, use_attitude: bool = True,
               progress: Optional[Callable[[int], None]] = None) -> tuple[SourceInfo, dict, list]:
    """The file's events through the guard and the detect stage, the engine calls collected:
    (what reading found, sysid -> VehicleCalls, the guard's events)."""
    info, stream = events(path, progress)
    calls, evs = guard_calls(stream, use_attitude)
    return info, calls, evs


def guard_calls(stream, use_attitude: bool = True, config=None) -> tuple[dict, list]:
    """Batches of guard events (in arrival order) through the guard and the detect stage:
    the engine calls it made per vehicle (sysid -> VehicleCalls) and the guard's events.
    The params stage reads the recorded PARAM_VALUEs as the live guard did (it sends
    nothing): its "model" events say which model the live guard had in force, on
    ``config`` (a GuardConfig; None: the defaults)."""
    from ..config import GuardConfig

    estimators = Estimators(_Collect, "monitor")
    ev = _Events()
    # on the events' clock: every deadline (a sample waiting for its ATTITUDE) is met
    # before the first event received after it, as live, whatever the batch
    errors: list = []  # the guard's log: kept only for a stage's failure, which ends the replay
    params = ParamsStage(config if config is not None else GuardConfig.load(None), estimators, request=False)
    guard = Guard(_options(), [DetectStage(estimators), params, ev], clock=None,
                  log=lambda line: errors.append(line) if '"stage_error"' in line else None,
                  use_attitude=use_attitude)
    process = guard.process
    # the pass makes a few hundred thousand short-lived, acyclic records: the cyclic
    # collector would walk them again and again (half the pass's time) for nothing
    collecting = gc.isenabled()
    gc.disable()
    try:
        for batch in stream:
            process(batch)
    finally:
        if collecting:
            gc.enable()
    if guard.counters["stage_errors"]:
        # a stage that raises is logged and skipped live (the link must stay up); in a
        # replay it means the calls collected are not the live guard's: say so, loudly
        raise RuntimeError(f"replay: {guard.counters['stage_errors']} guard stage errors, first: {errors[:1]}")
    guard.done()
    vehicles = {}
    for sysid, v in guard.vehicles.items():
        est = estimators.get(sysid)
        calls = est.engine if est is not None else CallRecorder()
        if v.autopilot is None and not len(calls):
            continue
        pauses, probs = {}, {}
        for e in ev.events:
            if e.get("sysid") != sysid:
                continue
            if e["event"] == "estimator_paused":
                pauses[e.get("reason", "?")] = pauses.get(e.get("reason", "?"), 0) + 1
            if e["event"] == "reference_unusable":
                probs[e.get("reason", "?")] = probs.get(e.get("reason", "?"), 0) + 1
        log = calls.log()
        vehicles[sysid] = VehicleCalls(sysid, v.name, log, {
            "telemetry_samples": v.samples,
            "estimated": len(log),  # the steps
            "out_of_order": v.out_of_order, "reboots": v.reboots,
            "setpoints": v.setpoints, "setpoints_unusable": v.setpoints_unusable,
            "mode_last": v.mode, "armed_last": v.armed}, pauses, probs)
    return vehicles, ev.events


def _run_engine_log(log: CallLog, cfg, sysid: int) -> tuple[Optional[Track], float]:
    """One vehicle's calls through one real engine (``Engine.run_log``); the track the
    report and the plots read, and the engine's cost per sample [us]."""
    n = len(log)
    if not n:
        return None, 0.0
    t0 = time.perf_counter()
    res = Engine(cfg).run_log(log)
    us = 1e6 * (time.perf_counter() - t0) / n
    pd = log.ref_p[log.ref]
    ad = np.nan_to_num(log.ref_a[log.ref], nan=0.0)
    # where the chain restarted: the first sample after each restart the guard made (a
    # pause, a reboot) and each sample the engine restarted at itself (a gap, time back)
    guard_restarts = log.ev_before[(log.ev_ref == RESTART) & (log.ev_before < n)]
    restarts = set(log.t[guard_restarts].tolist()) | set(res.t[res.restarted].tolist())
    track = Track(sysid, res.t.copy(), log.p.copy(), log.v.copy(), pd, ad, log.att[:, :3].copy(),
                  res.flag, res.compensated, res.compensating, res.F_hat, res.u_c, res.e_p, res.x_tilde,
                  res.r, res.upper, res.lower, sorted(restarts))
    return track, us
