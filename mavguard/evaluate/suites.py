"""The attacks and budget suites of ``mavguard evaluate``, and the baselines' tuning.

``run_attacks``: ``attacks.fly_pair`` for each flight (in ``--workers`` processes), the
figures per detector (``attacks.summarise``), a table, ``--json``, ``--plots``.
``write_baseline_tuning``: the legit suite's recordings through ``baselines.tune``.
``run_budget``: ``budget.search`` per vehicle and noise level, a table in metres.
Nothing here reads the wall clock into a result: the same seed gives the same JSON.
"""

from __future__ import annotations

import sys
from typing import Optional

from mavguard.options import UserError, write_json

from .common import BASELINE_TUNING, MIN_DURATION, VEHICLES, _Progress, _table, check_writable, pool_map

__all__ = ["run_attacks", "run_budget", "write_baseline_tuning", "attack_document", "tuning_path"]


def tuning_path(given: Optional[str]) -> str:
    if given:
        return given
    from mavguard import paths

    found = paths.shipped(BASELINE_TUNING)
    if found is None:
        raise UserError(f"no baseline tuning: make configs/{BASELINE_TUNING} with `mavguard evaluate --suite legit "
                        f"--tune-baselines configs/{BASELINE_TUNING}` or pass --baselines FILE")
    return str(found)


def _vehicle(args) -> tuple:
    vehicles = [v.strip() for v in args.vehicle.split(",") if v.strip()]
    if len(vehicles) != 1:
        raise UserError(f"--suite {args.suite} flies one --vehicle at a time, got {args.vehicle!r}")
    v = vehicles[0]
    if v not in VEHICLES:
        raise UserError(f"--vehicle: unknown vehicle {v!r}; choose from {', '.join(VEHICLES)}")
    from .lockstep import plant_for

    try:
        plant = plant_for(v)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    return v, args.autopilot or ("ardupilot" if v == "arducopter" else "px4"), plant


def _kinds(args) -> tuple:
    from .attacks import ATTACK_KINDS

    if not args.kinds:
        return ATTACK_KINDS
    kinds = tuple(k.strip() for k in args.kinds.split(",") if k.strip())
    for k in kinds:
        if k not in ATTACK_KINDS:
            raise UserError(f"--kinds: unknown attack kind {k!r}; choose from {', '.join(ATTACK_KINDS)}")
    if not kinds:
        raise UserError("--kinds: give an attack kind")
    return kinds


def _attack_job(job: tuple) -> dict:
    seed, i, duration, vehicle, autopilot, noise, mode, config, gains, plant, kind, tuning, model = job
    from .attacks import fly_pair
    from .flights import flight

    f = flight(seed, i, duration=duration, vehicle=vehicle, autopilot=autopilot, noise=noise)
    return fly_pair(f, kind, tuning, mode=mode, config=config, gains=gains, plant=plant, model=model)


def run_attacks(args) -> int:
    from .attacks import guard_model, summarise
    from .baselines import TuningError, load_tuning

    if args.duration < MIN_DURATION:
        raise UserError(f"--duration must be at least {MIN_DURATION:g} s (takeoff, entry and landing), "
                        f"got {args.duration:g}")
    vehicle, autopilot, plant = _vehicle(args)
    kinds = _kinds(args)
    for out in (args.json,):
        check_writable(out)
    if args.plots:
        from pathlib import Path

        if Path(args.plots).exists() and not Path(args.plots).is_dir():
            raise UserError(f"--plots {args.plots}: not a directory")
    path = tuning_path(args.baselines)
    try:
        tuning = load_tuning(path)
    except TuningError as exc:
        raise UserError(str(exc)) from None
    from mavguard.options import guard_config, guard_gains

    guard_config(args.config)
    guard_gains(args.gains)
    model = guard_model(args.config)
    jobs = [(args.seed, i, args.duration, vehicle, autopilot, args.noise, args.mode, args.config, args.gains, plant,
             kinds[i % len(kinds)], tuning, model) for i in range(args.flights)]
    prog = _Progress(len(jobs), f"{vehicle} attacks (2 flights each)", not args.no_progress)
    records = pool_map(_attack_job, jobs, args.workers, prog)
    doc = attack_document(records, args, vehicle, autopilot, plant, kinds, tuning, path)
    print_attacks(doc)
    if args.json:
        write_json(args.json, doc)
    if args.plots:
        from .plots import write_plots

        for p in write_plots(doc, args.plots):
            print(f"wrote {p}")
    errors = sum(r["stage_errors"] for r in records)
    est_errors = sum(r.get("estimator_errors", 0) for r in records)
    if errors or est_errors:
        print(f"mavguard: error: {errors} guard stage errors, {est_errors} estimator errors", file=sys.stderr)
        return 1
    return 0


def attack_document(records: list, args, vehicle, autopilot, plant, kinds, tuning, path) -> dict:
    from pathlib import Path

    from .attacks import summarise

    s = summarise(records, tuning, kinds)
    return {"suite": "attacks", "flights": args.flights, "seed": args.seed, "vehicle": vehicle,
            "autopilot": autopilot, "plant": plant, "duration": args.duration, "noise": args.noise,
            "mode": args.mode, "config": args.config, "gains": args.gains, "kinds": list(kinds),
            "baselines": {"tuning": Path(path).name, "tuned_on": tuning.get("tuned_on"),
                          "detectors": tuning["detectors"]},
            "detectors": s["detectors"], "roc": s["roc"], "per_flight": records}


def _f(x, fmt="{:.2f}") -> str:
    return "-" if x is None else fmt.format(x)


def print_attacks(doc: dict) -> None:
    d = doc["detectors"]
    print(f"mavguard evaluate --suite attacks: seed {doc['seed']}, {doc['flights']} flights of {doc['duration']:g} s, "
          f"{doc['vehicle']} ({doc['autopilot']}), noise {doc['noise']}, guard {doc['mode']}; each flown with one "
          f"attack and without it (the twin)")
    print()
    rows = []
    for name, x in d.items():
        rows.append([name, f"{x['threshold']:.4g}", x["false_attack_flags"], _f(x["false_attack_flags_per_hour"], "{:.1f}"),
                     "-" if x["false_aud_flags"] is None else x["false_aud_flags"],
                     f"{x['detected']}/{x['attacked']}", _f(x["detection_rate"], "{:.2f}"),
                     _f(x["delay_median_s"], "{:.2f}"), _f(x["delay_p95_s"], "{:.2f}"),
                     _f(x["twin_flag_rate"], "{:.2f}"), _f(x["upsilon_p_added_m"], "{:.4f}")])
    print(_table(rows, ["detector", "threshold", "false flags", "per hour", "false AUD", "detected", "rate",
                        "delay med s", "p95 s", "twin flagged", "Upsilon_p added m"]))
    print()
    print("by attack kind: detection rate (median delay s) per detector; the twin's rate for the proposed chain; "
          "Upsilon_p added and mean distance from the twin [m]")
    names = list(d)
    krows = []
    for k in d["proposed"]["by_kind"]:
        row = [k, d["proposed"]["by_kind"][k]["attacked"]]
        for name in names:
            b = d[name]["by_kind"][k]
            row.append(f"{_f(b['detection_rate'])} ({_f(b['delay_median_s'])})")
        b = d["proposed"]["by_kind"][k]
        row += [_f(b["twin_flag_rate"]), _f(b["upsilon_p_added_m"], "{:.4f}"), _f(b["deviation_from_twin_m"], "{:.3f}")]
        krows.append(row)
    print(_table(krows, ["kind", "n"] + names + ["twin (proposed)", "Upsilon_p added", "from twin"]))
    notstarted = sum(1 for r in doc["per_flight"] if not r["started"])
    print(f"attacks that never started (the flight landed first): {notstarted}; false flags are counted over "
          f"{d['proposed']['pre_onset_hours']:.3f} h of flight before onset")


# --- the baselines' tuning ---------------------------------------------------------------

def write_baseline_tuning(args, results: dict) -> None:
    from .baselines import TuningError, tune, write_tuning
    from .common import figures

    recs, records = [], []
    for r in results.values():
        recs += r["recordings"]
        records += r["records"]
    fig = figures(records)
    target = fig["false_attack_flags_per_hour"] or 0.0
    try:
        t = tune(recs, fig["flight_hours"], target)
    except TuningError as exc:
        raise UserError(str(exc)) from None
    t["tuned_on"] = {"suite": "legit", "flights": args.flights, "seed": args.seed, "duration": args.duration,
                     "vehicle": args.vehicle, "noise": args.noise, "mode": args.mode, "config": args.config,
                     "gains": args.gains, "proposed_false_attack_flags": fig["false_attack_flags"]}
    t["rule"] = ("each threshold: the smallest whose false attack flags per flight hour on these legitimate "
                 "flights are at most the proposed chain's (bisection); cusum drift = 1 (E[NIS/6] under H0)")
    write_tuning(args.tune_baselines, t)
    print()
    print(f"baselines tuned to the proposed chain's {target:.1f} false attack flags per hour "
          f"({fig['flight_hours']:.3f} h): written to {args.tune_baselines}")
    rows = [[n, f"{x['threshold']:.6g}", x["false_attack_flags_per_hour"]] for n, x in t["detectors"].items()]
    print(_table(rows, ["baseline", "threshold", "false flags per hour"]))


# --- the stealthy-attack budget --------------------------------------------------------------

def run_budget(args) -> int:
    from . import budget

    vehicles = [v.strip() for v in args.vehicle.split(",") if v.strip()]
    for v in vehicles:
        if v not in VEHICLES:
            raise UserError(f"--vehicle: unknown vehicle {v!r}; choose from {', '.join(VEHICLES)}")
    if not vehicles:
        raise UserError("--vehicle: give a vehicle")
    try:
        sigmas = [float(x) for x in args.sigma_p.split(",") if x.strip()]
    except ValueError:
        raise UserError(f"--sigma-p: not a list of numbers: {args.sigma_p!r}") from None
    if not sigmas or any(s < 0 or s > 0.5 for s in sigmas):
        raise UserError(f"--sigma-p: give noise levels between 0 and 0.5 m, got {args.sigma_p!r}")
    check_writable(args.json)
    from mavguard.options import guard_config, guard_gains

    guard_config(args.config)
    guard_gains(args.gains)
    from .lockstep import plant_for

    for v in vehicles:
        try:
            plant_for(v)
        except ValueError as exc:
            raise UserError(str(exc)) from None
    doc = budget.run(vehicles, sigmas, args)
    budget.print_table(doc)
    if args.json:
        write_json(args.json, doc)
    return 0
