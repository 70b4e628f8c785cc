"""``mavguard evaluate --suite budget``: how far an attacker can push the vehicle unseen.

For each vehicle and telemetry noise level, a hover flight (the legit suite's GCS, an
``enter`` of 2 s and a 28 s hover, 25 Hz setpoints) is attacked from 3 s into the hover
for ``WINDOW`` s along x, with:

* ``bias``: Eq. 6, delta = a (1 - exp(-varpi tau)), size a searched for each varpi of
  ``VARPI`` (the rate of the bias);
* ``ramp``: delta = s tau, slope s from 0.2 m/s up;
* ``drift``: the same below 0.2 m/s (a creep; ``attack_kinds.Drift``).

The deviation is the vehicle's true distance from the position the GCS asks for (the
mock's truth, every 20 ms).  For each attack: was the attack flag raised in the window,
the largest deviation before it rose (the whole window when it did not), and the
deviation held at the end of the window when it never rose (the mean over its last
second).  The search per family (and varpi): a geometric grid of magnitudes, then a
bisection between the largest magnitude never flagged and the smallest flagged above it
(``REFINE`` steps; it assumes a larger attack of the same shape is not harder to see).
The budget is the largest of each over the search: "before the flag" and "held unseen".

Noise: the mock's telemetry noise sigma_p (sigma_v = 2.5 sigma_p), and the guard is told
(its configuration's [telemetry] sigma_p, sigma_v), as a deployment on that vehicle would
be: an untold noise makes the guard flag a hover within seconds (docs/evaluation.md).
"""

from __future__ import annotations

import math
import re
import tempfile
from pathlib import Path
from typing import Optional

__all__ = ["run", "search", "attack_flight", "one", "print_table", "FAMILIES", "VARPI", "WINDOW"]

WINDOW = 12.0  # s of attack
ONSET_INTO_HOVER = 3.0  # s
VARPI = (0.2, 0.5, 2.0)  # 1/s: the bias rates searched
FAMILIES = {  # family -> geometric grid of the magnitude (m, m/s)
    "bias": (0.01, 10.0, 10),
    "ramp": (0.2, 5.0, 5),
    "drift": (0.002, 0.2, 6),
}
REFINE = 4
SIGMA_V_PER_P = 2.5


def attack_flight(vehicle: str, autopilot: str, sigma_p: float):
    from .flights import Flight, Segment

    return Flight(index=0, seed=1009, vehicle=vehicle, autopilot=autopilot, duration=40.0, rate=25.0, phase=0.004,
                  altitude=4.0, sigma_p=sigma_p, sigma_v=SIGMA_V_PER_P * sigma_p,
                  segments=[Segment("enter", 2.0), Segment("hover", ONSET_INTO_HOVER + WINDOW + 2.0)])


def _attack(family: str, a: float, varpi: Optional[float]):
    from sitl_mock.attack_kinds import Drift
    from sitl_mock.attacks import Bias, Ramp

    if family == "bias":
        return Bias(varpi=(varpi, varpi, varpi), delta_inf=(a, 0.0, 0.0))
    if family == "ramp":
        return Ramp(rate=(a, 0.0, 0.0))
    return Drift(rate=(a, 0.0, 0.0))


def one(vehicle: str, autopilot: str, sigma_p: float, family: str, a: float, varpi: Optional[float], *,
        mode: str = "compensate", config: Optional[str] = None, gains: Optional[str] = None) -> dict:
    """One attacked hover: flagged?, deviations before the flag and held."""
    from .lockstep import fly

    f = attack_flight(vehicle, autopilot, sigma_p)
    trace: list = []
    r = fly(f, mode=mode, config=config, gains=gains, attack=_attack(family, a, varpi),
            onset_at=(1, ONSET_INTO_HOVER / f.segments[1].duration, WINDOW), trace=trace).result
    onset, until = r["attack"]["onset"], r["attack"]["until"]
    flags = [x["t"] for x in r["alarms"] if x["type"] == "attack"]
    before = [t for t in flags if t < onset]
    flag_t = next((t for t in flags if onset <= t < until), None)
    end = flag_t if flag_t is not None else until
    dev = [row[4] for row in trace if onset <= row[0] <= end and math.isfinite(row[4])]
    last = [row[4] for row in trace if until - 1.0 <= row[0] < until and math.isfinite(row[4])]
    return {"family": family, "magnitude": round(a, 6), "varpi": varpi, "flagged": flag_t is not None,
            "delay_s": None if flag_t is None else round(flag_t - onset, 4),
            "deviation_before_flag_m": round(max(dev), 5) if dev else 0.0,
            "held_m": None if flag_t is not None or not last else round(sum(last) / len(last), 5),
            "flags_before_onset": len(before)}


def search(task: tuple) -> dict:
    """Grid and bisection for one (vehicle, sigma_p, family, varpi): every attack flown and the budget."""
    vehicle, autopilot, sigma_p, family, varpi, mode, config, gains = task
    lo, hi, n = FAMILIES[family]
    grid = [lo * (hi / lo) ** (k / (n - 1)) for k in range(n)]
    run = lambda a: one(vehicle, autopilot, sigma_p, family, a, varpi, mode=mode, config=config,  # noqa: E731
                        gains=gains)
    tried = [run(a) for a in grid]
    unflagged = [x for x in tried if not x["flagged"]]
    if unflagged:
        a0 = max(x["magnitude"] for x in unflagged)
        above = [x["magnitude"] for x in tried if x["flagged"] and x["magnitude"] > a0]
        if above:
            a1 = min(above)
            for _ in range(REFINE):
                mid = math.sqrt(a0 * a1)
                x = run(mid)
                tried.append(x)
                if x["flagged"]:
                    a1 = mid
                else:
                    a0 = mid
    tried.sort(key=lambda x: x["magnitude"])
    held = [x["held_m"] for x in tried if x["held_m"] is not None]
    best = max(tried, key=lambda x: x["deviation_before_flag_m"])
    return {"vehicle": vehicle, "sigma_p": sigma_p, "family": family, "varpi": varpi,
            "before_flag_m": best["deviation_before_flag_m"], "before_flag_at": best["magnitude"],
            "held_unseen_m": max(held) if held else 0.0,
            "largest_unflagged": max((x["magnitude"] for x in tried if not x["flagged"]), default=None),
            "attacks": tried}


def _noise_config(base: Optional[str], sigma_p: float, into: Path) -> Optional[str]:
    """A copy of the guard configuration with [telemetry] sigma_p, sigma_v set (None: no noise)."""
    if sigma_p <= 0:
        return base
    from mavguard import paths

    src = Path(base) if base else paths.shipped(paths.DEFAULT_GUARD)
    text = src.read_text()
    for key, val in (("sigma_p", sigma_p), ("sigma_v", SIGMA_V_PER_P * sigma_p)):
        text, n = re.subn(rf"(?m)^(\s*){key}\s*=\s*[^#\n]*", rf"\g<1>{key} = {val!r} ", text, count=1)
        if n != 1:
            raise ValueError(f"the guard configuration {src} has no [telemetry] {key} line to set")
    out = into / f"guard-sigma-{sigma_p:g}.toml"
    out.write_text(text)
    return str(out)


def run(vehicles: list, sigmas: list, args) -> dict:
    from .common import _Progress, pool_map

    tasks = []
    with tempfile.TemporaryDirectory() as tmp:
        for v in vehicles:
            ap = args.autopilot or ("ardupilot" if v == "arducopter" else "px4")
            for s in sigmas:
                cfg = _noise_config(args.config, s, Path(tmp))
                for fam in FAMILIES:
                    for w in (VARPI if fam == "bias" else (None,)):
                        tasks.append((v, ap, s, fam, w, args.mode, cfg, args.gains))
        prog = _Progress(len(tasks), "budget searches", not args.no_progress)
        results = pool_map(search, tasks, args.workers, prog)
    for r in results:
        r.pop("config", None)
    table = []
    for v in vehicles:
        for s in sigmas:
            rows = [r for r in results if r["vehicle"] == v and r["sigma_p"] == s]
            for fam in FAMILIES:
                fr = [r for r in rows if r["family"] == fam]
                b = max(fr, key=lambda r: r["before_flag_m"])
                h = max(fr, key=lambda r: r["held_unseen_m"])
                table.append({"vehicle": v, "sigma_p": s, "family": fam, "before_flag_m": b["before_flag_m"],
                              "before_flag_attack": {"magnitude": b["before_flag_at"], "varpi": b["varpi"]},
                              "held_unseen_m": h["held_unseen_m"],
                              "held_attack": {"largest_unflagged": h["largest_unflagged"], "varpi": h["varpi"]}})
    return {"suite": "budget", "vehicles": vehicles, "sigma_p": sigmas, "sigma_v_per_sigma_p": SIGMA_V_PER_P,
            "mode": args.mode, "window_s": WINDOW, "families": {k: list(v) for k, v in FAMILIES.items()},
            "varpi": list(VARPI), "budget": table, "searches": results}


def print_table(doc: dict) -> None:
    from .common import _table

    print(f"mavguard evaluate --suite budget: hover, attack along x for {doc['window_s']:g} s, guard {doc['mode']} "
          f"(told the noise); deviation = true distance from the GCS's position [m]")
    print()
    rows = []
    for r in doc["budget"]:
        b, h = r["before_flag_attack"], r["held_attack"]
        shape = "" if b["varpi"] is None else f", varpi {b['varpi']:g}"
        rows.append([r["vehicle"], f"{r['sigma_p']:g}", r["family"], f"{r['before_flag_m']:.3f}",
                     f"{b['magnitude']:.4g}{shape}", f"{r['held_unseen_m']:.3f}",
                     "-" if h["largest_unflagged"] is None else f"{h['largest_unflagged']:.4g}"
                     + ("" if h["varpi"] is None else f", varpi {h['varpi']:g}")])
    print(_table(rows, ["vehicle", "sigma_p m", "attack", "before flag m", "at (size m | slope m/s)",
                        "held unseen m", "largest unflagged"]))
