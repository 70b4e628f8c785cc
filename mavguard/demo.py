"""``mavguard demo``: the whole scheme on the wire, in one command.

It starts the mock vehicle (PX4 face, the paper's rigid body, ``--speed`` times real
time), the in-path attacker (the paper's bias attack from 5 s; the AUD from 15 s is
the vehicle's), the guard (``mavguard proxy``) and a built-in GCS that flies the
paper's circle by streaming SET_POSITION_TARGET_LOCAL_NED -- twice: the guard in
monitor mode, then compensating.  It prints the flag timeline and the Section 6.4
table (Upsilon_p, Gamma_p from the attack onset, on the vehicle's telemetry) of both
flights and writes to the output folder::

    monitor.mcap, monitor.tlog, compensate.mcap, compensate.tlog   the guard's recordings
    position.png   p and p_d per axis          error.png     |p - p_d|
    flag.png       the detector's flag         estimate.png  F_hat against the attack
    correction.png u_c                         summary.json  everything printed, as JSON
    work/          the scenario and guard files used, the attacker's log

Ctrl-C stops every process it started.
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import time
from pathlib import Path

import numpy as np

from . import paths
from .options import UserError

__all__ = ["add_parser", "run_demo"]

SCENARIO = "paper-bias"
FLAG_NAMES = {0: "safe", 1: "under attack", 2: "under AUD", 3: "under AUD and attack"}


def add_parser(sub):
    p = sub.add_parser(
        "demo", help="fly the paper's circle through attacker and guard, monitoring then compensating",
        description="Start the mock vehicle (PX4 face), the attacker (the paper's bias attack from 5 s, "
                    "AUD from 15 s), the guard and a built-in GCS that flies the paper's circle; fly it "
                    "twice -- guard in monitor mode, then compensating -- faster than real time; print "
                    "the flag timeline and the Upsilon_p / Gamma_p table of both flights; write the MCAP "
                    "and tlog recordings, PNG plots and summary.json to the output folder.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--out", default="demo-out", metavar="DIR", help="output folder (created)")
    p.add_argument("--speed", type=float, default=5.0, metavar="K",
                   help="vehicle clock = K x wall clock (the flights are 30 s of vehicle time)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.set_defaults(func=_cli)
    return p


def _cli(args) -> int:
    if not (args.speed > 0 and math.isfinite(args.speed)) or args.speed > 20:
        raise UserError("--speed must be in (0, 20]")
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        (out / "work").mkdir(exist_ok=True)
    except OSError as exc:
        raise UserError(f"cannot create the output folder {out}: {exc.strerror}") from None
    return run_demo(out, args.speed, plots=not args.no_plots)


def _interrupt(signum, frame):
    raise KeyboardInterrupt


def _say(text: str = "") -> None:
    print(text, flush=True)


def run_demo(out: Path, speed: float = 5.0, plots: bool = True) -> int:
    # the process harness loads pytest (its fixtures) and the mock vehicle's: slow to import
    from .testing import fly_scenario, start_stack

    t_start = time.monotonic()
    # SIGINT and SIGTERM stop the demo the way Ctrl-C does, also when it was started with
    # SIGINT ignored (a background job of a script: Python then installs no KeyboardInterrupt)
    old = {s: signal.signal(s, _interrupt) for s in (signal.SIGINT, signal.SIGTERM)}
    _say(f"mavguard demo: the paper's circle with its bias attack from 5 s and AUD from 15 s, mock PX4 "
         f"vehicle at {speed:g}x real time, attacker in the link, flown twice")
    _say(f"output folder: {out.resolve()}/")
    results = {}
    try:
        for i, mode in enumerate(("monitor", "compensate")):
            what = ("guard detects and alerts, setpoints forwarded unchanged" if mode == "monitor"
                    else "guard detects and cancels the attack in the setpoints it forwards")
            _say(f"[{i + 1}/2] {mode}: {what} ...")
            t0 = time.monotonic()
            work = out / "work" / mode
            stack = start_stack(scenario=SCENARIO, speed=speed, mode=mode, work_dir=work,
                                record=out / f"{mode}.mcap", tlog=out / f"{mode}.tlog",
                                attacker_kwargs={"log": work / "attack.jsonl"})
            try:
                pids = " ".join(f"{p.program.split()[-1]} {p.pid}" for p in stack.processes())
                _say(f"      started ({pids}); flying {stack.t_end:g} s of vehicle time")
                res = fly_scenario(stack)
            finally:
                stack.stop()
            res["wall_s"] = time.monotonic() - t0
            res["attack_log"] = str(stack.attack_log)
            res["stack"] = stack
            results[mode] = res
            m = res["metrics"]
            _say(f"      done in {res['wall_s']:.1f} s: Y_p {m['mae_p']:.4f} m from the attack onset")
    except KeyboardInterrupt:
        _say("mavguard demo: interrupted; every process it started is stopped")
        return 130
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    _say()
    _print_timeline(results)
    _say()
    _print_table(results)
    files = [f"{m}.{ext}" for m in results for ext in ("mcap", "tlog")]
    if plots:
        try:
            files += make_plots(out, results)
        except Exception as exc:  # noqa: BLE001 - the flights and recordings are the result
            _say(f"plots skipped: {type(exc).__name__}: {exc}")
    summary = _summary(results, speed, time.monotonic() - t_start, files)
    (out / "summary.json").write_text(json.dumps(summary, indent=1, default=_json) + "\n")
    files.append("summary.json")
    _say()
    _say(f"wrote {', '.join(files)} to {out}/")
    _say("open the .mcap files in Foxglove (plot /guard/state.p[0], /guard/estimate.F_hat[0], /guard/flag.flag),"
         " the .tlog files in QGroundControl or MAVProxy")
    _say(f"wall time {time.monotonic() - t_start:.1f} s")
    return 0


def _json(o):
    if hasattr(o, "tolist"):
        return o.tolist()
    return str(o)


def _print_timeline(results: dict) -> None:
    _say("flag timeline (the guard's verdicts; paper time: 0 = start of the circle, attack at 5 s, AUD at 15 s):")
    for mode, res in results.items():
        parts = []
        for f in res["flags"]:
            parts.append(f"{f['tau']:6.2f} s  {f['flag']} {FLAG_NAMES[f['flag']]}"
                         + (", compensated" if f["compensated"] else ""))
        _say(f"  {mode}:")
        for p in parts:
            _say(f"    {p}")


def _print_table(results: dict) -> None:
    some = next(iter(results.values()))
    t0 = some["t0"]
    phases = [(p["from"] - t0, p["to"] - t0) for p in some["metrics"]["phases"]]
    head = "".join(f"{f'Y_p {a:g}-{b:g} s':>15}" for a, b in phases)
    _say("tracking error from the attack onset (Section 6.4, on the vehicle's 50 Hz telemetry):")
    _say(f"  {'guard':<12}{'Y_p [m]':>10}{'G_p [m]':>10}{head}{'detected after':>16}{'alerts':>8}")
    for mode, res in results.items():
        m = res["metrics"]
        ph = "".join(f"{p['mae_p']:15.4f}" for p in m["phases"])
        d = res["detection"]["delay"]
        n_alerts = sum(1 for s in res["statustext"] if str(s[2]).startswith("mavguard"))
        _say(f"  {mode:<12}{m['mae_p']:10.4f}{m['std_p']:10.4f}{ph}"
             f"{('-' if d is None else f'{d:.2f} s'):>16}{n_alerts:>8}")


def _summary(results: dict, speed: float, wall: float, files: list) -> dict:
    out = {"scenario": SCENARIO, "speed": speed, "wall_s": wall, "files": files, "runs": {}}
    for mode, res in results.items():
        g = res["guard"] or {}
        out["runs"][mode] = {
            "t0": res["t0"], "onset_vehicle_s": res["onset"], "flags": res["flags"],
            "sequence": res["sequence"], "detection": res["detection"], "metrics": res["metrics"],
            "statustext": res["statustext"], "wall_s": res["wall_s"],
            "guard": {"frames": g.get("frames"), "vehicles": g.get("vehicles"), "recording": g.get("recording"),
                      "counters": g.get("guard")},
            "gcs": res["gcs"],
        }
    return out


# --------------------------------------------------------------------------------------
# plots
# --------------------------------------------------------------------------------------

def _series(mcap: Path) -> dict:
    from .recording import iter_mcap_records  # mcap: only the plots read the recordings back

    s = {k: [] for k in ("state", "flag", "estimate", "residuals")}
    topics = {f"/guard/{k}": k for k in s}
    for topic, _, doc in iter_mcap_records(mcap, list(topics)):
        s[topics[topic]].append(doc)
    out = {}
    if s["state"]:
        out["t_state"] = np.array([d["t_vehicle"] for d in s["state"]])
        out["p"] = np.array([d["p"] for d in s["state"]])
    for k in ("flag", "estimate", "residuals"):
        if s[k]:
            out["t_" + k] = np.array([d["t_vehicle"] for d in s[k]])
    if s["flag"]:
        out["flag"] = np.array([d["flag"] for d in s["flag"]])
    if s["estimate"]:
        out["F_hat"] = np.array([d["F_hat"] for d in s["estimate"]], dtype=float)
        out["u_c"] = np.array([d["u_c"] for d in s["estimate"]], dtype=float)
    return out


def _attack_truth(log_path: Path, kp, kv):
    """F_a = kp delta + kv delta' + delta'' (the GCS sends p, v and a) from the attacker's log."""
    t, F = [], []
    try:
        with open(log_path) as f:
            for line in f:
                rec = json.loads(line)
                if rec.get("event") != "tamper":
                    continue
                d, dd, ddd = (np.array(rec.get(k) or [0, 0, 0], float) for k in ("delta", "delta_dot", "delta_ddot"))
                t.append(rec["t"])
                F.append(kp * d + kv * dd + ddd)
    except OSError:
        pass
    return np.array(t), np.array(F)


def make_plots(out: Path, results: dict) -> list:
    # matplotlib, and the configuration's dataclasses: only for the figures, after the flights
    from .config import GuardConfig
    from .replay.plots import pyplot, save_figure

    plt = pyplot()
    cfg = GuardConfig.load(str(paths.shipped(paths.DEFAULT_GUARD)) if paths.shipped(paths.DEFAULT_GUARD) else None)
    kp, kv = np.array(cfg.vehicle.kp), np.array(cfg.vehicle.kv)
    runs = {}
    for mode, res in results.items():
        st = res["stack"]
        ser = _series(out / f"{mode}.mcap")
        ser["lead"] = st.lead_in
        ser["t0"] = st.t0
        ser["truth"] = _attack_truth(Path(res["attack_log"]), kp, kv)
        runs[mode] = ser
    colors = {"monitor": "tab:red", "compensate": "tab:green"}
    files = []

    def events(ax, t0):
        for x, label in ((5.0, "attack"), (15.0, "AUD")):
            ax.axvline(x, color="0.6", ls=":", lw=1)
            ax.text(x, 1.0, f" {label}", transform=ax.get_xaxis_transform(), va="top", fontsize=8, color="0.4")

    # position vs p_d per axis
    fig, axs = plt.subplots(3, 1, figsize=(10, 7.5), sharex=True)
    for mode, s in runs.items():
        if "p" not in s:
            continue
        tau = s["t_state"] - s["t0"]
        pd = np.array([s["lead"].at(t)[0] for t in s["t_state"]])
        for i, ax in enumerate(axs):
            if mode == "monitor":
                ax.plot(tau, pd[:, i], color="k", lw=1.2, label="p_d (GCS)")
            ax.plot(tau, s["p"][:, i], color=colors[mode], lw=1, label=f"p ({mode})")
    for i, ax in enumerate(axs):
        ax.set_ylabel(f"{'NED'[i]} [m]")
        events(ax, 0)
        ax.grid(alpha=0.3)
    axs[0].legend(loc="upper left", fontsize=8, ncol=3)
    axs[-1].set_xlabel("paper time [s]")
    axs[0].set_title("vehicle position against the GCS's trajectory (telemetry, NED)")
    files.append(save_figure(fig, out / "position.png").name)

    # |p - p_d|
    fig, ax = plt.subplots(figsize=(10, 4))
    for mode, s in runs.items():
        if "p" not in s:
            continue
        pd = np.array([s["lead"].at(t)[0] for t in s["t_state"]])
        ax.semilogy(s["t_state"] - s["t0"], np.maximum(np.linalg.norm(s["p"] - pd, axis=1), 1e-4),
                    color=colors[mode], lw=1, label=mode)
    ax.set_ylabel("|p - p_d| [m]")
    ax.set_xlabel("paper time [s]")
    ax.set_title("tracking error")
    events(ax, 0)
    ax.grid(alpha=0.3, which="both")
    ax.legend()
    files.append(save_figure(fig, out / "error.png").name)

    # flag
    fig, ax = plt.subplots(figsize=(10, 3))
    for k, (mode, s) in enumerate(runs.items()):
        if "flag" in s:
            ax.step(s["t_flag"] - s["t0"], s["flag"] + 0.06 * k, where="post", color=colors[mode], label=mode)
    ax.set_yticks([0, 1, 2, 3])
    ax.set_yticklabels([f"{i} {FLAG_NAMES[i]}" for i in range(4)], fontsize=8)
    ax.set_xlabel("paper time [s]")
    ax.set_title("the detector's flag (Eq. 28)")
    events(ax, 0)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    files.append(save_figure(fig, out / "flag.png").name)

    # F_hat vs the attacker's truth
    fig, axs = plt.subplots(3, 1, figsize=(10, 7.5), sharex=True)
    for mode, s in runs.items():
        if "F_hat" not in s:
            continue
        for i, ax in enumerate(axs):
            ax.plot(s["t_estimate"] - s["t0"], s["F_hat"][:, i], color=colors[mode], lw=1, label=f"F_hat ({mode})")
    mon = runs.get("monitor") or next(iter(runs.values()))
    tt, F = mon["truth"]
    if len(tt):
        for i, ax in enumerate(axs):
            ax.plot(tt - mon["t0"], F[:, i], color="k", lw=1, ls="--", label="F_a (attacker's log)")
    for i, ax in enumerate(axs):
        ax.set_ylabel(f"{'NED'[i]} [m/s^2]")
        events(ax, 0)
        ax.grid(alpha=0.3)
    axs[0].legend(fontsize=8, ncol=3, loc="upper left")
    axs[-1].set_xlabel("paper time [s]")
    axs[0].set_title("attack estimate F_hat against the attack's effect kp d + kv d' + d''")
    files.append(save_figure(fig, out / "estimate.png").name)

    # u_c
    comp = runs.get("compensate")
    if comp is not None and "u_c" in comp:
        fig, ax = plt.subplots(figsize=(10, 4))
        for i in range(3):
            ax.plot(comp["t_estimate"] - comp["t0"], comp["u_c"][:, i], lw=1, label=f"u_c {'NED'[i]}")
        ax.set_ylabel("[m/s^2]")
        ax.set_xlabel("paper time [s]")
        ax.set_title("ISMSC correction u_c sent as acceleration feed-forward (compensate run)")
        events(ax, 0)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        files.append(save_figure(fig, out / "correction.png").name)
    return files
