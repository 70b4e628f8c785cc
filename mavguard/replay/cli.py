"""``mavguard replay FILE``: options, the configuration a recording ran with, the output."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from ..estimation.detector import Detector
from ..options import UserError, guard_config, guard_gains, write_json
from .analysis import TruthError, read_attacker_log, truth_at
from .fleet import add_options as add_fleet_options
from .run import replay
from .source import ReplayError, detect_format, mcap_metadata

EXIT_BROKEN = 1


def add_parser(sub):
    p = sub.add_parser(
        "replay", help="replay a recorded .tlog or MCAP through the detector",
        description="Feed a recorded flight (a .tlog from MAVProxy, QGroundControl or mavguard, or "
                    "mavguard's MCAP) through the same guard and estimation chain the daemon runs, on "
                    "the vehicle's clock, and report what it finds: the flag timeline, the tracking "
                    "metrics of the paper's Section 6.4 for the whole flight and from each detected "
                    "attack onset, and (with --plots) figures. A file that breaks part-way is analysed "
                    "up to the break and the command then exits with status 1.")
    p.add_argument("file", metavar="FILE", help="a .tlog or .mcap recording (with --out: also a folder of "
                                                "them or a quoted glob pattern)")
    p.add_argument("--config", metavar="FILE",
                   help="guard configuration (default: the one an MCAP recording names, else "
                        "configs/guard.toml)")
    p.add_argument("--gains", metavar="FILE", help="gains file (default: configs/gains/default.json)")
    p.add_argument("--mode", choices=("monitor", "compensate"),
                   help="the mode the live guard ran in (default: compensate if the file holds "
                        "rewritten setpoints, else the recording's metadata, else monitor)")
    p.add_argument("--json", metavar="OUT", help="write the report as JSON")
    p.add_argument("--plots", metavar="DIR", help="write PNG figures into DIR")
    p.add_argument("--truth", metavar="ATTACKER.jsonl",
                   help="the attacker's log (sitl-mock attacker --log): plots F_hat against the true "
                        "attack and reports the estimation error")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (never shown on a pipe)")
    p.set_defaults(func=run_cli)
    add_fleet_options(p, run_cli)  # many logs at once: replay/fleet.py, docs/fleet.md
    return p


class _Progress:
    def __init__(self, total: int, enabled: bool):
        self.total = max(1, total)
        self.enabled = enabled
        self.t0 = time.perf_counter()
        self.shown = False

    def __call__(self, offset: int) -> None:
        if not self.enabled or time.perf_counter() - self.t0 < 1.0:
            return
        frac = min(1.0, offset / self.total)
        bar = "#" * int(30 * frac)
        print(f"\rreplay [{bar:<30}] {100 * frac:5.1f}%  {offset / 1e6:.1f}/{self.total / 1e6:.1f} MB",
              end="", file=sys.stderr, flush=True)
        self.shown = True

    def done(self) -> None:
        if self.shown:
            print("\r" + " " * 72 + "\r", end="", file=sys.stderr, flush=True)


def run_cli(args) -> int:
    # what only a replay runs (its configuration's dataclasses, the report): imported here,
    # so that the other commands, which all build this parser, do not compile it
    from ..config import ConfigError, GuardConfig
    from .report import contents, print_report, vehicle_tables

    path = args.file
    try:
        fmt = detect_format(path)
    except ReplayError as exc:
        raise UserError(str(exc)) from None
    note = ""
    cfg = None
    if args.config is None and fmt == "mcap":
        meta = mcap_metadata(path).get("mavguard", {})
        if meta.get("config_toml"):
            try:
                cfg = GuardConfig.from_dict(json.loads(meta["config_toml"]), meta.get("config"))
                note = f"Configuration: as recorded ({meta.get('config')})."
            except (ConfigError, ValueError):
                note = "The recording's configuration could not be read; the default was used."
    if cfg is None:
        cfg = guard_config(args.config)
    gains = guard_gains(args.gains)
    modes = {"monitor": "none", "compensate": cfg.compensation.mode}
    try:
        configs = {m: cfg.engine_config(gains, compensation=c) for m, c in modes.items()}
    except (ValueError, KeyError) as exc:
        raise UserError(f"the configuration and gains do not fit: {exc}") from None
    truth = None
    if args.truth:
        try:
            truth = read_attacker_log(args.truth, cfg.vehicle.kp, cfg.vehicle.kv)
        except TruthError as exc:
            raise UserError(str(exc)) from None
    size = Path(path).stat().st_size
    prog = _Progress(size, sys.stderr.isatty() and not args.no_progress)
    rep = replay(path, lambda m: configs[m], mode=args.mode, use_attitude=cfg.telemetry.use_attitude,
                 progress=prog)
    prog.done()
    tables = vehicle_tables(rep)
    held = contents(rep)
    print_report(rep, tables, sys.stdout, note, held)
    if truth is not None:
        _truth_summary(rep, truth)
    print(f"\nreplayed in {rep.wall_s:.2f} s wall"
          + (f" ({_span(rep) / rep.wall_s:.0f}x real time)" if _span(rep) else ""))
    if args.plots:
        from .plots import write_plots  # matplotlib: slow to import, only for the figures

        det = None
        files = []
        for sysid, vr in rep.vehicles.items():
            if vr.track is None or vr.track.n < 2:
                continue
            det = Detector(cfg.detector, cfg.telemetry.sigma_p, cfg.telemetry.rate)
            files += write_plots(vr.track, args.plots, truth, det.thresholds, Path(path).name)
        print(f"wrote {len(files)} figures to {args.plots}" if files else "no figures: nothing was analysed")
    if args.json:
        write_json(args.json, _doc(rep, tables, truth, note, held))
    if rep.info.error is not None:
        print(f"mavguard: error: {path}: stopped at byte offset {rep.info.error_offset}: {rep.info.error}",
              file=sys.stderr)
        return EXIT_BROKEN
    return 0


def _span(rep) -> float:
    ts = [float(vr.track.t[-1] - vr.track.t[0]) for vr in rep.vehicles.values()
          if vr.track is not None and vr.track.n > 1]
    info = rep.info
    if info.wall_start is not None and info.wall_end is not None:
        ts.append(info.wall_end - info.wall_start)
    return max(ts) if ts else 0.0


def _truth_summary(rep, truth) -> None:
    for sysid, vr in rep.vehicles.items():
        tr = vr.track
        if tr is None:
            continue
        true = truth_at(truth, tr.t)
        sel = np.linalg.norm(true, axis=1) > 0
        if not sel.any():
            continue
        err = np.linalg.norm(tr.F_hat[sel] - true[sel], axis=1)
        print(f"vehicle {sysid}: |F_hat - F_a| during the attack: median {np.median(err):.3f}, "
              f"p90 {np.percentile(err, 90):.3f} m/s^2 (attacker's log {truth.source})")


def _doc(rep, tables, truth, note, held=None) -> dict:
    info = rep.info
    return {
        "file": info.path, "format": info.format, "records": info.records, "error": info.error,
        "error_offset": info.error_offset, "frames": {"v1": info.frames_v1, "v2": info.frames_v2,
                                                       "signed": info.signed, "garbage": info.garbage,
                                                       "rewritten": info.rewritten},
        "skipped": {"corrupt": info.corrupt, "truncated": info.truncated, "garbage_runs": info.garbage,
                    "other_dialect": {str(k): v for k, v in info.other_dialect.items()},
                    "bytes": info.skipped_bytes},
        "unknown_ids": {str(k): v for k, v in info.unknown_ids.items()},
        "contents": held,
        "mode": rep.mode, "note": note, "wall_s": rep.wall_s,
        "vehicles": {str(s): {"autopilot": vr.autopilot, "counters": vr.counters, "pauses": vr.pauses,
                              "reference_problems": vr.ref_problems, "engine_us": vr.engine_us,
                              **tables[s]} for s, vr in rep.vehicles.items()},
    }
