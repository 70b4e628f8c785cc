"""``mavguard replay``: a recorded flight through the daemon's own guard, offline.

The entries of the file (``source.py``) go through ``proxy.guard.Guard`` with the
daemon's detect stage, on a clock that is the file's own receive times, so every
decision the live guard made about a sample -- which vehicle, which reference
(type_mask, hold between messages, stale after ``ref_timeout``), which ATTITUDE,
pause while the vehicle is not tracking setpoints, restart on a reboot -- is made
again by the same code.  The engine calls it would have made are collected and run
with ``Engine.run`` (the same results as stepping, faster): the same flags at the
same vehicle timestamps and the same F_hat to round-off, given the same
configuration and mode (an MCAP recording carries both).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Optional

import numpy as np

from ..estimation.engine import FORWARDED, Engine
from ..protocol import decode
from ..protocol.errors import ProtocolError
from ..proxy.detect import DetectStage
from ..proxy.guard import Guard, GuardOptions
from ..proxy.vehicle import interpret_setpoint
from .analysis import Track
from .source import GUARD_SP, SourceInfo, entries

_ZERO = np.zeros(3)


class _Out:
    """What a collecting engine returns to the detect stage (nothing to compensate with)."""

    F_hat = _ZERO
    u_c = _ZERO
    compensating = False
    compensated = False
    flag = 0


class _Collect:
    """Stands in for the engine during the pass through the guard: records its calls."""

    def __init__(self, mode: str):
        self.mode = mode
        self.calls: list = []  # (t, p, v, ref, attitude) or None for a restart
        self.t: Optional[float] = None
        self.restarts = 0

    def step(self, t, p, v, ref, attitude=None):
        self.calls.append((t, p, v, ref, attitude))
        self.t = t
        return _Out

    def restart(self) -> None:
        self.calls.append(None)
        self.t = None
        self.restarts += 1

    def forwarded(self, ref, t=None) -> None:
        self.calls.append((FORWARDED, ref, t))


def _tell(v, sp, wall: float) -> None:
    """What the live compensate stage does after a refresh: the engine hears what was sent."""
    ref, _ = interpret_setpoint(sp, v.autopilot)
    if ref is not None and v.engine is not None and hasattr(v.engine, "forwarded"):
        v.engine.forwarded(ref, v.clock.now(wall))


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
class Replay:
    info: SourceInfo
    vehicles: dict  # sysid -> VehicleReplay
    events: list
    wall_s: float
    mode: str
    other_systems: dict  # sysid -> what it was (GCS, companion...) from HEARTBEATs


def replay(path: str, engine_config: Callable[[str], object], mode: Optional[str] = None,
           use_attitude: bool = True, progress: Optional[Callable[[int], None]] = None) -> Replay:
    """Run the file's entries through the guard and the engine.

    ``engine_config(mode)`` gives the EngineConfig for "monitor" or "compensate";
    ``mode`` None: compensate when the file holds rewritten setpoints (the live guard
    compensated), else what the recording's metadata says, else monitor.
    """
    t0 = time.perf_counter()
    info, stream = entries(path, progress)

    def make(m: str):
        c = _Collect(m)
        return c

    chosen = {"mode": mode}
    detect = DetectStage(lambda m: make(m), "monitor")
    ev = _Events()
    now = [0.0]
    guard = Guard(GuardOptions(mode="monitor", request_rates=False, status_interval=0.0),
                  [detect, ev], clock=lambda: now[0], log=lambda line: None,
                  use_attitude=use_attitude)
    batch = []
    for entry in stream:
        wall = entry[2]
        deadline = guard.next_deadline()
        if deadline is not None and deadline <= wall:
            now[0] = deadline
            guard.idle(deadline)
        now[0] = wall
        if entry[0] == GUARD_SP:
            _guard_setpoint(guard, entry[3], wall)
            continue
        batch.append(entry)
        guard.process(batch)
        batch.clear()
    guard.done()
    if chosen["mode"] is None:
        live = (info.metadata.get("mavguard") or {}).get("mode") if info.metadata else None
        chosen["mode"] = "compensate" if info.rewritten else (live if live in ("monitor", "compensate") else "monitor")
    run_mode = chosen["mode"]
    others = {}
    vehicles = {}
    for sysid, v in guard.vehicles.items():
        eng = v.engine
        calls = eng.calls if isinstance(eng, _Collect) else []
        if v.autopilot is None and not calls:
            continue
        track, us = _run_engine(calls, engine_config(run_mode), sysid)
        pauses, probs = {}, {}
        for e in ev.events:
            if e.get("sysid") != sysid:
                continue
            if e["event"] == "estimator_paused":
                pauses[e.get("reason", "?")] = pauses.get(e.get("reason", "?"), 0) + 1
            if e["event"] == "reference_unusable":
                probs[e.get("reason", "?")] = probs.get(e.get("reason", "?"), 0) + 1
        vehicles[sysid] = VehicleReplay(sysid, v.name, track, {
            "telemetry_samples": v.samples,
            "estimated": sum(1 for c in calls if c is not None and c[0] is not FORWARDED),
            "skipped": v.skipped, "out_of_order": v.out_of_order, "reboots": v.reboots,
            "setpoints": v.setpoints, "setpoints_unusable": v.setpoints_unusable,
            "mode_last": v.mode, "armed_last": v.armed}, pauses, probs, run_mode, us)
    return Replay(info, vehicles, ev.events, time.perf_counter() - t0, run_mode, others)


def _guard_setpoint(guard, raw: bytes, wall: float) -> None:
    """A correction the live guard sent on its own: in force at the vehicle from then on."""
    from ..protocol import parse_frame

    try:
        sp = decode(parse_frame(raw))
    except ProtocolError:
        return
    v = guard.target(sp.target_system) if sp is not None else None
    if v is not None:
        _tell(v, sp, wall)


def _run_engine(calls: list, cfg, sysid: int) -> tuple[Optional[Track], float]:
    """The collected engine calls through one real engine (restarts where the guard restarted it)."""
    samples = [c for c in calls if c is not None and c[0] is not FORWARDED]
    if not samples:
        return None, 0.0
    engine = Engine(cfg)
    outs, restarts = [], []
    seg: list = []
    t0 = time.perf_counter()
    for c in calls + [None]:
        if c is not None:
            seg.append(c)
            continue
        if seg:
            outs.extend(engine.run(seg))
            seg = []
        if engine.t is not None:
            restarts.append(engine.t)
            engine.restart()
    us = 1e6 * (time.perf_counter() - t0) / len(samples)
    n = len(samples)
    t = np.fromiter((s[0] for s in samples), float, n)
    P = np.array([s[1] for s in samples], dtype=float)
    V = np.array([s[2] for s in samples], dtype=float)
    pd = np.full((n, 3), np.nan)
    ad = np.zeros((n, 3))
    att = np.full((n, 3), np.nan)
    for k, s in enumerate(samples):
        ref = s[3]
        if ref.position is not None:
            pd[k] = ref.position
        if ref.acceleration is not None:
            ad[k] = ref.acceleration
        if s[4] is not None:
            att[k] = s[4][:3]
    restarts.extend(float(o.t) for o in outs if o.restarted)
    track = Track(sysid, t, P, V, pd, ad, att,
                  np.fromiter((o.flag for o in outs), int, n),
                  np.fromiter((o.compensated for o in outs), bool, n),
                  np.fromiter((o.compensating for o in outs), bool, n),
                  np.array([o.F_hat for o in outs]), np.array([o.u_c for o in outs]),
                  np.array([o.e_p for o in outs]), np.array([o.x_tilde for o in outs]),
                  np.fromiter((o.r for o in outs), float, n),
                  np.array([o.upper for o in outs]), np.array([o.lower for o in outs]),
                  sorted(set(restarts)))
    return track, us
