"""Baseline detectors, run offline on what the guard saw in a flight (``record.Recording``).

* ``chi2``: a chi-square test on the innovations of the lag-aware Kalman filter (``kalman.py``);
* ``cusum``: Page's CUSUM on the same innovations (``kalman.py``);
* ``smo``: the sliding-mode observer of the paper's ref. [16] (``smo.py``).

Each gives a statistic per sample; an alarm is the statistic above its threshold,
through the proposed detector's persistence and warm-up (``common.alarm_states``).

**Tuning** (``tune``, run by ``mavguard evaluate --suite legit --tune-baselines OUT``):
once, on the legit suite, each threshold is the smallest that gives the baseline no more
false attack flags per flight hour than the proposed chain raised on the same flights
(a bisection on the threshold).  CUSUM's drift is not tuned: kappa = 1, the mean of
NIS / 6 if the filter's own noise model held (Mehra and Peschon), so the sum climbs only
while the innovations are larger than the filter expects and drains otherwise; its h is
tuned like the others' (for a given false-alarm rate, h fixes the CUSUM's ARL0 =
1 / rate).  The thresholds,
the suite they were tuned on and the rates reached are written to a JSON file
(``configs/baselines.json`` ships one); ``--suite attacks`` reads it.
"""

from __future__ import annotations

import json
import math
from typing import Optional

import numpy as np

from .common import alarm_states, rising
from .kalman import CHI2_WINDOW, chi2_statistic, cusum_statistic, innovations
from .smo import smo_statistic

__all__ = ["BASELINES", "statistics", "tune", "load_tuning", "write_tuning", "false_alarms", "TuningError"]

BASELINES = ("chi2", "cusum", "smo")
CUSUM_DRIFT = 1.0  # E[NIS / 6] under the filter's own model


class TuningError(ValueError):
    pass


def statistics(rec, tuning: dict) -> dict:
    """{name: statistic per sample} for ``rec`` with the tuned parameters."""
    nis = innovations(rec)
    d = tuning["detectors"]
    return {"chi2": chi2_statistic(rec, nis, d["chi2"].get("window_s", CHI2_WINDOW)),
            "cusum": cusum_statistic(rec, nis, d["cusum"]["drift"]),
            "smo": smo_statistic(rec, d["smo"]["rho"])}


def false_alarms(recs: list, stats: list, h: float) -> int:
    """Rising edges of the alarm over the recordings (all legit: every one is false)."""
    return sum(len(rising(alarm_states(r, s, h), r.start)) for r, s in zip(recs, stats))


def _threshold(recs: list, stats: list, hours: float, target: float) -> tuple:
    """The smallest threshold whose false alarms per hour are <= target (bisection on log h)."""
    vals = np.concatenate([s[np.isfinite(s)] for s in stats]) if stats else np.zeros(0)
    hi = float(np.max(vals)) if vals.size else 1.0
    hi = max(hi, 1e-12) * 1.000001
    lo = max(float(np.min(vals[vals > 0])) if (vals > 0).any() else hi * 1e-9, hi * 1e-9)
    rate = lambda h: false_alarms(recs, stats, h) / hours  # noqa: E731
    if rate(lo) <= target:
        return lo, rate(lo)
    for _ in range(48):
        mid = math.sqrt(lo * hi)
        if rate(mid) <= target:
            hi = mid
        else:
            lo = mid
        if hi / lo < 1.0005:
            break
    return hi, rate(hi)


def tune(recs: list, hours: float, target: float, *, rho: Optional[float] = None) -> dict:
    """The baselines' parameters from legitimate recordings of ``hours`` flight hours on
    which the proposed chain raised ``target`` false attack flags per hour."""
    if not recs or hours <= 0:
        raise TuningError("no legitimate flight to tune on")
    rho = float(rho if rho is not None else recs[0].u_max)
    nis = [innovations(r) for r in recs]
    kappa = CUSUM_DRIFT
    out = {"chi2": {"window_s": CHI2_WINDOW}, "cusum": {"drift": round(kappa, 6)}, "smo": {"rho": rho}}
    stats = {"chi2": [chi2_statistic(r, x, CHI2_WINDOW) for r, x in zip(recs, nis)],
             "cusum": [cusum_statistic(r, x, kappa) for r, x in zip(recs, nis)],
             "smo": [smo_statistic(r, rho) for r in recs]}
    for name in BASELINES:
        h, reached = _threshold(recs, stats[name], hours, target)
        out[name].update(threshold=float(f"{h:.6g}"), false_attack_flags_per_hour=round(reached, 2))
    return {"target_false_attack_flags_per_hour": round(target, 2), "flight_hours": round(hours, 4),
            "detectors": out}


def write_tuning(path: str, tuning: dict) -> None:
    with open(path, "w") as fh:
        json.dump(tuning, fh, indent=1, sort_keys=True)
        fh.write("\n")


def load_tuning(path: str) -> dict:
    """A tuning file's content; TuningError (one line) when it is not one."""
    try:
        with open(path) as fh:
            doc = json.load(fh)
    except FileNotFoundError:
        raise TuningError(f"baseline tuning {path} does not exist (make one with "
                          "`mavguard evaluate --suite legit --tune-baselines OUT`)") from None
    except (OSError, ValueError) as exc:
        raise TuningError(f"cannot read baseline tuning {path}: {exc}") from None
    try:
        for name in BASELINES:
            float(doc["detectors"][name]["threshold"])
        float(doc["detectors"]["cusum"]["drift"])
        float(doc["detectors"]["smo"]["rho"])
    except (KeyError, TypeError, ValueError):
        raise TuningError(f"{path} is not a baseline tuning (needs detectors.chi2/cusum/smo.threshold, "
                          "cusum.drift, smo.rho)") from None
    return doc
