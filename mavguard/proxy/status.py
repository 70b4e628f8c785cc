"""Status: one line on stderr every ``status_interval`` wall seconds, and ``/guard/status``.

    mavguard: sys 1 px4 offboard | flag 1 under attack, compensated | |F_hat| 3.21 m/s^2 |
    telemetry 49.9 Hz | frames gcs>veh 1234 veh>gcs 5678 rewritten 200 | estimator 231 us

(one line; a vehicle that is paused says why instead of the flag; the model in force
closes it: ``model px4 kp 1.71/1.71/4 (vehicle)``; ``| MODEL MISMATCH`` before it while the
mismatch stage's verdict stands, and the flag without its attack part then).  The same numbers go to the
``status`` hook as a dict, which the record stage writes to ``/guard/status``; each
vehicle's entry is its summary (``Guard.summary``), with the model in force under
"model": every value and its source (params stage).  With several vehicles on the link
the document's own ``telemetry_rate_hz`` and ``estimator_cost_us`` are the worst of them
(the lowest rate, the highest mean cost), so that one vehicle's starving telemetry is not
hidden behind another's; each vehicle's own figures are under "vehicles".
"""

from __future__ import annotations

import sys
from typing import Callable, Optional

import numpy as np

from mavguard.estimation.detector import FLAG_NAMES

from .mismatch import reported_flag

__all__ = ["StatusStage"]


def _model_part(model: Optional[dict]) -> str:
    """`` | model px4 kp 1.71/1.71/4 (vehicle)``: the structure and the gain in force."""
    if not model:
        return ""
    kp = model.get("kp") or {}
    val, src = kp.get("value"), (kp.get("source") or "").split(":")[0]
    gains = "" if not val else " kp " + "/".join(f"{x:g}" for x in val) + f" ({src})"
    return f" | model {(model.get('structure') or {}).get('value')}{gains}"


def _echo_part(echo: Optional[dict]) -> str:
    """`` | echo MISMATCH``: the vehicle's echo is separate evidence (proxy/echo.py), said apart
    from the flag; `` | echo ok 12/12`` otherwise (matched / judged)."""
    if not echo:
        return ""
    if echo.get("evidence"):
        return " | echo MISMATCH"
    judged = echo.get("matched", 0) + echo.get("mismatched", 0)
    return f" | echo ok {echo.get('matched', 0)}/{judged}"


def _mismatch_part(mm: Optional[dict]) -> str:
    """`` | MODEL MISMATCH``: the vehicle flies the setpoints sent but not as modelled
    (proxy/mismatch.py): no attack flag or correction on the model."""
    return " | MODEL MISMATCH" if mm and mm.get("standing") else ""


class StatusStage:
    def __init__(self, estimators, interval: float, write: Optional[Callable[[str], None]] = None):
        self.estimators = estimators  # detect.Estimators
        self.interval = interval
        self.write = write or (lambda line: print(line, file=sys.stderr, flush=True))
        self.guard = None
        self._next: Optional[float] = None

    def attach(self, guard) -> None:
        self.guard = guard

    def tick(self, now: float) -> None:
        if self.interval <= 0:
            return
        if self._next is None:
            self._next = now + self.interval
            return
        if now < self._next:
            return
        self._next = now + self.interval
        self.emit()

    def emit(self) -> dict:
        g = self.guard
        link = g.link_stats()
        parts = []
        vehicles = {}
        for v in list(g.vehicles.values()):
            est = self.estimators.get(v.sysid)
            out = None if est is None else est.out
            s = g.summary(v)
            vehicles[str(v.sysid)] = s
            head = f"sys {v.sysid} {v.name} {v.mode}"
            if out is None or not est.active:
                state = f"paused: {est.pause_reason}" if est is not None and est.pause_reason else "waiting"
                fpart = ""
            else:
                flag = reported_flag(self.estimators, v.sysid, out.flag)
                state = f"flag {flag} {FLAG_NAMES[flag]}" + (", compensated" if out.compensated and flag in (1, 3)
                                                             else "")
                if est.fail_open:
                    state += " [FAIL-OPEN]"
                fpart = f" | |F_hat| {float(np.linalg.norm(out.F_hat)):.2f} m/s^2"
            rate = s["telemetry_rate_hz"]
            cost = s.get("step_cost_us")
            parts.append(f"{head} | {state}{fpart} | telemetry {'-' if rate is None else f'{rate:.1f}'} Hz"
                         f" | estimator {'-' if cost is None else cost['mean']} us" + _echo_part(s.get("echo"))
                         + _mismatch_part(s.get("model_mismatch"))
                         + _model_part(s.get("model")))
        frames = (f"frames gcs>veh {link.get('frames_gcs_to_vehicle', 0)} veh>gcs "
                  f"{link.get('frames_vehicle_to_gcs', 0)} rewritten {link.get('setpoints_rewritten', 0)}")
        line = "mavguard: " + (" || ".join(parts) if parts else "no vehicle yet") + " | " + frames
        self.write(line)
        rates = [s["telemetry_rate_hz"] for s in vehicles.values() if s["telemetry_rate_hz"] is not None]
        costs = [s["step_cost_us"]["mean"] for s in vehicles.values() if s.get("step_cost_us") is not None]
        doc = {"frames_gcs_to_vehicle": link.get("frames_gcs_to_vehicle", 0),
               "frames_vehicle_to_gcs": link.get("frames_vehicle_to_gcs", 0),
               # the worst vehicle's (module docstring); with one vehicle, its own
               "telemetry_rate_hz": min(rates) if rates else None,
               "estimator_cost_us": max(costs) if costs else None,
               "fail_open_events": g.counters["fail_open_events"],
               "setpoints_rewritten": link.get("setpoints_rewritten", 0),
               "garbage_bytes": link.get("garbage_bytes", 0), "vehicles": vehicles}
        g.dispatch("status", doc)
        return doc
