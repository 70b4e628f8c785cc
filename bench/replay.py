"""Replay speed: a long 50 Hz flight through ``mavguard replay``, through the daemon's own guard.

    python bench/replay.py                 # a 10-minute flight (written once, ~20 s)
    python bench/replay.py --minutes 30
    python bench/replay.py --file FLIGHT.tlog

The flight is ``mavguard.replay.synth.write_flight_tlog`` (paper-bias on the rigid
body, guard compensating, LOCAL_POSITION_NED + ATTITUDE at 50 Hz, the GCS's setpoints
at 25 Hz and the guard's rewrites, heartbeats): the records a guarded offboard link
produces.  Printed, in one run so that the ratios hold on a noisy machine:

* ``replay()`` (read, the guard pass, the engine), best of ``--repeat``, as wall seconds
  and times real time, and where that time goes: reading the file into events, the
  events through ``Guard`` and the detect stage, the engine's calls as arrays, the
  engine itself (``Engine.run_log``);
* the engine alone: ``Engine.run_log`` against ``Engine.step`` sample by sample;
* the whole command (``mavguard replay FILE`` in a fresh interpreter, the report
  included) and the same interpreter's start (imports, no file): the command's
  rate with and without it; the modules' bytecode cached, as an installed package
  runs (``--no-bytecode-cache``: the environment as it is).
"""

from __future__ import annotations

import argparse
import gc
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path



def _machine() -> str:
    cpu = platform.processor() or ""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return f"{cpu or 'unknown CPU'}, {os.cpu_count()} CPUs, Python {platform.python_version()}"


def _configs():
    from mavguard.config import GuardConfig
    from mavguard.estimation.gains import load_gains
    from mavguard.paths import shipped

    cfg = GuardConfig.load(str(shipped("guard.toml")))
    gains = load_gains(shipped("gains/default.json"))
    return {m: cfg.engine_config(gains, compensation="none" if m == "monitor" else cfg.compensation.mode)
            for m in ("monitor", "compensate")}


def _flight(minutes: float, rate: float, sp_rate: float) -> Path:
    from mavguard.replay.synth import SynthOptions, write_flight_tlog

    path = Path(tempfile.gettempdir()) / f"mavguard-bench-flight-{minutes:g}min-{rate:g}hz-sp{sp_rate:g}hz.tlog"
    if not path.exists():
        t0 = time.perf_counter()
        tmp = path.with_suffix(".part")
        write_flight_tlog(str(tmp), SynthOptions(scenario="paper-bias", duration=60.0 * minutes, rate=rate,
                                                 setpoint_rate=sp_rate, plant="rigid-body"))
        tmp.replace(path)
        print(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB) in {time.perf_counter() - t0:.1f} s")
    return path


def _span(rep) -> float:
    return max(float(v.track.t[-1] - v.track.t[0]) for v in rep.vehicles.values() if v.track is not None)


def _fresh_env(cached: bool) -> dict:
    """The environment of the fresh interpreters.  ``cached``: with the modules' bytecode
    written once and read at each start, as an installed package (pip compiles it) or a
    checkout that may write its ``__pycache__`` runs; kept in a folder of its own under
    the temporary directory (PYTHONPYCACHEPREFIX), not in the tree.  Without it, under
    PYTHONDONTWRITEBYTECODE=1, every module changed since its bytecode was last written
    is compiled again at every start (tens of ms for the estimation modules), and the
    figure measures the checkout's history rather than the command."""
    env = dict(os.environ)
    if cached:
        env.pop("PYTHONDONTWRITEBYTECODE", None)
        env["PYTHONPYCACHEPREFIX"] = str(Path(tempfile.gettempdir()) / "mavguard-bench-pycache")
    return env


def _fresh(args: list, env: dict) -> float:
    """Wall seconds of a fresh interpreter running ``mavguard ARGS`` (best of 3, after one
    untimed run that writes the bytecode when ``env`` caches it)."""
    best = None
    for i in range(4):
        t0 = time.perf_counter()
        r = subprocess.run([sys.executable, "-c", "import sys; from mavguard.cli import main; "
                            "sys.exit(main(sys.argv[1:]))", *args], capture_output=True, text=True, env=env)
        w = time.perf_counter() - t0
        if r.returncode != 0:
            raise SystemExit(f"mavguard {' '.join(args)} exited {r.returncode}: {r.stderr[-500:]}")
        if i:
            best = w if best is None else min(best, w)
    return best


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=10.0, help="flight length to write (default 10)")
    ap.add_argument("--rate", type=float, default=50.0, help="telemetry rate [Hz] (default 50)")
    ap.add_argument("--setpoint-rate", type=float, default=25.0, help="the GCS's setpoint rate [Hz] (default 25)")
    ap.add_argument("--file", help="replay this .tlog / .mcap instead of writing a flight")
    ap.add_argument("--repeat", type=int, default=3, help="replay() runs, the best is quoted (default 3)")
    ap.add_argument("--no-bytecode-cache", action="store_true",
                    help="time the command in the environment as it is (under PYTHONDONTWRITEBYTECODE=1 the "
                         "changed modules compile at every start); default: their bytecode cached, as installed")
    args = ap.parse_args(argv)
    if args.minutes <= 0 or args.rate <= 0 or args.setpoint_rate <= 0 or args.repeat < 1:
        ap.error("--minutes, --rate, --setpoint-rate and --repeat must be positive")

    from mavguard.estimation.engine import Engine
    from mavguard.replay.run import _run_engine_log, guard_calls, replay
    from mavguard.replay.source import events

    path = Path(args.file) if args.file else _flight(args.minutes, args.rate, args.setpoint_rate)
    if not path.exists():
        ap.error(f"{path}: no such file")
    configs = _configs()
    pick = configs.__getitem__
    print(f"{time.strftime('%Y-%m-%d %H:%M')}  {_machine()}")
    print(f"file {path.name}: {path.stat().st_size / 1e6:.1f} MB")

    walls, rep = [], None
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        rep = replay(str(path), pick)
        walls.append(time.perf_counter() - t0)
    span = _span(rep)
    best = min(walls)
    print(f"flight: {span:.0f} s of vehicle time, "
          f"{sum(v.counters['telemetry_samples'] for v in rep.vehicles.values())} samples, "
          f"{rep.info.records} records")
    print(f"  replay(): {best:.3f} s wall, {span / best:.0f}x real time   (runs: "
          + ", ".join(f"{w:.3f}" for w in walls) + ")")

    # where the time goes (one run, phase by phase; the cyclic collector off, as in replay())
    gc.disable()
    t0 = time.perf_counter()
    info, stream = events(str(path))
    batches = list(stream)
    evs = [e for b in batches for e in b]
    t1 = time.perf_counter()
    calls, _ = guard_calls(iter(batches))
    t2 = time.perf_counter()
    logs = {s: vc.log for s, vc in calls.items()}
    t3 = time.perf_counter()
    for s, log in logs.items():
        _run_engine_log(log, configs[rep.mode], s)
    t4 = time.perf_counter()
    gc.enable()
    print(f"  phases: read {t1 - t0:.3f} s ({len(evs)} events, {1e6 * (t1 - t0) / max(1, len(evs)):.1f} us each),"
          f" guard {t2 - t1:.3f} s ({1e6 * (t2 - t1) / max(1, len(evs)):.1f} us an event),"
          f" engine {t4 - t3:.3f} s")

    log = next((lg for lg in logs.values() if len(lg)), None)
    if log is not None:
        cfg = configs[rep.mode]
        t0 = time.perf_counter()
        Engine(cfg).run_log(log)
        t_run = time.perf_counter() - t0
        calls_l = log.to_calls()
        eng = Engine(cfg)
        t0 = time.perf_counter()
        for c in calls_l:
            if c is None:
                eng.restart()
            elif c[0] == "forwarded":
                eng.forwarded(c[1], c[2])
            else:
                eng.step(*c)
        t_step = time.perf_counter() - t0
        n = len(log)
        print(f"engine ({rep.mode}): run_log {1e6 * t_run / n:.1f} us a sample, step {1e6 * t_step / n:.1f} us "
              f"a sample: step / run_log {t_step / t_run:.1f}x")

    env = _fresh_env(not args.no_bytecode_cache)
    cmd = _fresh(["replay", str(path), "--no-progress"], env)
    start = _fresh(["replay", "--help"], env)  # the same interpreter, imports and parser, no file
    print(f"the command (mavguard replay FILE, fresh interpreter, best of 3, bytecode "
          f"{'as the environment has it' if args.no_bytecode_cache else 'cached'}): {cmd:.2f} s wall, "
          f"{span / cmd:.0f}x real time; its start (mavguard replay --help): {start:.2f} s; "
          f"without it: {cmd - start:.2f} s, {span / (cmd - start):.0f}x real time")
    return 0


if __name__ == "__main__":
    sys.exit(main())
