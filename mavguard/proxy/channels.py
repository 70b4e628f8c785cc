"""The guard's decoded channels: the documents of each topic, built once for the two stages
that publish them (the MCAP recording, ``record.py``, and the live view, ``liveview.py``).

Each builder returns ``(document, t_vehicle)``: the JSON document of the topic's schema
(``recording/schemas.py``) and the vehicle time it belongs to (None: none), which the
MCAP stores as ``t_vehicle`` and the live view puts into the document the same way.
Vectors are plain lists: a document may wait in the live view's queue while the engine
reuses its arrays.
"""

from __future__ import annotations

from typing import Optional

import numpy as np

from mavguard.estimation.detector import FLAG_NAMES
from mavguard.protocol.setpoint import setpoint_content

__all__ = ["state", "reference", "forwarded", "estimate", "event", "echo", "setpoint_doc"]


def _l(x):
    """A vector as a list now, None as None."""
    if x is None:
        return None
    tolist = getattr(x, "tolist", None)
    return tolist() if tolist is not None else list(x)


def _opt(x):
    """A setpoint field as floats, its absent components None."""
    return None if x is None else [None if c is None else float(c) for c in x]


def setpoint_doc(sp, rewritten: bool) -> dict:
    c = setpoint_content(sp)
    return {"position": _opt(c.position), "velocity": _opt(c.velocity), "acceleration": _opt(c.acceleration),
            "yaw": c.yaw, "yaw_rate": c.yaw_rate, "type_mask": c.type_mask, "frame": c.coordinate_frame,
            "rewritten": rewritten, "is_force": c.is_force}


def state(v, msg) -> tuple:
    """/guard/state: a LOCAL_POSITION_NED with the attitude at its time."""
    att = v.attitude
    t = msg.time_boot_ms / 1000.0
    return ({"sysid": v.sysid, "p": [msg.x, msg.y, msg.z], "v": [msg.vx, msg.vy, msg.vz],
             "attitude": None if att is None else list(att.at(t)[:3]), "telemetry_rate_hz": v.rate.rate()}, t)


def reference(v, sp, ref, wall: float) -> tuple:
    """/guard/reference: the GCS's setpoint, and whether the guard could use it."""
    doc = setpoint_doc(sp.message(), False)
    doc["sysid"] = v.sysid
    doc["usable"] = ref is not None
    return doc, v.clock.now(wall)


def forwarded(v, sp, wall: float) -> tuple:
    """/guard/forwarded: what the vehicle was sent in its place."""
    doc = setpoint_doc(sp.sent(), sp.new is not None)
    doc["sysid"] = v.sysid
    return doc, v.clock.now(wall)


def estimate(v, out, smp, now: float, est) -> tuple:
    """/guard/flag, /guard/estimate and /guard/residuals of one estimated sample:
    ([(topic, document), ...], t_vehicle)."""
    F_hat = _l(out.F_hat)
    return ([("/guard/flag", {"sysid": v.sysid, "flag": out.flag, "name": FLAG_NAMES[out.flag],
                              "compensated": out.compensated, "compensating": out.compensating,
                              "engine_mode": None if est is None else est.mode,
                              "fail_open": est is not None and est.fail_open is not None,
                              # why compensation is withheld (proxy/mismatch.py: a model mismatch)
                              "withheld": getattr(est, "withheld", None)}),
             ("/guard/estimate", {"sysid": v.sysid, "F_hat": F_hat, "u_c": _l(out.u_c),
                                  "F_hat_norm": float(np.linalg.norm(out.F_hat)),
                                  "sample_age_ms": 1000.0 * (now - smp.wall)}),
             ("/guard/residuals", {"sysid": v.sysid, "e_p": _l(out.e_p), "x_tilde": _l(out.x_tilde), "r": out.r,
                                   "upper": _l(out.upper), "lower": _l(out.lower), "sigma": _l(out.sigma),
                                   "restarted": out.restarted})], out.t)


def _finite(x):
    return x if x is not None and x == x and x not in (float("inf"), float("-inf")) else None


def echo(v, msg, verdict, evidence: bool) -> tuple:
    """/guard/echo: one POSITION_TARGET_LOCAL_NED and the echo stage's verdict on it
    (proxy/echo.py): separate evidence from the estimator's /guard/flag."""
    m = msg.type_mask
    return ({"sysid": v.sysid, "status": verdict.status, "reason": verdict.reason, "evidence": evidence,
             "excess": _finite(verdict.excess), "field": verdict.field, "candidates": verdict.candidates,
             "matched_t": verdict.matched_t, "delay_s": verdict.delay, "type_mask": m,
             "position": None if m & 0x007 else [msg.x, msg.y, msg.z],
             "velocity": None if m & 0x038 else [msg.vx, msg.vy, msg.vz],
             "acceleration": None if m & 0x1C0 else [msg.afx, msg.afy, msg.afz]}, verdict.t)


def event(ev: dict) -> tuple:
    """/guard/events: one guard event."""
    extra = {k: val for k, val in ev.items() if k not in ("event", "severity", "text", "t_vehicle")}
    return {"severity": ev["severity"], "kind": ev["event"], "text": ev["text"], **extra}, ev.get("t_vehicle")


def with_time(doc: dict, t_vehicle: Optional[float]) -> dict:
    """The document as the MCAP stores it: ``t_vehicle`` in it, when there is one."""
    if t_vehicle is not None:
        doc["t_vehicle"] = t_vehicle
    return doc
