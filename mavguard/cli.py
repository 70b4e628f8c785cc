"""mavguard: one entry point.

    mavguard sim       in-process reproduction of the paper (lockstep, no sockets)
    mavguard design    synthesise the observer gains (LMIs, cvxpy) into a gains file
    mavguard identify  identify the vehicle's response lag from a step response
    mavguard proxy     the guard as a UDP proxy between a GCS and a vehicle
    mavguard demo      fly the paper's circle through attacker and guard, monitoring then compensating
    mavguard replay    a recorded .tlog or MCAP through the same detector, offline

A user mistake (a bad file, a bad option) prints one line on stderr and exits 2;
nothing here prints a traceback for it.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Optional

from . import paths

EXIT_USAGE = 2


class UserError(Exception):
    """A mistake in what the user asked for: printed as one line, exit status 2."""


def _fail(msg: str) -> int:
    print(f"mavguard: error: {msg}", file=sys.stderr)
    return EXIT_USAGE


# -- shared option handling ---------------------------------------------------------
def _guard_config(path: Optional[str], plant: Optional[str] = None):
    from .config import ConfigError, GuardConfig

    if path is None:
        name = paths.DEFAULT_GUARD_POINT_MASS if plant == "point-mass" else paths.DEFAULT_GUARD
        found = paths.shipped(name)
        path = str(found) if found else None
    try:
        return GuardConfig.load(path)
    except ConfigError as exc:
        raise UserError(str(exc)) from None


def _gains(path: Optional[str]):
    from .estimation.gains import GainsError, load_gains

    if path is None:
        found = paths.shipped(paths.DEFAULT_GAINS)
        if found is None:
            raise UserError("no gains file: run `mavguard design --out configs/gains/default.json` "
                            "or pass --gains FILE")
        path = str(found)
    try:
        return load_gains(path)
    except GainsError as exc:
        raise UserError(str(exc)) from None


def _positive(kind):
    def conv(s):
        try:
            v = kind(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a number: {s!r}") from None
        if not v > 0:
            raise argparse.ArgumentTypeError(f"must be positive: {s!r}")
        return v
    return conv


# -- mavguard sim ---------------------------------------------------------------------
def _fmt(x: float, w: int = 8) -> str:
    if x is None:
        return "-".rjust(w)
    if isinstance(x, float) and math.isinf(x):
        return "diverged".rjust(w)
    if isinstance(x, float) and math.isnan(x):
        return "n/a".rjust(w)
    return f"{x:.4f}".rjust(w)


def _print_scenario(doc: dict, out=None) -> None:
    out = out or sys.stdout
    sc = doc["scenario"]
    g = doc["guard"]
    print(f"scenario {sc['name']}  plant {doc['plant']}  telemetry {doc['rate']:g} Hz  "
          f"noise {'on' if doc['noise'] else 'off'}  estimator {g['estimator']}"
          + (f" (attack omega {g['attack_omega']:g} rad/s)" if g['attack_omega'] else ""), file=out)
    print("flag timeline (guard with ISMSC, vehicle clock):", file=out)
    for f in doc["flags"]:
        comp = ", compensated" if f["compensated"] else ""
        print(f"  t = {f['t']:7.2f} s  flag {f['flag']}  {f['name']}{comp}", file=out)
    det = doc["detection"]
    if det["onset"] is not None:
        d = det["first_attack_flag"]
        print(f"attack onset {det['onset']:.2f} s; first attack flag "
              + (f"{d:.2f} s (+{det['delay']:.2f} s)" if d is not None else "never"), file=out)
    print("metrics from attack onset (Section 6.4):", file=out)
    print(f"  {'arm':<13}{'Y_p [m]':>9}{'G_p [m]':>9}{'Y_xi':>9}{'G_xi':>9}{'max|u_c|':>10}  by phase (Y_p)", file=out)
    for arm, m in doc["metrics"].items():
        ph = "  ".join(f"{p['from']:g}-{p['to']:g}s:{p['mae_p']:.4f}" for p in m["phases"])
        print(f"  {arm:<13}{_fmt(m['mae_p'], 9)}{_fmt(m['std_p'], 9)}{_fmt(m['mae_att'], 9)}"
              f"{_fmt(m['std_att'], 9)}{m['u_c_max']:10.1f}  {ph}", file=out)


def _cmd_sim(args) -> int:
    from sitl_mock.scenario import ScenarioError, load_scenario

    from .sim import run_scenario

    gains = _gains(args.gains)
    t0 = time.perf_counter()
    if args.table:
        return _sim_table(args, gains)
    if not args.scenario:
        raise UserError("give --scenario NAME_OR_FILE or --table 6|7")
    try:
        sc = load_scenario(args.scenario)
    except ScenarioError as exc:
        raise UserError(str(exc)) from None
    plant = args.plant or sc.plant
    guard = _guard_config(args.config, plant)
    doc = run_scenario(sc, guard, gains, plant=plant, rate=args.rate, noise=args.noise,
                       jobs=args.jobs)
    doc["wall_s"] = time.perf_counter() - t0
    _print_scenario(doc)
    print(f"wall time {doc['wall_s']:.2f} s for {len(doc['metrics'])} flights of {sc.duration:g} s")
    if args.json:
        _write_json(args.json, doc)
    return 0


def _sim_table(args, gains) -> int:
    from .sim import run_scenario
    from .tables import PAPER, column_label, column_scenario

    t0 = time.perf_counter()
    plant = args.plant or "rigid-body"
    guard = _guard_config(args.config, plant)
    cols = []
    for c in range(5):
        sc = column_scenario(args.table, c, plant)
        cols.append(run_scenario(sc, guard, gains, plant=plant, rate=args.rate, noise=args.noise,
                                 jobs=args.jobs))
    paper = PAPER[args.table]
    kind = "bias" if args.table == 6 else "hybrid"
    print(f"Table {args.table}: {kind} attacks, plant {plant}, telemetry "
          f"{args.rate or guard.telemetry.rate:g} Hz, noise {'on' if args.noise else 'off'}, "
          f"estimator {guard.estimator.kind}; metrics from onset (5 s) to 30 s")
    for c in range(5):
        print(f"  column {c + 1}: {column_label(args.table, c)}")
    head = "".join(f"{'col ' + str(c + 1):>10}" for c in range(5))
    names = {"mae_p": "Y_p", "std_p": "G_p", "mae_att": "Y_xi", "std_att": "G_xi"}
    rows = [("paper, proposed", "proposed"), ("paper, ref. [16]", "ref16")]
    for metric, label in names.items():
        print(f"\n{label:<6}{'':<22}{head}")
        for title, key in rows:
            print(f"{'':<6}{title:<22}" + "".join(f"{v:10.4f}" for v in paper[key][metric]))
        for arm in ("none", "compensation", "ismsc"):
            vals = [col["metrics"][arm][metric] for col in cols]
            print(f"{'':<6}{'mavguard, ' + arm:<22}" + "".join(_fmt(v, 10) for v in vals))
    det = [col["detection"]["delay"] for col in cols]
    print("\ndetection delay after onset [s]: " + "  ".join(_fmt(d, 6) for d in det))
    print(f"wall time {time.perf_counter() - t0:.1f} s")
    if args.json:
        _write_json(args.json, {"table": args.table, "plant": plant, "columns": cols, "paper": paper})
    return 0


def _write_json(path: str, doc: dict) -> None:
    def default(o):
        if hasattr(o, "tolist"):
            return o.tolist()
        raise TypeError(type(o).__name__)
    try:
        Path(path).write_text(json.dumps(doc, indent=1, default=default, allow_nan=True) + "\n")
    except OSError as exc:
        raise UserError(f"cannot write {path}: {exc.strerror}") from None
    print(f"wrote {path}")


# -- mavguard design ------------------------------------------------------------------
def _cmd_design(args) -> int:
    t0 = time.perf_counter()
    cfg = _guard_config(args.config)
    from .design import design
    from .design.lmi import DesignError
    from .estimation.gains import save_gains

    t_import = time.perf_counter() - t0
    try:
        gains, report = design(cfg)
    except DesignError as exc:
        raise UserError(f"design failed: {exc}") from None
    report["import_s"] = t_import
    report["wall_s"] = time.perf_counter() - t0
    try:
        save_gains(args.out, gains, report)
    except OSError as exc:
        raise UserError(f"cannot write {args.out}: {exc.strerror}") from None
    st = report["solver_times_s"]
    print(f"UIO (Theorem 1)       solved in {st['uio']:.3f} s; eig(RA - L) real parts "
          f"{min(e[0] for e in report['uio']['eig_RA_minus_L']):.3f} .. {max(e[0] for e in report['uio']['eig_RA_minus_L']):.3f}")
    print(f"interval (Theorem 2)  solved in {st['interval']:.3f} s; Psi Metzler {report['interval']['metzler']}, "
          f"eig real parts {min(e[0] for e in report['interval']['eig_Psi']):.3f} .. {max(e[0] for e in report['interval']['eig_Psi']):.3f}")
    r = report["rao"]
    print(f"RAO (Theorem 3)       solved in {st['rao']:.3f} s; H-inf bound {r['hinf_bound_gamma']:.4f}, "
          f"rank(H1 C B) = {r['H1_C_B_rank']}, slowest pole {max(e[0] for e in r['eig_error_dynamics']):.3f}")
    c = r["theorem3_certificate"]
    print(f"paper's certificate (Eq. C.6) for these gains: {'found' if c['feasible'] else 'not found'} ({c['status']})")
    print(f"total {report['wall_s']:.2f} s (cvxpy import {t_import:.2f} s); wrote {args.out}")
    return 0


# -- mavguard identify ----------------------------------------------------------------
def _cmd_identify(args) -> int:
    from .identify import identify_sim

    res = identify_sim(args.plant, args.step)
    print(f"response lag of the {args.plant} plant (commanded -> achieved acceleration, step {args.step:g} m/s^2):")
    for ax, r in res.items():
        if r["lag"]:
            print(f"  {ax}: wn = {r['wn']:.2f} rad/s, zeta = {r['zeta']:.3f} (fit rms {r['rms']:.1e})")
        else:
            print(f"  {ax}: no lag (step followed to {r['rms']:.1e})")
    wn = [round(res[a]["wn"], 2) for a in "xyz"]
    zeta = [round(res[a]["zeta"], 3) for a in "xyz"]
    print("for the guard configuration ([vehicle]):")
    print(f"  lag_wn = {wn}\n  lag_zeta = {zeta}")
    return 0


# -- parser ---------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mavguard", description=(
        "MAVLink middleware that detects, estimates and cancels attacks on a UAV's desired "
        "trajectory (Pan et al.)."))
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    s = sub.add_parser("sim", help="in-process reproduction of the paper (no sockets)",
                       description="Fly a scenario in lockstep (plant at 500 Hz, guard at the telemetry "
                                   "rate) three times: no defense, compensation only (u_c = -F_hat) and "
                                   "the full ISMSC; print the flag timeline and the Section 6.4 metrics.")
    s.add_argument("--scenario", metavar="NAME_OR_FILE",
                   help="a scenario TOML file or the name of one in configs/scenarios/ "
                        "(paper-bias, paper-aud-bias, paper-hybrid, paper-aud-hybrid)")
    s.add_argument("--table", type=int, choices=(6, 7),
                   help="run the five attack settings of the paper's Table 6 (bias) or 7 (hybrid) "
                        "and print the metrics beside the paper's numbers")
    s.add_argument("--plant", choices=("point-mass", "rigid-body"),
                   help="the plant (default: the scenario's; rigid-body for --table)")
    s.add_argument("--rate", type=_positive(float), metavar="HZ",
                   help="telemetry rate the guard sees (default: the guard config's, 50 Hz)")
    s.add_argument("--noise", action="store_true",
                   help="telemetry noise: sigma_p 0.02 m, sigma_v 0.05 m/s, attitude 0.005 rad, "
                        "rates 0.02 rad/s (the guard is told these values)")
    s.add_argument("--config", metavar="FILE",
                   help="guard configuration (default: configs/guard.toml, or "
                        "configs/guard-point-mass.toml for the point mass)")
    s.add_argument("--gains", metavar="FILE", help="gains file (default: configs/gains/default.json)")
    s.add_argument("--json", metavar="OUT", help="write the results as JSON")
    s.add_argument("--jobs", type=int, default=2, metavar="N",
                   help="run the arms in N processes (default 2)")
    s.set_defaults(func=_cmd_sim)

    d = sub.add_parser("design", help="synthesise the observer gains (LMIs) into a gains file",
                       description="Solve the LMIs of Theorems 1-3 (UIO, interval observer, RAO) with "
                                   "cvxpy and a conic solver for a guard configuration and write the "
                                   "gains file the daemon and the simulator read.")
    d.add_argument("--config", metavar="FILE", help="guard configuration (default: configs/guard.toml)")
    d.add_argument("--out", metavar="GAINS.json", required=True, help="where to write the gains")
    d.set_defaults(func=_cmd_design)

    i = sub.add_parser("identify", help="identify the vehicle's response lag from a step response",
                       description="Step the commanded acceleration of the mock's plant on each axis, fit "
                                   "a second-order lag to the achieved acceleration, and print the "
                                   "[vehicle] lag_wn / lag_zeta for the guard configuration.")
    i.add_argument("--plant", choices=("point-mass", "rigid-body"), default="rigid-body",
                   help="the plant to identify (default rigid-body)")
    i.add_argument("--step", type=_positive(float), default=0.5, metavar="M_S2",
                   help="acceleration step size (default 0.5 m/s^2)")
    i.set_defaults(func=_cmd_identify)

    from .proxy.daemon import add_parser as _add_proxy  # mavguard proxy (mavguard/proxy/)
    _add_proxy(sub)
    from .demo import add_parser as _add_demo  # mavguard demo (mavguard/demo.py)
    _add_demo(sub)
    from .replay.cli import add_parser as _add_replay  # mavguard replay (mavguard/replay/)
    _add_replay(sub)
    return p


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return EXIT_USAGE
    try:
        return args.func(args)
    except UserError as exc:
        return _fail(str(exc))
    except KeyboardInterrupt:
        print("mavguard: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
