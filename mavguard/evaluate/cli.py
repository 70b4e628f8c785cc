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

from mavguard.options import UserError, positive, write_json

__all__ = ["add_parser", "run", "evaluate", "SUITES", "VEHICLES"]

from .common import (BASELINE_TUNING, MIN_DURATION, SUITES, VEHICLES, _Progress, _table, check_writable,  # noqa: F401
                     evaluate, figures, pool_map)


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
    est_errors = sum(figures(r["records"])["estimator_errors"] for r in results.values())
    if errors or est_errors:
        print(f"mavguard: error: {errors} guard stage errors (see per_flight[].stage_error_lines), "
              f"{est_errors} estimator errors (the estimator paused: its figures measure nothing)", file=sys.stderr)
        return 1
    return 0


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
        print(f"stage errors {f['stage_errors']}, estimator errors {f['estimator_errors']}, guard's own setpoints {f['guard_setpoints']}, setpoints the "
              f"vehicle refused {f['setpoints_refused_by_vehicle']}, flights not landed {f['flights_not_landed']}; "
              f"wall per flight median {statistics.median(ws):.2f} s, max {max(ws):.2f} s")
