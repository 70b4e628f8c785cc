"""``mavguard replay DIR_OR_GLOB... --out FOLDER [--workers N | --scheduler ADDRESS]``:
many recorded flights at once (docs/fleet.md).

Each log is replayed by the very function ``mavguard replay FILE --json OUT`` runs
(``replay/cli.py``'s handler, handed to ``add_options`` so that this module does not
import the command back), in a worker, with its printed report discarded; the JSON
document it writes is carried back and written to ``FOLDER/<log file name>.json``
unchanged.  The parallel map is ``mavguard.fleet.run_many``.  From each document
comes one entry of the summary (``FOLDER/summary.json``, ``FOLDER/summary.csv``); a log
that fails is an entry with its error, and the others go on.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import functools
import glob
import io
import json
import os
import random
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Callable, Optional

from ..fleet import INSTALL, FleetError, Progress, have_dask, run_many, usable_cpus
from ..options import EXIT_USAGE, UserError, guard_config, guard_gains, positive

__all__ = ["add_options", "run_fleet", "expand", "replay_log", "summary_entry", "write_summary",
           "untimed", "CSV_COLUMNS", "TIMED", "synthetic_fleet"]

#: the suffixes a folder's logs have
SUFFIXES = (".tlog", ".mcap")
#: the options a fleet takes and a single replay does not
OWN = ("more", "workers", "scheduler", "out")
#: options of a single replay that name one log's extra inputs or outputs
ONE_LOG = ("json", "plots", "truth")
#: the summary's CSV columns: one row per vehicle of each log (a log without one: one row)
CSV_COLUMNS = ("file", "error", "format", "records", "duration_s", "mode", "vehicle", "autopilot", "samples",
               "analysed", "reference", "flags", "compensated", "first_attack_s", "upsilon_p")
#: the report's fields that are wall-clock measurements (top level; per vehicle)
TIMED = (("wall_s",), ("engine_us",))


# --- the command-line side --------------------------------------------------------------

def add_options(p: argparse.ArgumentParser, single: Callable) -> None:
    """The fleet's options on ``mavguard replay``'s parser; ``single`` is its handler."""
    p.add_argument("more", nargs="*", metavar="FILE",
                   help="more logs, folders (their .tlog and .mcap files) or quoted glob patterns "
                        "('logs/**/*.tlog'): with --out")
    g = p.add_argument_group("many logs (docs/fleet.md)")
    g.add_argument("--out", metavar="FOLDER",
                   help="replay every log given and write FOLDER/<log file name>.json (the --json "
                        "document of each) and FOLDER/summary.csv, FOLDER/summary.json")
    g.add_argument("--workers", type=positive(int), metavar="N",
                   help="replay N logs at a time in local worker processes (default 1: one by one in "
                        "this process; at most the CPUs this process may use; more than 1 needs "
                        f"dask: {INSTALL})")
    g.add_argument("--scheduler", metavar="ADDRESS",
                   help="replay on the dask.distributed cluster whose scheduler is at ADDRESS "
                        "(tcp://HOST:8786); its workers need mavguard installed and must see the logs "
                        "at the paths given")
    p.set_defaults(func=functools.partial(dispatch, single))


def dispatch(single: Callable, args) -> int:
    """One log as before; many (any fleet option given) through ``run_fleet``."""
    if args.out is None and (args.more or args.workers is not None or args.scheduler is not None):
        raise UserError("replaying many logs writes one report per log: give --out FOLDER")
    if args.out is not None:
        return run_fleet(args, single)
    if os.path.isdir(args.file) or (_has_magic(args.file) and not os.path.exists(args.file)):
        raise UserError(f"{args.file}: a folder or a pattern: replaying many logs writes one report per "
                        f"log: give --out FOLDER")
    return single(args)


def _has_magic(s: str) -> bool:
    return any(c in s for c in "*?[")


def expand(args: list) -> list:
    """The logs the arguments name, in their order (a folder's and a pattern's sorted by
    name), each once; a mistake is a ``UserError``."""
    out, seen = [], set()
    for a in args:
        if os.path.isdir(a):
            found = sorted(str(Path(a) / n) for n in os.listdir(a)
                           if n.lower().endswith(SUFFIXES) and os.path.isfile(os.path.join(a, n)))
            if not found:
                raise UserError(f"{a}: no .tlog or .mcap file in this folder")
        elif os.path.exists(a):
            found = [a]
        elif _has_magic(a):
            found = sorted(p for p in glob.glob(a, recursive=True) if os.path.isfile(p))
            if not found:
                raise UserError(f"no file matches {a}")
        else:
            raise UserError(f"{a}: no such file or folder")
        for p in found:
            key = os.path.realpath(p)
            if key not in seen:
                seen.add(key)
                out.append(p)
    names: dict = {}
    for p in out:
        other = names.setdefault(Path(p).name, p)
        if other != p:
            raise UserError(f"two logs are named {Path(p).name} ({other}, {p}): their reports would both be "
                            f"{Path(p).name}.json; replay them into different --out folders")
    return out


def run_fleet(args, single: Callable) -> int:
    given = [o for o in ONE_LOG if getattr(args, o, None)]
    if given:
        raise UserError(f"--{given[0]} takes one log; with --out each log's report is FOLDER/<log file name>.json")
    logs = expand([args.file, *args.more])
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out}: not a folder")
    workers = args.workers or 1
    if (workers > 1 or args.scheduler) and not have_dask():
        raise UserError(f"{'--scheduler' if args.scheduler else '--workers ' + str(workers)} needs dask.distributed: "
                        f"{INSTALL}")
    # the mistakes every log would make: once, before any starts
    guard_config(getattr(args, "config", None))
    guard_gains(getattr(args, "gains", None))
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"--out {out}: {exc.strerror}") from None
    cpus = usable_cpus()
    if args.scheduler:
        if args.workers:
            print(f"mavguard: --workers is for local processes; the cluster at {args.scheduler} runs its own",
                  file=sys.stderr)
        where = f"on the dask cluster at {args.scheduler}"
    else:
        if workers > cpus:
            print(f"mavguard: --workers {workers} on {cpus} CPUs: {cpus} worker processes", file=sys.stderr)
        n = min(workers, cpus, len(logs))
        where = f"in {n} local worker processes" if n > 1 else "in this process"
    options = {k: v for k, v in vars(args).items() if k not in OWN and k != "func"}
    prog = Progress("replay", "logs", enabled=not args.no_progress)
    t0 = time.perf_counter()
    try:
        outcomes = run_many(functools.partial(replay_log, single, options), logs, workers,
                            scheduler=args.scheduler, progress=prog)
    except FleetError as exc:
        raise UserError(str(exc)) from None
    wall = time.perf_counter() - t0
    entries, written = [], 0
    for path, o in zip(logs, outcomes):
        report = out / (Path(path).name + ".json")
        if o.ok:
            entry = o.value["summary"]
            if o.value["report"] is not None:
                report.write_text(o.value["report"])
                written += 1
            else:
                report.unlink(missing_ok=True)  # not a previous run's report beside this run's summary
        else:
            entry = summary_entry(path, None, o.error)
            report.unlink(missing_ok=True)
        entries.append(entry)
    write_summary(out, entries)
    failed = [e for e in entries if e["error"] is not None]
    print(f"replayed {len(logs)} logs {where} in {wall:.1f} s ({len(logs) / wall:.1f} logs/s): "
          f"{len(logs) - len(failed)} without error, {len(failed)} with")
    for e in failed[:10]:
        print(f"  {e['file']}: {e['error']}")
    if len(failed) > 10:
        print(f"  ... and {len(failed) - 10} more (summary.csv)")
    print(f"wrote {out / 'summary.csv'}, {out / 'summary.json'} and {written} log reports")
    return 1 if failed else 0


# --- the worker's unit ------------------------------------------------------------------

# one replay at a time per process: the handler prints to sys.stdout, which the
# redirection below swaps for the whole process (a cluster's worker may run several
# threads; the guard pass holds the GIL anyway, so they would not run faster)
_ONE_AT_A_TIME = threading.Lock()


def replay_log(single: Callable, options: dict, path: str) -> dict:
    """``mavguard replay PATH --json OUT`` (``single`` with ``options``): the document it
    wrote (text, None if it wrote none), its error (None), and the summary entry."""
    error = None
    with tempfile.TemporaryDirectory(prefix="mavguard-fleet-") as tmp:
        js = Path(tmp) / (Path(path).name + ".json")
        ns = argparse.Namespace(**{**options, "file": path, "json": str(js), "plots": None, "truth": None,
                                   "no_progress": True})
        printed, errors = io.StringIO(), io.StringIO()
        with _ONE_AT_A_TIME, contextlib.redirect_stdout(printed), contextlib.redirect_stderr(errors):
            try:
                status = single(ns)
            except UserError as exc:
                status, error = EXIT_USAGE, _unprefixed(str(exc), path)
        if status and error is None:
            error = _error_line(errors.getvalue(), path) or f"exit status {status}"
        report = js.read_text() if js.exists() else None
    doc = json.loads(report) if report is not None else None
    return {"report": report, "error": error, "summary": summary_entry(path, doc, error)}


def _error_line(err: str, path: str) -> Optional[str]:
    lines = [ln[len("mavguard: error: "):] for ln in err.splitlines() if ln.startswith("mavguard: error: ")]
    if not lines:
        return None
    return _unprefixed(lines[-1], path)


def _unprefixed(msg: str, path: str) -> str:
    """An error line without the log's path in front (the summary's file column has it)."""
    return msg[len(path) + 2:] if msg.startswith(path + ": ") else msg


# --- the summary ------------------------------------------------------------------------

def summary_entry(path: str, doc: Optional[dict], error: Optional[str]) -> dict:
    """One log's line of the summary, from its report (``doc``; None if there is none)."""
    e = {"file": path, "error": error, "format": None, "records": None, "duration_s": None, "mode": None,
         "vehicles": []}
    if doc is None:
        return e
    held = doc.get("contents") or {}
    e.update(format=doc.get("format"), records=doc.get("records"), duration_s=held.get("span_s"),
             mode=doc.get("mode"))
    for sysid, v in doc.get("vehicles", {}).items():
        c = v["counters"]
        reference = c["setpoints"] > c["setpoints_unusable"]
        flags: list = []
        for t in v.get("transitions", []):
            if t["flag"] not in flags:
                flags.append(t["flag"])
        whole = (v.get("metrics") or {}).get("whole") or {}
        e["vehicles"].append({
            "sysid": int(sysid), "autopilot": v["autopilot"], "samples": c["telemetry_samples"],
            "analysed": c["estimated"], "reference": "setpoints" if reference else "none", "flags": flags,
            "compensated": any(t["compensated"] for t in v.get("transitions", [])),
            "first_attack_s": v["onsets"][0] if v.get("onsets") else None,
            "upsilon_p": whole.get("mae_p") if reference else None})
    return e


def _cell(x) -> str:
    if x is None:
        return ""
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, list):
        return " ".join(str(v) for v in x)
    return repr(x) if isinstance(x, float) else str(x)


def write_summary(folder: Path, entries: list) -> None:
    """FOLDER/summary.json ({"files": [...]}) and FOLDER/summary.csv (a row per vehicle)."""
    folder = Path(folder)
    doc = {"logs": len(entries), "failed": sum(1 for e in entries if e["error"] is not None), "files": entries}
    (folder / "summary.json").write_text(json.dumps(doc, indent=1, allow_nan=True) + "\n")
    with open(folder / "summary.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(CSV_COLUMNS)
        for e in entries:
            head = [e["file"], e["error"], e["format"], e["records"], e["duration_s"], e["mode"]]
            for v in e["vehicles"] or [None]:
                tail = [None] * 9 if v is None else [
                    v["sysid"], v["autopilot"], v["samples"], v["analysed"], v["reference"], v["flags"],
                    v["compensated"], v["first_attack_s"], v["upsilon_p"]]
                w.writerow([_cell(x) for x in head + tail])


def untimed(doc: dict) -> dict:
    """A replay's report without its wall-clock measurements (``TIMED``): what two runs of
    the same log, on any number of workers, give identically."""
    out = {k: v for k, v in doc.items() if k not in TIMED[0]}
    out["vehicles"] = {s: {k: x for k, x in v.items() if k not in TIMED[1]}
                       for s, v in doc.get("vehicles", {}).items()}
    return out


# --- synthetic fleets (tests and bench) ---------------------------------------------------

_SCENARIOS = ("paper-bias", "paper-hybrid", "paper-aud-bias", "paper-aud-hybrid")


def fleet_specs(n: int, seed: int = 0, duration: float = 60.0) -> list:
    """``n`` seeded, varied flights (``replay.synth.SynthOptions`` keyword sets): the four
    paper scenarios, guard compensating or not, each with a telemetry gap, some with a
    reboot, MAVLink 1 frames mixed in or a second vehicle.  Flight i is the same for any ``n``."""
    specs = []
    for i in range(n):
        rng = random.Random(f"{seed}:{i}")
        s = {"scenario": rng.choice(_SCENARIOS), "duration": duration, "rate": 50.0,
             "setpoint_rate": rng.choice((25.0, 50.0)), "compensate": rng.random() < 0.7,
             "t0_wall": 1.7e9 + 86400.0 * i + round(rng.uniform(0, 3600), 3)}
        if rng.random() < 0.2:
            s["reboot_at"] = round(rng.uniform(0.3, 0.8) * duration, 2)
        # a telemetry gap at its own time in every flight: no two flights give the same figures
        a = round(rng.uniform(0.1, 0.9) * duration, 2)
        s["gap"] = (a, round(a + rng.uniform(0.1, 1.5), 2))
        s["mavlink1_every"] = rng.choice((0, 0, 0, 7, 13))
        s["second_vehicle"] = rng.random() < 0.1
        specs.append(s)
    return specs


def _write_flight(job: tuple) -> str:
    from .synth import SynthOptions, write_flight_tlog

    path, spec = job
    part = path + ".part"
    write_flight_tlog(part, SynthOptions(**spec))
    os.replace(part, path)
    return path


def synthetic_fleet(folder, n: int, seed: int = 0, duration: float = 60.0, workers: int = 1,
                    reuse: bool = False, progress=None) -> list:
    """Write ``fleet_specs(n, seed, duration)`` as FOLDER/flight-NNNN.tlog (``reuse``: keep
    the files already there); their paths, in order."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    paths = [str(folder / f"flight-{i:04d}.tlog") for i in range(n)]
    todo = [(p, s) for p, s in zip(paths, fleet_specs(n, seed, duration)) if not (reuse and os.path.exists(p))]
    for o in run_many(_write_flight, todo, workers, progress=progress):
        if not o.ok:
            raise RuntimeError(f"writing a synthetic flight failed: {o.error}\n{o.traceback}")
    return paths
