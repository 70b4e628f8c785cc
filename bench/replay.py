"""Replay speed: a long 50 Hz flight through ``mavguard replay``, fast and exact paths side by side.

    python bench/replay.py                 # a 10-minute flight (written once, ~20 s)
    python bench/replay.py --minutes 30
    python bench/replay.py --file FLIGHT.tlog

The flight is ``mavguard.replay.synth.write_flight_tlog`` (paper-bias on the rigid
body, guard compensating, 50 Hz LOCAL_POSITION_NED + ATTITUDE, the GCS's setpoints
and the guard's rewrites, heartbeats): the records a guarded 50 Hz link produces.
Printed, in one run so that the ratios hold on a noisy machine:

* the fast path (``replay()``: extraction in ``replay/fast.py`` + ``Engine.run_log``),
  best of ``--repeat``, and the exact path (every entry through the daemon's ``Guard``);
  each as wall seconds and times real time, and their ratio;
* the engine alone: ``Engine.run_log`` against ``Engine.step`` sample by sample;
* the whole command (``mavguard replay FILE``, a fresh interpreter: imports and the
  report included);
* that both paths agree (flags identical, F_hat to 1e-9).

Measured (2-CPU Xeon VM, Python 3.11, 10-minute flight, 121,556 records, 30,001
samples): fast 0.33-0.36 s (1,670-1,820x real time), exact 2.7-2.8 s (215-225x),
exact / fast 7.4-8.5x; Engine.run_log 5.8 us a sample against 54-57 us for step (9.5x);
the whole command 0.60-0.63 s (950-1,000x).
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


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


def _flight(minutes: float, rate: float) -> Path:
    from mavguard.replay.synth import SynthOptions, write_flight_tlog

    path = Path(tempfile.gettempdir()) / f"mavguard-bench-flight-{minutes:g}min-{rate:g}hz.tlog"
    if not path.exists():
        t0 = time.perf_counter()
        tmp = path.with_suffix(".part")
        write_flight_tlog(str(tmp), SynthOptions(scenario="paper-bias", duration=60.0 * minutes, rate=rate,
                                                 plant="rigid-body"))
        tmp.replace(path)
        print(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB) in {time.perf_counter() - t0:.1f} s")
    return path


def _span(rep) -> float:
    return max(float(v.track.t[-1] - v.track.t[0]) for v in rep.vehicles.values() if v.track is not None)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=10.0, help="flight length to write (default 10)")
    ap.add_argument("--rate", type=float, default=50.0, help="telemetry rate [Hz] (default 50)")
    ap.add_argument("--file", help="replay this .tlog / .mcap instead of writing a flight")
    ap.add_argument("--repeat", type=int, default=3, help="fast-path runs, the best is quoted (default 3)")
    args = ap.parse_args(argv)
    if args.minutes <= 0 or args.rate <= 0 or args.repeat < 1:
        ap.error("--minutes, --rate and --repeat must be positive")

    from mavguard.estimation.engine import Engine
    from mavguard.replay.run import replay

    path = Path(args.file) if args.file else _flight(args.minutes, args.rate)
    if not path.exists():
        ap.error(f"{path}: no such file")
    configs = _configs()
    pick = configs.__getitem__
    print(f"{time.strftime('%Y-%m-%d %H:%M')}  {_machine()}")
    print(f"file {path.name}: {path.stat().st_size / 1e6:.1f} MB")

    fast_walls, fast = [], None
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        fast = replay(str(path), pick)
        fast_walls.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    exact = replay(str(path), pick, exact=True)
    exact_wall = time.perf_counter() - t0
    span = _span(exact)
    best = min(fast_walls)
    print(f"flight: {span:.0f} s of vehicle time, "
          f"{sum(v.counters['telemetry_samples'] for v in exact.vehicles.values())} samples")
    print(f"  {'path':<28} {'wall s':>8} {'x real time':>12}")
    print(f"  {'fast (replay())':<28} {best:8.3f} {span / best:12.0f}   (runs: "
          + ", ".join(f"{w:.3f}" for w in fast_walls) + ")")
    print(f"  {'exact (through Guard)':<28} {exact_wall:8.3f} {span / exact_wall:12.0f}")
    print(f"  exact / fast: {exact_wall / best:.1f}x")

    # the engine alone, on the calls of the first vehicle

    agree = True
    for sysid, vf in fast.vehicles.items():
        ve = exact.vehicles[sysid]
        a, b = vf.track, ve.track
        same = (a.n == b.n and np.array_equal(a.t, b.t) and np.array_equal(a.flag, b.flag)
                and np.array_equal(a.compensated, b.compensated) and np.allclose(a.F_hat, b.F_hat, rtol=1e-9, atol=1e-9))
        agree &= bool(same)
        print(f"vehicle {sysid}: fast and exact paths agree: {same}")
    log = _first_log(path, pick)
    if log is not None:
        cfg = configs[fast.mode]
        t0 = time.perf_counter()
        Engine(cfg).run_log(log)
        t_run = time.perf_counter() - t0
        calls = log.to_calls()
        eng = Engine(cfg)
        t0 = time.perf_counter()
        for c in calls:
            if c is None:
                eng.restart()
            elif c[0] == "forwarded":
                eng.forwarded(c[1], c[2])
            else:
                eng.step(*c)
        t_step = time.perf_counter() - t0
        n = len(log)
        print(f"engine ({fast.mode}): run_log {1e6 * t_run / n:.1f} us a sample, step {1e6 * t_step / n:.1f} us "
              f"a sample: step / run_log {t_step / t_run:.1f}x")

    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-c", "import sys; from mavguard.cli import main; sys.exit(main(sys.argv[1:]))",
                        "replay", str(path), "--no-progress"], capture_output=True, text=True)
    cmd = time.perf_counter() - t0
    print(f"the command (mavguard replay FILE, fresh interpreter): {cmd:.2f} s wall, "
          f"{span / cmd:.0f}x real time, exit status {r.returncode}")
    return 0 if agree and r.returncode == 0 else 1


def _first_log(path: Path, pick):
    """The CallLog of the first vehicle (fast extraction), for the engine comparison."""
    from mavguard.replay.fast import NotFast, extract

    try:
        logs = extract(str(path))
    except NotFast:
        return None
    for v in logs.vehicles.values():
        if v.log is not None and len(v.log):
            return v.log
    return None


if __name__ == "__main__":
    sys.exit(main())
