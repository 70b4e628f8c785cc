"""Alert: tell the operator.  A STATUSTEXT to the GCS and a structured log line.

On every flag transition (the detector's verdict, or its "compensated" sub-state;
not during the detector's warm-up after a start, a pause or an engine restart, when
it has no verdict)
it logs one JSON line on stderr and sends a STATUSTEXT to the GCS from the
vehicle's system id (component ``--compid``, the guard), so the GCS shows it as the
vehicle's message.  Severity by flag:

    flag 0 safe                      NOTICE (5)
    flag 2 under AUD                 WARNING (4)
    flag 1 under attack, compensated WARNING (4)
    flag 1 under attack              CRITICAL (2)
    flag 3 under AUD and attack      CRITICAL (2)

Other events (fail-open, reboot, telemetry rate too low, unverified telemetry...)
carry their own severity and say whether they go to the GCS.  STATUSTEXTs are
rate-limited per vehicle: a burst of 3, then one per ``alert_interval`` wall
seconds; when the budget is spent the newest flag state waits and goes out as
soon as it is available (an intermediate state that was superseded is only logged).

The flag reported is the engine's without its attack part while the mismatch stage
judges the evidence a model mismatch (``mismatch.reported_flag``): the vehicle's echo shows
it flies exactly what the guard sent (proxy/mismatch.py, docs/echo.md).
"""

from __future__ import annotations

from typing import Optional

import numpy as np

from mavguard.estimation.detector import FLAG_NAMES
from mavguard.protocol.build import statustext_messages

from .detect import Estimators
from .guard import GCS
from .mismatch import reported_flag

__all__ = ["AlertStage", "flag_text", "flag_severity", "echo_text"]

BURST = 3


def flag_severity(flag: int, compensated: bool) -> int:
    if flag == 0:
        return 5
    if flag == 2 or (flag == 1 and compensated):
        return 4
    return 2


def flag_text(flag: int, compensated: bool, f_norm: Optional[float]) -> str:
    f = "" if f_norm is None else f" |F|={f_norm:.1f}"
    if flag == 0:
        return "mavguard: safe"
    if flag == 1:
        return ("mavguard: attack compensated" if compensated else "mavguard: ATTACK on setpoints") + f
    if flag == 2:
        return "mavguard: disturbance (AUD)"
    return "mavguard: ATTACK and disturbance" + ("" if not compensated else ", comp.") + f


def echo_text(mismatch: bool, excess: Optional[float], field: Optional[str] = None) -> str:
    """The echo stage's reason (proxy/echo.py, docs/echo.md): the vehicle reports flying a
    setpoint the guard never sent (CRITICAL), or its echoes match again (NOTICE)."""
    if not mismatch:
        return "mavguard: echo matches the setpoints sent again"
    what = "" if field is None else f" {field}"
    by = "" if excess is None else f" by {excess:.3g}"
    return f"mavguard: SETPOINT CHANGED ON THE LINK: vehicle echo{what} differs{by}"


class _Bucket:
    def __init__(self, interval: float, now: float):
        self.interval = interval
        self.tokens = float(BURST)
        self.t = now

    def take(self, now: float) -> bool:
        if self.interval <= 0:
            return True
        self.tokens = min(BURST, self.tokens + (now - self.t) / self.interval)
        self.t = now
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        return False


class AlertStage:
    def __init__(self, estimators: Estimators, statustext: bool = True, warmup: float = 1.0):
        self.estimators = estimators
        self.statustext = statustext
        self.warmup = warmup  # the detector's warm-up: no verdict to report during it
        self.guard = None
        self._buckets: dict = {}
        self._pending: dict = {}  # sysid -> (text, severity) of the newest flag state not yet sent
        self.transitions: list = []  # (sysid, t_vehicle, flag, compensated)
        self._flag: dict = {}  # sysid -> (flag, compensated) last reported
        self._chunk_id = 0

    def attach(self, guard) -> None:
        self.guard = guard

    def _bucket(self, sysid) -> _Bucket:
        b = self._buckets.get(sysid)
        if b is None:
            b = self._buckets[sysid] = _Bucket(self.guard.opts.alert_interval, self.guard.clock())
        return b

    def _statustext(self, sysid: Optional[int], text: str, severity: int) -> None:
        self._chunk_id = self._chunk_id % 0xFFFF + 1
        for msg in statustext_messages(text, severity, self._chunk_id):
            if self.guard.send(GCS, msg, sysid) is not None:
                self.guard.counters["statustext_sent"] += 1

    def estimate(self, v, out, smp) -> None:
        est = self.estimators.get(v.sysid)
        started = None if est is None else est.started_t
        if started is not None and out.t - started < self.warmup:
            return  # warming up (after a start, a pause or a restart): no verdict yet
        flag = reported_flag(self.estimators, v.sysid, out.flag)  # without a model mismatch's attack
        comp = out.compensated and flag in (1, 3)
        key = (flag, comp)
        prev = self._flag.get(v.sysid)
        if key == prev:
            return
        self._flag[v.sysid] = key
        g = self.guard
        f_norm = float(np.linalg.norm(out.F_hat))
        self.transitions.append((v.sysid, out.t, flag, comp))
        g.log({"event": "flag", "sysid": v.sysid, "t_vehicle": round(out.t, 4), "flag": flag,
               "name": FLAG_NAMES[flag], "compensated": comp,
               **({} if flag == out.flag else {"engine_flag": out.flag, "why": "model mismatch"}),
               "compensating": out.compensating, "previous": None if prev is None else list(prev),
               "F_hat": [round(float(x), 4) for x in out.F_hat], "F_hat_norm": round(f_norm, 4),
               "r": round(float(out.r), 6), "e_p_norm": round(float(np.linalg.norm(out.e_p)), 4)})
        if not self.statustext or (prev is None and flag == 0):
            return  # the first "safe" is not news
        text = flag_text(flag, comp, f_norm if flag in (1, 3) else None)
        sev = flag_severity(flag, comp)
        if self._bucket(v.sysid).take(g.clock()):
            self._pending.pop(v.sysid, None)
            self._statustext(v.sysid, text, sev)
        else:
            self._pending[v.sysid] = (text, sev)

    def event(self, ev: dict) -> None:
        g = self.guard
        g.log({k: val for k, val in ev.items() if k != "statustext"})
        if self.statustext and ev.get("statustext"):
            sysid = ev.get("sysid")
            if sysid is None or self._bucket(sysid).take(g.clock()):
                self._statustext(sysid, ev["text"][:150], ev["severity"])

    def tick(self, now: float) -> None:
        for sysid in list(self._pending):
            if self._bucket(sysid).take(now):
                text, sev = self._pending.pop(sysid)
                self._statustext(sysid, text, sev)
