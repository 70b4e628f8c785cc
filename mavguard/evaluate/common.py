"""What the evaluate commands share: the flights run in a pool (the same results with any
number of workers), progress, the per-vehicle figures and tables (``cli.py`` prints
them, ``suites.py`` and ``budget.py`` reuse them)."""

from __future__ import annotations

import statistics
import sys
import time
from typing import Optional

from mavguard.options import UserError

SUITES = ("legit", "attacks", "budget")
BASELINE_TUNING = "baselines.json"  # shipped in configs/: the baselines' thresholds (baselines/__init__.py)
VEHICLES = ("paper", "px4", "arducopter")
MIN_DURATION = 20.0  # s: takeoff, the setpoint mode's entry and a landing need most of it


def _one(job: tuple) -> tuple:
    """One flight (a worker's unit): (index, record without wall time, wall s[, recording])."""
    seed, i, duration, vehicle, autopilot, noise, mode, config, gains, plant = job[:10]
    record = len(job) > 10 and job[10]
    from .flights import flight
    from .lockstep import fly

    f = flight(seed, i, duration=duration, vehicle=vehicle, autopilot=autopilot, noise=noise)
    if not record:
        r = fly(f, mode=mode, config=config, gains=gains, plant=plant)
        return i, {**r.flight, **r.result}, r.wall_s
    from .record import Recorder

    rec = Recorder()
    r = fly(f, mode=mode, config=config, gains=gains, plant=plant, stages=[rec])
    return i, {**r.flight, **r.result}, r.wall_s, rec.recording()


def pool_map(fn, jobs: list, workers: int, progress=None) -> list:
    """``fn`` over ``jobs`` in ``workers`` processes (1: here), results in job order: through
    ``mavguard.fleet.run_many`` (dask) when it is there, else forked processes.  Each job
    must depend on itself alone, so the results do not depend on ``workers``."""
    out: list = []
    try:
        from mavguard import fleet
    except ImportError:
        fleet = None
    if workers > 1 and len(jobs) > 1 and fleet is not None and fleet.have_dask():
        def tick(done: int, total: int) -> None:
            while progress is not None and progress.done < done:
                progress.step()

        for o in fleet.run_many(fn, jobs, workers=workers, progress=tick):
            if o.error is not None:
                raise RuntimeError(f"flight {o.index}: {o.error}\n{o.traceback or ''}")
            out.append(o.value)
        return out
    if workers > 1 and len(jobs) > 1:
        import multiprocessing as mp

        with mp.get_context("fork").Pool(min(workers, len(jobs))) as pool:
            for res in pool.imap(fn, jobs):
                out.append(res)
                if progress:
                    progress.step()
        return out
    for job in jobs:
        out.append(fn(job))
        if progress:
            progress.step()
    return out


class _Progress:
    def __init__(self, total: int, label: str, enabled: bool):
        self.total, self.label, self.enabled = total, label, enabled
        self.tty = sys.stderr.isatty()
        self.t0 = time.perf_counter()
        self.next_line = self.t0 + 5.0
        self.done = 0

    def step(self) -> None:
        self.done += 1
        if not self.enabled:
            return
        now = time.perf_counter()
        el = now - self.t0
        rate = self.done / el if el > 0 else 0.0
        eta = (self.total - self.done) / rate if rate > 0 else 0.0
        text = (f"evaluate {self.label}: {self.done}/{self.total} flights, {rate:.2f} flights/s, "
                f"ETA {eta:.0f} s")
        if self.tty:
            print("\r" + text + " " * 8, end="", file=sys.stderr, flush=True)
            if self.done == self.total:
                print(file=sys.stderr, flush=True)
        elif now >= self.next_line or self.done == self.total:
            self.next_line = now + 5.0
            print(text, file=sys.stderr, flush=True)


def evaluate(*, flights: int, duration: float = 60.0, seed: int = 0, vehicle: str = "paper",
             autopilot: str = "px4", noise: str = "off", mode: str = "compensate", config: Optional[str] = None,
             gains: Optional[str] = None, workers: int = 1, progress: bool = False, record: bool = False) -> dict:
    """Fly ``flights`` legitimate flights of one vehicle; (figures, per-flight records).
    ``record``: also what the guard saw in each (``recordings``, for the baselines' tuning)."""
    from .lockstep import plant_for

    try:
        plant = plant_for(vehicle)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    jobs = [(seed, i, duration, vehicle, autopilot, noise, mode, config, gains, plant) + ((True,) if record else ())
            for i in range(flights)]
    prog = _Progress(flights, vehicle, progress)
    # the same pool as the attack suite and fleet replay (dask when installed)
    out = pool_map(_one, jobs, workers, prog)
    out.sort(key=lambda r: r[0])
    records = [o[1] for o in out]
    walls = [o[2] for o in out]
    res = {"vehicle": vehicle, "plant": plant, "records": records, "wall_s": walls}
    if record:
        res["recordings"] = [o[3] for o in out]
    return res


def _kinds_flown(rec: dict) -> dict:
    n = {"takeoff": 1, "land": 1}
    for s in rec["segments"][:rec["segments_flown"]]:
        n[s["kind"]] = n.get(s["kind"], 0) + 1
    return n


def figures(records: list) -> dict:
    """The suite's figures over flights' records (``detectors.proposed`` of the JSON)."""
    hours = sum(r["flight_s"] for r in records) / 3600.0
    atk = sum(r["false_attack_flags"] for r in records)
    aud = sum(r["false_aud_flags"] for r in records)
    by_kind: dict = {}
    for r in records:
        for k, n in _kinds_flown(r).items():
            by_kind.setdefault(k, {"segments": 0, "attack": 0, "aud": 0, "rewritten": 0, "into_s": []})["segments"] += n
        for a in r["alarms"]:
            d = by_kind.setdefault(a["kind"], {"segments": 0, "attack": 0, "aud": 0, "rewritten": 0, "into_s": []})
            d[a["type"]] += 1
            if a["type"] == "attack":
                d["into_s"].append(a["into_s"])
        for k, n in r["rewritten_by_kind"].items():
            by_kind.setdefault(k, {"segments": 0, "attack": 0, "aud": 0, "rewritten": 0, "into_s": []})["rewritten"] += n
    for d in by_kind.values():
        xs = d.pop("into_s")
        d["attack_into_s_median"] = None if not xs else round(statistics.median(xs), 3)
    return {"false_attack_flags": atk, "false_attack_flags_per_hour": round(atk / hours, 2) if hours else None,
            "false_aud_flags": aud, "false_aud_flags_per_hour": round(aud / hours, 2) if hours else None,
            "rewritten_setpoints": sum(r["rewritten_setpoints"] for r in records),
            "guard_setpoints": sum(r["guard_setpoints"] for r in records),
            "flights_with_false_alarm": sum(1 for r in records if r["false_attack_flags"] or r["false_aud_flags"]),
            "flights_with_attack_flag": sum(1 for r in records if r["false_attack_flags"]),
            "flight_hours": round(hours, 4),
            # the share of the time the detector had a verdict that it said "attack" / "AUD"
            "attack_flag_time_fraction": _share(records, "attack_flag_s"),
            "aud_flag_time_fraction": _share(records, "aud_flag_s"),
            "stage_errors": sum(r["stage_errors"] for r in records),
            "estimator_errors": sum(r.get("estimator_errors", 0) for r in records),
            "setpoints_refused_by_vehicle": sum(r["mock"]["setpoints_rejected"] for r in records),
            "flights_not_landed": sum(1 for r in records if r["end"] != "landed"),
            "detection_rate": None, "delay_median_s": None, "delay_p95_s": None,
            "by_kind": {k: by_kind[k] for k in _kind_order(by_kind)}}


def _share(records: list, key: str) -> Optional[float]:
    total = sum(r["verdict_s"] for r in records)
    return round(sum(r[key] for r in records) / total, 4) if total > 0 else None


def _kind_order(d) -> list:
    from .flights import KINDS

    return [k for k in KINDS if k in d] + sorted(k for k in d if k not in KINDS)


def _table(rows: list, head: list) -> str:
    w = [max(len(str(x)) for x in col) for col in zip(head, *rows)]
    line = lambda r: "  ".join(str(x).rjust(w[i]) if i else str(x).ljust(w[i]) for i, x in enumerate(r))  # noqa: E731
    return "\n".join([line(head), line(["-" * n for n in w])] + [line(r) for r in rows])


def check_writable(out: Optional[str]) -> None:
    """One line now, not a traceback after the flights, when ``out`` cannot be written."""
    if not out:
        return
    from pathlib import Path

    d = Path(out).resolve().parent
    if not d.is_dir():
        raise UserError(f"cannot write {out}: directory {d} does not exist")
