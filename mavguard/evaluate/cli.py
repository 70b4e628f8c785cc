"""``mavguard evaluate``: seeded random flights through the daemon's guard, in process.

``--suite legit`` flies legitimate flights (``flights.py``) against the mock vehicle in
lockstep (``lockstep.py``): every attack flag and AUD flag is a false alarm, every
rewritten setpoint a legitimate one the guard changed.  Prints one table per vehicle
and one per maneuver kind; ``--json OUT`` writes the figures and every flight's record.
Flight i of a seed is the same flight whatever ``--flights`` and ``--workers`` are, and
gives the same record (all but its wall time) in any worker.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from typing import Optional

from mavguard.options import UserError, positive, write_json

__all__ = ["add_parser", "run", "evaluate", "SUITES", "VEHICLES"]

SUITES = ("legit", "attacks", "budget")
BASELINE_TUNING = "baselines.json"  # shipped in configs/: the baselines' thresholds (baselines/__init__.py)
VEHICLES = ("paper", "px4", "arducopter")
MIN_DURATION = 20.0  # s: takeoff, the setpoint mode's entry and a landing need most of it


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "evaluate", help="seeded random flights through the guard against the mock vehicle: false alarms",
        description="Fly seeded random flights in process, no sockets: a scripted ground station, the "
                    "daemon's own guard (as `mavguard proxy --mode compensate` builds it, default "
                    "configuration and gains unless given) and the mock vehicle, on the vehicle's "
                    "clock, exchanging real MAVLink bytes. --suite legit flies legitimate flights "
                    "(takeoff, position steps, velocity and acceleration setpoints, trajectories "
                    "started and stopped, yaw turns, pauses in the GCS's stream, landing), so every "
                    "attack or AUD flag is a false alarm and every rewritten setpoint a legitimate "
                    "one the guard changed. Prints tables per vehicle and per maneuver kind; the "
                    "same seed gives the same figures with any number of workers.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--suite", choices=SUITES, default="legit",
                   help="legit: legitimate flights (false alarms and rewrites are the figures); attacks: "
                        "each flight gets one attack (random kind parameters, onset and maneuver) and is "
                        "flown again without it, for the proposed chain and the baselines (chi-square, "
                        "CUSUM, sliding-mode observer): detection rate, delay, false alarms before onset, "
                        "Upsilon_p added; budget: the largest position deviation an attacker can cause "
                        "before the attack flag rises (docs/evaluation.md)")
    p.add_argument("--flights", type=positive(int), default=20, metavar="N", help="flights per vehicle")
    p.add_argument("--duration", type=positive(float), default=60.0, metavar="S",
                   help=f"planned length of each flight in vehicle seconds, takeoff and landing included "
                        f"(at least {MIN_DURATION:g})")
    p.add_argument("--seed", type=int, default=0, metavar="K", help="seed of the flights (flight i depends on K and i only)")
    p.add_argument("--vehicle", default="paper", metavar="NAME[,NAME]",
                   help=f"the mock vehicle(s), comma-separated: {', '.join(VEHICLES)} (paper: the paper's "
                        "rigid body; px4 and arducopter: when the mock has those plants)")
    p.add_argument("--autopilot", choices=("px4", "ardupilot"), default=None,
                   help="the mock's face (default: ardupilot for arducopter, else px4)")
    p.add_argument("--noise", choices=("on", "off", "mixed"), default="off",
                   help="telemetry noise the guard is not told about: on (sigma_p up to 0.05 m, "
                        "sigma_v up to 0.1 m/s, drawn per flight), off, or mixed (half the flights)")
    p.add_argument("--mode", choices=("monitor", "compensate"), default="compensate",
                   help="the guard's mode (compensate: as `mavguard proxy --mode compensate`)")
    p.add_argument("--config", metavar="FILE", help="guard configuration (default: configs/guard.toml)")
    p.add_argument("--gains", metavar="FILE", help="gains file (default: configs/gains/default.json)")
    p.add_argument("--workers", type=positive(int), default=1, metavar="N",
                   help="processes flying in parallel (the results do not depend on it)")
    p.add_argument("--json", metavar="OUT", help="write the figures and every flight's record as JSON")
    p.add_argument("--kinds", metavar="KIND[,KIND]",
                   help="attacks suite: the attack kinds to cycle through (default: all of "
                        "bias, hybrid, step, ramp, drift, intermittent, freeze, disguised, velocity, accel)")
    p.add_argument("--plots", metavar="DIR", help="attacks suite: write roc.png and delays.png there")
    p.add_argument("--baselines", metavar="FILE",
                   help=f"attacks suite: the baselines' tuning (default: configs/{BASELINE_TUNING})")
    p.add_argument("--tune-baselines", metavar="OUT",
                   help="legit suite: tune the baselines' thresholds to the proposed chain's false-alarm "
                        "rate on these flights and write the tuning to OUT")
    p.add_argument("--sigma-p", default="0,0.02", metavar="S[,S]",
                   help="budget suite: the telemetry position noise levels [m] (velocity noise 2.5x)")
    p.add_argument("--no-progress", action="store_true", help="no progress lines on stderr")
    p.set_defaults(func=run)
    return p


# --- running ------------------------------------------------------------------------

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
    out: list = []
    if workers > 1 and flights > 1:
        import multiprocessing as mp

        with mp.get_context("fork").Pool(min(workers, flights)) as pool:
            for res in pool.imap_unordered(_one, jobs):
                out.append(res)
                prog.step()
    else:
        for job in jobs:
            out.append(_one(job))
            prog.step()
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


def run(args) -> int:
    if args.suite != "attacks":
        for opt in ("kinds", "plots", "baselines"):
            if getattr(args, opt):
                raise UserError(f"--{opt} is for --suite attacks")
    if args.tune_baselines and args.suite != "legit":
        raise UserError("--tune-baselines is for --suite legit (the baselines are tuned on legitimate flights)")
    if args.suite in ("attacks", "budget"):
        from . import suites

        return suites.run_attacks(args) if args.suite == "attacks" else suites.run_budget(args)
    if args.duration < MIN_DURATION:
        raise UserError(f"--duration must be at least {MIN_DURATION:g} s (takeoff, entry and landing), "
                        f"got {args.duration:g}")
    vehicles = [v.strip() for v in args.vehicle.split(",") if v.strip()]
    for v in vehicles:
        if v not in VEHICLES:
            raise UserError(f"--vehicle: unknown vehicle {v!r}; choose from {', '.join(VEHICLES)}")
    if not vehicles:
        raise UserError("--vehicle: give a vehicle")
    for out in (args.json, args.tune_baselines):
        check_writable(out)
    from .lockstep import plant_for

    for v in vehicles:  # every vehicle known before the first flight
        try:
            plant_for(v)
        except ValueError as exc:
            raise UserError(str(exc)) from None
    from mavguard.options import guard_config, guard_gains

    guard_config(args.config)  # a bad file: one line now, not one per flight
    guard_gains(args.gains)
    results = {}
    for v in vehicles:
        ap = args.autopilot or ("ardupilot" if v == "arducopter" else "px4")
        results[v] = evaluate(flights=args.flights, duration=args.duration, seed=args.seed, vehicle=v, autopilot=ap,
                              noise=args.noise, mode=args.mode, config=args.config, gains=args.gains,
                              workers=args.workers, progress=not args.no_progress,
                              record=bool(args.tune_baselines))
        results[v]["autopilot"] = ap
    _print(results, args)
    if args.json:
        write_json(args.json, document({v: {k: x for k, x in r.items() if k != "recordings"}
                                        for v, r in results.items()}, args))
    if args.tune_baselines:
        from . import suites

        suites.write_baseline_tuning(args, results)
    errors = sum(figures(r["records"])["stage_errors"] for r in results.values())
    if errors:
        print(f"mavguard: error: {errors} guard stage errors (see per_flight[].stage_error_lines)", file=sys.stderr)
        return 1
    return 0


def check_writable(out: Optional[str]) -> None:
    """One line now, not a traceback after the flights, when ``out`` cannot be written."""
    if not out:
        return
    from pathlib import Path

    d = Path(out).resolve().parent
    if not d.is_dir():
        raise UserError(f"cannot write {out}: directory {d} does not exist")


def document(results: dict, args) -> dict:
    per_vehicle = {v: figures(r["records"]) for v, r in results.items()}
    per_flight = []
    for v, r in results.items():
        for rec, w in zip(r["records"], r["wall_s"]):
            per_flight.append({**rec, "wall_s": round(w, 3)})
    allrec = [rec for r in results.values() for rec in r["records"]]
    one = len(results) == 1
    doc = {"suite": args.suite, "flights": args.flights, "seed": args.seed,
           "vehicle": next(iter(results)) if one else list(results),
           "autopilot": {v: r["autopilot"] for v, r in results.items()} if not one else next(iter(results.values()))["autopilot"],
           "plant": {v: r["plant"] for v, r in results.items()} if not one else next(iter(results.values()))["plant"],
           "duration": args.duration, "noise": args.noise, "mode": args.mode,
           "config": args.config, "gains": args.gains,
           "detectors": {"proposed": figures(allrec)},
           "wall_s_per_flight": _wall(results)}
    if not one:
        doc["per_vehicle"] = per_vehicle
    doc["per_flight"] = per_flight
    return doc


def _wall(results: dict) -> dict:
    ws = [w for r in results.values() for w in r["wall_s"]]
    return {"median": round(statistics.median(ws), 3), "max": round(max(ws), 3), "total": round(sum(ws), 3)}


def _print(results: dict, args) -> None:
    rows = []
    for v, r in results.items():
        f = figures(r["records"])
        kinds = sorted(((d["attack"], k) for k, d in f["by_kind"].items() if d["attack"]), reverse=True)
        rows.append([f"{v} ({r['autopilot']})", len(r["records"]), f"{f['flight_hours']:.3f}",
                     f["false_attack_flags"], f["false_attack_flags_per_hour"], f["false_aud_flags"],
                     f["rewritten_setpoints"], f["flights_with_false_alarm"],
                     ", ".join(f"{k} {n}" for n, k in kinds) or "-"])
    print(f"mavguard evaluate --suite {args.suite}: seed {args.seed}, {args.flights} flights of {args.duration:g} s "
          f"per vehicle, noise {args.noise}, guard {args.mode} (default configuration"
          f"{'' if not (args.config or args.gains) else ', given files'})")
    print()
    print(_table(rows, ["vehicle", "flights", "hours", "attack flags", "per hour", "AUD flags", "rewritten",
                        "flights w/ alarm", "attack flags by maneuver"]))
    for v, r in results.items():
        f = figures(r["records"])
        print()
        print(f"{v}: by maneuver (segments flown; false flags raised in it; setpoints rewritten in it; "
              f"median s into the maneuver at an attack flag)")
        krows = [[k, d["segments"], d["attack"], d["aud"], d["rewritten"],
                  "-" if d["attack_into_s_median"] is None else d["attack_into_s_median"]]
                 for k, d in f["by_kind"].items()]
        print(_table(krows, ["maneuver", "segments", "attack", "AUD", "rewritten", "into s"]))
        ws = r["wall_s"]
        print(f"under an attack flag {100 * (f['attack_flag_time_fraction'] or 0):.1f} % of the time the detector "
              f"had a verdict, under an AUD flag {100 * (f['aud_flag_time_fraction'] or 0):.1f} %")
        print(f"stage errors {f['stage_errors']}, guard's own setpoints {f['guard_setpoints']}, setpoints the "
              f"vehicle refused {f['setpoints_refused_by_vehicle']}, flights not landed {f['flights_not_landed']}; "
              f"wall per flight median {statistics.median(ws):.2f} s, max {max(ws):.2f} s")
