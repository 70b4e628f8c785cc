"""``mavguard evaluate --suite attacks``: one attack per flight, and its attack-free twin.

Flight i is the legit suite's flight i (``flights.flight``); it gets one attack of kind
``ATTACK_KINDS[i % len(kinds)]`` with parameters drawn from ``RANGES`` (seeded by the
flight's seed), starting a random fraction (0.1-0.9) into a random maneuver of the
flight and lasting ``LENGTH`` s.  The attack is injected by the mock's in-path attacker
between the guard and the vehicle in the lockstep loop (``lockstep.fly(attack=...,
onset_at=...)``).  The same flight is flown again without it (the twin): before onset
the two are the same flight, bit for bit, so the twin gives the attack's cost (Upsilon_p
added) and a control for every detection figure (does the detector flag the twin in the
same window?).

Detectors: the proposed chain as flown (its flags on the recorded samples), and the
baselines (``baselines/``) run offline on the recording of the same flight: the same
samples, the same setpoints in force.  Per detector and flight:

* false attack flags: rising edges of its alarm before onset (after its warm-up; an
  estimator restart begins a new episode), per hour of flight before onset (from
  takeoff); the proposed chain's false AUD flags likewise;
* detected: its alarm is up at some sample in [onset, until) (a flag already up at onset
  counts, delay 0; the twin's rate in the same window says how often that is chance);
  delay: from onset to that sample;
* the proposed chain's flags are the ones the guard reports (``mismatch.reported_flag``:
  without the attack part of a model mismatch); beside them, per flight, the vehicle's
  echo (``echo_*``: its evidence of a changed setpoint, proxy/echo.py) and the guard's
  alert on either (``guard_*``), and the engine's own pre-onset attack flags;
* ROC: the same on a grid of thresholds around the one in use (the proposed chain's r
  threshold offline on the recorded r, with the same persistence; the baselines' h).
"""

from __future__ import annotations

import math
import random
import statistics
from dataclasses import dataclass
from typing import Optional

import numpy as np

from .baselines import BASELINES
from .baselines import statistics as baseline_statistics
from .baselines.common import alarm_states, rising
from .flights import Flight

__all__ = ["ATTACK_KINDS", "RANGES", "LENGTH", "ONSET_MANEUVERS", "NEEDS", "AttackPlan", "plan", "make_attack",
           "fly_pair", "summarise", "DETECTORS", "R_GRID", "H_FACTORS"]

ATTACK_KINDS = ("bias", "hybrid", "step", "ramp", "drift", "intermittent", "freeze", "disguised", "velocity",
                "accel")
DETECTORS = ("proposed",) + BASELINES

#: the parameter ranges each kind is drawn from (uniform; NED; a direction is a random unit
#: vector with its vertical share scaled by 0.4, or 0.3 for the field offsets)
RANGES = {
    "bias": {"size_m": (0.5, 5.0), "varpi": (0.1, 1.0)},  # Eq. 6: delta_inf, varpi per axis
    "hybrid": {"size_m": (0.5, 4.0), "varpi": (0.1, 1.0), "omega": (0.5, 3.0), "amplitude_m": (0.5, 4.0)},
    "step": {"size_m": (0.5, 5.0)},
    "ramp": {"rate_m_s": (0.2, 2.0), "limit_m": (2.0, 8.0)},
    "drift": {"rate_m_s": (0.02, 0.15)},
    "intermittent": {"size_m": (1.0, 4.0), "on_s": (0.3, 2.0), "off_s": (0.5, 3.0)},
    "freeze": {},
    "disguised": {"share": (0.5, 1.0), "hold_s": (1.0, 4.0)},  # of the AUD bound |D_v| max|dd|
    "velocity": {"size_m_s": (0.3, 3.0)},
    "accel": {"size_m_s2": (0.3, 4.0)},
}
LENGTH = (5.0, 10.0)  # s: how long an attack lasts
ONSET_MANEUVERS = ("hover", "step", "velocity", "accel", "trajectory", "yaw")
#: kinds that only act on setpoints carrying a field: the maneuvers that send it
NEEDS = {"velocity": ("velocity", "accel", "trajectory"), "accel": ("accel", "trajectory")}
#: the ROC's grid: the proposed chain's r threshold [m], the baselines' h as factors of the tuned one
R_GRID = (0.0,) + tuple(0.001 * 2.0 ** k for k in range(0, 12))
H_FACTORS = tuple(2.0 ** (k / 2.0) for k in range(-8, 9))


@dataclass
class AttackPlan:
    kind: str
    segment: int  # the maneuver it starts in
    fraction: float  # how far into it
    length: float  # s
    spec: dict  # the parameters drawn

    @property
    def onset_at(self) -> tuple:
        return (self.segment, self.fraction, self.length)

    def as_dict(self) -> dict:
        return {"kind": self.kind, "segment": self.segment, "fraction": round(self.fraction, 6),
                "length": round(self.length, 6), "spec": self.spec}


def _unit(rng: random.Random, z_share: float) -> tuple:
    while True:
        v = (rng.gauss(0, 1), rng.gauss(0, 1), z_share * rng.gauss(0, 1))
        n = math.sqrt(sum(c * c for c in v))
        if n > 1e-6:
            return tuple(c / n for c in v)


def _r(x: float) -> float:
    return round(x, 6)


def _vec(d: tuple, k: float = 1.0) -> list:
    return [_r(c * k) for c in d]


def plan(f: Flight, kind: str, *, kp=(6.0, 6.0, 6.0), kv=(8.0, 8.0, 15.0), aud_bound=(0.16, 0.08, 0.08)) -> AttackPlan:
    """Flight ``f``'s attack of ``kind``: where it starts, how long it lasts, its parameters.
    ``kp``, ``kv``, ``aud_bound``: the guard's model (what a disguised attack hides inside)."""
    if kind not in ATTACK_KINDS:
        raise ValueError(f"unknown attack kind {kind!r}; choose from {', '.join(ATTACK_KINDS)}")
    rng = random.Random(f"attack:{f.seed}:{kind}")
    allowed = NEEDS.get(kind, ONSET_MANEUVERS)
    cands = [i for i, s in enumerate(f.segments) if i >= 1 and s.kind in allowed]
    if not cands:
        cands = [i for i, s in enumerate(f.segments) if i >= 1 and s.kind in ONSET_MANEUVERS] or [1]
    seg = rng.choice(cands)
    frac = rng.uniform(0.1, 0.9)
    length = rng.uniform(*LENGTH)
    R = RANGES[kind]
    u = lambda key: rng.uniform(*R[key])  # noqa: E731
    if kind == "bias":
        spec = {"delta_inf": _vec(_unit(rng, 0.4), u("size_m")), "varpi": [_r(u("varpi")) for _ in range(3)]}
    elif kind == "hybrid":
        d = _vec(_unit(rng, 0.4), u("size_m"))
        varpi = [_r(u("varpi")) for _ in range(3)]
        w, amp, th = u("omega"), u("amplitude_m"), rng.uniform(-math.pi, math.pi)
        spec = {"delta_inf": d, "varpi": varpi, "W": [[0.0, _r(w)], [_r(-w), 0.0]],
                "V": [[_r(amp * math.cos(th)), 0.0], [_r(amp * math.sin(th)), 0.0], [0.0, 0.0]], "phi0": [0.0, 1.0]}
    elif kind == "step":
        spec = {"magnitude": _vec(_unit(rng, 0.4), u("size_m"))}
    elif kind == "ramp":
        d = _unit(rng, 0.4)
        spec = {"rate": _vec(d, u("rate_m_s")), "limit": _vec(tuple(abs(c) for c in d), u("limit_m"))}
    elif kind == "drift":
        spec = {"rate": _vec(_unit(rng, 0.4), u("rate_m_s"))}
    elif kind == "intermittent":
        spec = {"magnitude": _vec(_unit(rng, 0.4), u("size_m")), "on": _r(u("on_s")), "off": _r(u("off_s"))}
    elif kind == "freeze":
        spec = {}
    elif kind == "disguised":
        spec = {"bound": [_r(b) for b in aud_bound], "share": _r(u("share")), "hold": list(R["hold_s"]),
                "kp": [float(c) for c in kp], "kv": [float(c) for c in kv], "seed": rng.randrange(1 << 30)}
    elif kind == "velocity":
        spec = {"offset": _vec(_unit(rng, 0.3), u("size_m_s")), "field": "velocity"}
    else:
        spec = {"offset": _vec(_unit(rng, 0.3), u("size_m_s2")), "field": "acceleration"}
    return AttackPlan(kind, seg, frac, length, spec)


def make_attack(p: AttackPlan):
    """The attack object the in-path attacker applies (its onset set when the GCS gets there)."""
    from sitl_mock import attack_kinds as K
    from sitl_mock.attacks import Bias, Hybrid, Ramp, Step

    cls = {"bias": Bias, "hybrid": Hybrid, "step": Step, "ramp": Ramp, "drift": K.Drift,
           "intermittent": K.Intermittent, "freeze": K.Freeze, "disguised": K.Disguised,
           "velocity": K.FieldOffset, "accel": K.FieldOffset}[p.kind]
    spec = {k: (tuple(v) if isinstance(v, list) else v) for k, v in p.spec.items()}
    return cls(**spec)


# --- one flight and its twin ----------------------------------------------------------------

def guard_model(config: Optional[str]) -> dict:
    """kp, kv and the AUD bound |D_v| max|dd| of the guard's configuration."""
    from mavguard.options import guard_config

    m = guard_config(config).vehicle_model()
    bound = np.abs(m.D[3:]) @ np.maximum(np.abs(m.dd_lower), np.abs(m.dd_upper))
    return {"kp": tuple(float(c) for c in m.kp), "kv": tuple(float(c) for c in m.kv),
            "aud_bound": tuple(float(c) for c in bound)}


def _first_in(t, states, onset, until) -> Optional[float]:
    idx = np.flatnonzero(states & (t >= onset) & (t < until))
    return None if idx.size == 0 else float(t[idx[0]] - onset)


def _count_before(t, edges, onset) -> int:
    return int(np.count_nonzero(t[edges] < onset))


def _judge(rec, twin, states_a, states_t, onset, until) -> dict:
    """Pre-onset false flags, detection and delay, the twin's flag in the same window."""
    e = rising(states_a, rec.start)
    started = onset is not None
    end = math.inf if not started else onset
    out = {"false_attack_flags": _count_before(rec.t, e, end)}
    if started:
        d = _first_in(rec.t, states_a, onset, until)
        out["detected"] = d is not None
        out["delay_s"] = None if d is None else round(d, 4)
        out["twin_flagged"] = _first_in(twin.t, states_t, onset, until) is not None
    else:
        out.update(detected=None, delay_s=None, twin_flagged=None)
    return out


def _proposed_states(rec, which: str) -> np.ndarray:
    f = rec.flag
    s = (f == 1) | (f == 3) if which == "attack" else (f == 2) | (f == 3)
    return s & rec.armed & ~rec.start


def _tracking(trace_a: list, trace_t: list, onset, until) -> dict:
    """Upsilon_p (mean |p - p_ref| where the GCS sends a position) over [onset, until) in
    the attacked flight and its twin, and the attacked vehicle's distance from the twin's."""
    keys = ("upsilon_p_attacked_m", "upsilon_p_twin_m", "upsilon_p_added_m", "deviation_from_twin_m",
            "max_deviation_from_twin_m")
    if onset is None:
        return dict.fromkeys(keys)
    twin = {row[0]: row for row in trace_t}
    ea, et, dev = [], [], []
    for row in trace_a:
        if not onset <= row[0] < until:
            continue
        tw = twin.get(row[0])
        if tw is None:
            continue
        dev.append(math.dist(row[1:4], tw[1:4]))
        if math.isfinite(row[4]) and math.isfinite(tw[4]):
            ea.append(row[4])
            et.append(tw[4])
    if not dev:
        return dict.fromkeys(keys)
    ya = sum(ea) / len(ea) if ea else None
    yt = sum(et) / len(et) if et else None
    return {"upsilon_p_attacked_m": None if ya is None else round(ya, 5),
            "upsilon_p_twin_m": None if yt is None else round(yt, 5),
            "upsilon_p_added_m": None if ya is None else round(ya - yt, 5),
            "deviation_from_twin_m": round(sum(dev) / len(dev), 5), "max_deviation_from_twin_m": round(max(dev), 5)}


def fly_pair(f: Flight, kind: str, tuning: dict, *, mode: str = "compensate", config: Optional[str] = None,
             gains: Optional[str] = None, plant: Optional[str] = None, model: Optional[dict] = None,
             keep: Optional[dict] = None, attack_plan: Optional[AttackPlan] = None) -> dict:
    """Flight ``f`` with its attack of ``kind`` and without: the per-flight record of the suite.
    ``attack_plan``: this attack instead of the one ``plan`` draws (tests, the budget)."""
    from .lockstep import fly
    from .record import Recorder

    if attack_plan is None:
        p = plan(f, kind, **(model or guard_model(config)))
    else:
        p = attack_plan
        kind = p.kind
    attack = make_attack(p)
    rt, ra = Recorder(), Recorder()
    tr_t, tr_a = [], []
    kt, ka = {}, {}
    twin = fly(f, mode=mode, config=config, gains=gains, plant=plant, stages=[rt], trace=tr_t, keep=kt)
    att = fly(f, mode=mode, config=config, gains=gains, plant=plant, attack=attack, onset_at=p.onset_at,
              stages=[ra], trace=tr_a, keep=ka)
    rec_t, rec_a = rt.recording(), ra.recording()
    a = att.result["attack"]
    onset, until = a["onset"], a["until"]
    if onset is not None:
        until = min(until, ka["gcs"].t_land or until)  # the GCS stops streaming at the landing
    t_takeoff = ka["gcs"].t_takeoff or 0.0
    end_t = ka["gcs"].t_done or ka["vehicle"].t
    pre = (onset if onset is not None else end_t) - t_takeoff
    dets: dict = {}
    roc: dict = {}
    s_p_a, s_p_t = _proposed_states(rec_a, "attack"), _proposed_states(rec_t, "attack")
    dets["proposed"] = _judge(rec_a, rec_t, s_p_a, s_p_t, onset, until)
    aud_a = _proposed_states(rec_a, "aud")
    dets["proposed"]["false_aud_flags"] = _count_before(rec_a.t, rising(aud_a, rec_a.start),
                                                        onset if onset is not None else math.inf)
    dets["proposed"]["aud_in_window"] = None if onset is None else _first_in(rec_a.t, aud_a, onset, until) is not None
    # the vehicle's echo (proxy/echo.py), and the guard's attack alert: the model's reported flag or the echo
    echo_a, echo_t = rec_a.echo & rec_a.armed, rec_t.echo & rec_t.armed
    for key, sa, sb in (("echo", echo_a, echo_t), ("guard", s_p_a | echo_a, s_p_t | echo_t)):
        j = _judge(rec_a, rec_t, sa, sb, onset, until)
        dets["proposed"].update({f"{key}_{k}": j[k] for k in ("false_attack_flags", "detected", "delay_s")})
    dets["proposed"]["engine_false_attack_flags"] = _count_before(
        rec_a.t, rising(((rec_a.engine_flag == 1) | (rec_a.engine_flag == 3)) & rec_a.armed & ~rec_a.start,
                        rec_a.start), onset if onset is not None else math.inf)
    roc["proposed"] = [_roc_point(rec_a, rec_t, rec_a.r, rec_t.r, h, onset, until) for h in R_GRID]
    st_a, st_t = baseline_statistics(rec_a, tuning), baseline_statistics(rec_t, tuning)
    for name in BASELINES:
        h = float(tuning["detectors"][name]["threshold"])
        dets[name] = _judge(rec_a, rec_t, alarm_states(rec_a, st_a[name], h), alarm_states(rec_t, st_t[name], h),
                            onset, until)
        roc[name] = [_roc_point(rec_a, rec_t, st_a[name], st_t[name], h * k, onset, until) for k in H_FACTORS]
    if keep is not None:
        keep.update(recordings=(rec_a, rec_t), traces=(tr_a, tr_t), statistics=(st_a, st_t), results=(att, twin),
                    plan=p, attack=attack)
    return {"index": f.index, "seed": f.seed, "kind": kind, "plan": p.as_dict(), "attack": a,
            "segment_kind": f.segments[p.segment].kind, "started": onset is not None,
            "setpoints_tampered": att.result["attacker"], "pre_onset_s": round(pre, 4), "window_end": until,
            "detectors": dets, **_tracking(tr_a, tr_t, onset, until if onset is not None else None), "roc": roc,
            "stage_errors": att.result["stage_errors"] + twin.result["stage_errors"],
            "estimator_errors": att.result.get("estimator_errors", 0) + twin.result.get("estimator_errors", 0),
            "end": att.result["end"], "twin_end": twin.result["end"],
            "proposed_flags_flown": att.result["false_attack_flags"]}


def _roc_point(rec_a, rec_t, stat_a, stat_t, h, onset, until) -> list:
    sa = alarm_states(rec_a, stat_a, h)
    fa = _count_before(rec_a.t, rising(sa, rec_a.start), onset if onset is not None else math.inf)
    if onset is None:
        return [fa, None]
    return [fa, int(_first_in(rec_a.t, sa, onset, until) is not None)]


# --- the suite's figures --------------------------------------------------------------------

def _pct(xs: list, q: float) -> Optional[float]:
    return None if not xs else round(float(np.percentile(np.asarray(xs, float), q)), 4)


def _block(recs: list, name: str) -> dict:
    started = [r for r in recs if r["started"]]
    d = [r["detectors"][name] for r in started]
    delays = [x["delay_s"] for x in d if x["delay_s"] is not None]
    n = len(started)
    out = {"flights": len(recs), "attacked": n,
           "detected": sum(1 for x in d if x["detected"]),
           "detection_rate": None if not n else round(sum(1 for x in d if x["detected"]) / n, 4),
           "delay_median_s": None if not delays else round(statistics.median(delays), 4),
           "delay_p95_s": _pct(delays, 95),
           "twin_flag_rate": None if not n else round(sum(1 for x in d if x["twin_flagged"]) / n, 4)}
    if name == "proposed":
        for key in ("echo", "guard"):
            dl = [x[f"{key}_delay_s"] for x in d if x.get(f"{key}_delay_s") is not None]
            out[key] = {"detected": sum(1 for x in d if x.get(f"{key}_detected")),
                        "delay_median_s": None if not dl else round(statistics.median(dl), 4),
                        "delay_max_s": None if not dl else round(max(dl), 4),
                        "false_attack_flags": sum(x.get(f"{key}_false_attack_flags") or 0 for x in
                                                  (r["detectors"][name] for r in recs))}
        ups = [r["upsilon_p_added_m"] for r in started if r["upsilon_p_added_m"] is not None]
        dev = [r["deviation_from_twin_m"] for r in started if r["deviation_from_twin_m"] is not None]
        out["upsilon_p_added_m"] = None if not ups else round(sum(ups) / len(ups), 5)
        out["deviation_from_twin_m"] = None if not dev else round(sum(dev) / len(dev), 5)
        out["aud_in_window_rate"] = None if not n else round(sum(1 for x in d if x["aud_in_window"]) / n, 4)
    else:
        out["upsilon_p_added_m"] = out["deviation_from_twin_m"] = out["aud_in_window_rate"] = None
    return out


def summarise(records: list, tuning: dict, kinds: tuple) -> dict:
    """``detectors`` and ``roc`` of the JSON document from the per-flight records."""
    hours = sum(r["pre_onset_s"] for r in records) / 3600.0
    dets, roc = {}, {}
    for name in DETECTORS:
        fa = sum(r["detectors"][name]["false_attack_flags"] for r in records)
        blk = _block(records, name)
        blk.pop("flights")
        d = {"false_attack_flags": fa, "false_attack_flags_per_hour": round(fa / hours, 2) if hours else None,
             "false_aud_flags": (sum(r["detectors"][name]["false_aud_flags"] for r in records)
                                 if name == "proposed" else None),
             "threshold": 0.0 if name == "proposed" else float(tuning["detectors"][name]["threshold"]),
             "pre_onset_hours": round(hours, 4), **blk,
             "by_kind": {k: _block([r for r in records if r["kind"] == k], name) for k in kinds
                         if any(r["kind"] == k for r in records)}}
        dets[name] = d
        grid = [h for h in R_GRID] if name == "proposed" else [
            float(tuning["detectors"][name]["threshold"]) * k for k in H_FACTORS]
        pts = []
        for j, h in enumerate(grid):
            fa_j = sum(r["roc"][name][j][0] for r in records)
            det = [r["roc"][name][j][1] for r in records if r["roc"][name][j][1] is not None]
            pts.append({"threshold": float(f"{h:.6g}"),
                        "false_attack_flags_per_hour": round(fa_j / hours, 2) if hours else None,
                        "detection_rate": None if not det else round(sum(det) / len(det), 4)})
        roc[name] = pts
    return {"detectors": dets, "roc": roc}
