"""``mavguard sim``, ``design`` and ``identify``: the commands that run on the guard's
model in this process (no sockets), each with its parser and its handler.

Every start of ``mavguard`` builds every command's parser, so this module imports only
what the parsers need; each handler imports the code it runs, which brings the slow
imports with it: the mock vehicle (``sitl_mock``, which ``mavguard proxy`` must not
load), cvxpy (``design``), scipy (``identify``).  ``proxy``, ``demo`` and ``replay``
live beside their code (``proxy/daemon.py``, ``demo.py``, ``replay/cli.py``).
"""

from __future__ import annotations

import math
import sys
import time

from .options import UserError, guard_config, guard_gains, positive, write_json

__all__ = ["add_sim", "add_design", "add_identify"]


# -- mavguard sim --------------------------------------------------------------------
def add_sim(sub):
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
    s.add_argument("--rate", type=positive(float), metavar="HZ",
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
    return s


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
    # the mock vehicle's plants and scenarios (sitl_mock): only this command loads them
    from sitl_mock.scenario import ScenarioError, load_scenario

    from .sim import run_scenario
    from .tables import PAPER, column_label, column_scenario

    gains = guard_gains(args.gains)
    t0 = time.perf_counter()
    if args.table:
        plant = args.plant or "rigid-body"
        guard = guard_config(args.config, plant)
        cols = [run_scenario(column_scenario(args.table, c, plant), guard, gains, plant=plant,
                             rate=args.rate, noise=args.noise, jobs=args.jobs) for c in range(5)]
        paper = PAPER[args.table]
        _print_table(args, plant, guard, cols, paper, [column_label(args.table, c) for c in range(5)])
        print(f"wall time {time.perf_counter() - t0:.1f} s")
        if args.json:
            write_json(args.json, {"table": args.table, "plant": plant, "columns": cols, "paper": paper})
        return 0
    if not args.scenario:
        raise UserError("give --scenario NAME_OR_FILE or --table 6|7")
    try:
        sc = load_scenario(args.scenario)
    except ScenarioError as exc:
        raise UserError(str(exc)) from None
    plant = args.plant or sc.plant
    guard = guard_config(args.config, plant)
    doc = run_scenario(sc, guard, gains, plant=plant, rate=args.rate, noise=args.noise,
                       jobs=args.jobs)
    doc["wall_s"] = time.perf_counter() - t0
    _print_scenario(doc)
    print(f"wall time {doc['wall_s']:.2f} s for {len(doc['metrics'])} flights of {sc.duration:g} s")
    if args.json:
        write_json(args.json, doc)
    return 0


def _print_table(args, plant: str, guard, cols: list, paper: dict, labels: list) -> None:
    """Table 6 or 7: the paper's two methods, then each arm flown here, per metric."""
    kind = "bias" if args.table == 6 else "hybrid"
    print(f"Table {args.table}: {kind} attacks, plant {plant}, telemetry "
          f"{args.rate or guard.telemetry.rate:g} Hz, noise {'on' if args.noise else 'off'}, "
          f"estimator {guard.estimator.kind}; metrics from onset (5 s) to 30 s")
    for c, label in enumerate(labels):
        print(f"  column {c + 1}: {label}")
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


# -- mavguard design ------------------------------------------------------------------
def add_design(sub):
    d = sub.add_parser("design", help="synthesise the observer gains (LMIs) into a gains file",
                       description="Solve the LMIs of Theorems 1-3 (UIO, interval observer, RAO) with "
                                   "cvxpy and a conic solver for a guard configuration and write the "
                                   "gains file the daemon and the simulator read.")
    d.add_argument("--config", metavar="FILE", help="guard configuration (default: configs/guard.toml)")
    d.add_argument("--out", metavar="GAINS.json", required=True, help="where to write the gains")
    d.set_defaults(func=_cmd_design)
    return d


def _cmd_design(args) -> int:
    t0 = time.perf_counter()
    cfg = guard_config(args.config)
    # cvxpy (about a second), timed on its own once the configuration has been read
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
def add_identify(sub):
    i = sub.add_parser("identify", help="fit the vehicle model to a recorded flight, or identify the mock's lag",
                       description="With FILE (a tlog or an MCAP of a nominal flight with the GCS's setpoints): "
                                   "read it through the guard, fit Eq. 5's gains kp and kv and a second-order "
                                   "response lag per axis (PX4: also the velocity loop's ki) and the "
                                   "telemetry's noise, print the fit's quality and, with --out, write a guard "
                                   "configuration with them. Without FILE: step the commanded acceleration of "
                                   "the mock's plant (--plant) and print its lag.")
    i.add_argument("file", nargs="?", metavar="FILE", help="a recorded nominal flight (.tlog or .mcap)")
    i.add_argument("--out", metavar="TOML", help="with FILE: write the fitted model as a guard configuration")
    i.add_argument("--structure", choices=("auto", "paper", "px4"), default="auto",
                   help="with FILE: the model to fit (auto: px4 for a PX4 vehicle, else Eq. 5) (default auto)")
    i.add_argument("--kd", metavar="X,Y,Z", type=_three_floats,
                   help="with FILE: the vehicle's velocity-loop D gains (PX4 MPC_XY_VEL_D_ACC, MPC_XY_VEL_D_ACC, "
                        "MPC_Z_VEL_D_ACC; stock 0.2,0.2,0), taken as known; without them the fitted kv absorbs "
                        "the D term (about kv / (1 + kd)), since a fit cannot tell it from the lag")
    i.add_argument("--plant", choices=("point-mass", "rigid-body", "px4", "arducopter"), default="rigid-body",
                   help="the mock's plant to identify: the paper's point mass or rigid body, or the stock "
                        "PX4 v1.14 / ArduCopter 4.5 controller on its airframe (default rigid-body)")
    i.add_argument("--step", type=positive(float), default=0.5, metavar="M_S2",
                   help="acceleration step size (default 0.5 m/s^2)")
    i.set_defaults(func=_cmd_identify)
    return i


def _three_floats(text: str) -> list:
    import argparse

    try:
        v = [float(x) for x in text.split(",")]
    except ValueError:
        v = []
    if len(v) != 3 or min(v) < 0:
        raise argparse.ArgumentTypeError(f"expected three non-negative numbers X,Y,Z, got {text!r}")
    return v


def _cmd_identify(args) -> int:
    if args.file:
        return _identify_file(args)
    if args.out or args.kd:
        raise UserError("--out and --kd need FILE (the in-process identification prints its lag only)")
    from .identify import identify_sim  # scipy's least squares and the mock's plant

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


def _identify_file(args) -> int:
    import os

    from .identify_log import IdentifyError, config_text, identify_file, unfit

    if not os.path.isfile(args.file):
        raise UserError(f"{args.file}: no such file")
    try:
        fits = identify_file(args.file, None if args.structure == "auto" else args.structure, kd=args.kd)
    except IdentifyError as exc:
        raise UserError(str(exc))
    for f in fits:
        print(f"sysid {f.sysid}: {f.seconds:.0f} s of flight under setpoints, {f.samples} samples "
              f"({f.saturated} left out beyond the tilt limit), model {f.structure}")
        for ax, a in f.axes.items():
            lag = f"wn {a.wn:.2f} rad/s, zeta {a.zeta:.3f}" if a.wn > 0 else "no lag"
            extra = ("" if a.ki is None else f", ki {a.ki:.3g}") + ("" if a.kd is None else f", kd {a.kd:.3g} (given)")
            print(f"  {ax}: kp {a.kp:.3f}, kv {a.kv:.3f}{extra}, {lag}; residual RMS {a.rms:.3f} m/s^2, "
                  f"explains {100 * a.explained:.1f} % of the acceleration")
        print(f"  telemetry noise: sigma_p {f.sigma_p:.4f} m, sigma_v {f.sigma_v:.4f} m/s")
        bad = unfit(f)
        if bad:
            print(f"  gains not usable ({bad}): fly steps and velocity commands, not only a steady path")
    if args.out:
        try:
            with open(args.out, "w") as fh:
                fh.write(config_text(fits[0]))
        except OSError as exc:
            raise UserError(f"cannot write {args.out}: {exc.strerror}")
        print(f"wrote {args.out} (sysid {fits[0].sysid})")
    return 0
