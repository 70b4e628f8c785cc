"""Bench: `mavguard evaluate --suite attacks` with --workers 1 and --workers 2.

    python bench/evaluate.py [--flights 200] [--duration 60] [--seed 0] [--workers 2]

Runs the command twice in subprocesses (same seed, same flights), checks that the two
JSON documents are the same bytes, and prints the wall time of each and the speed-up.
The attacks suite's JSON holds no wall time, so the comparison is of the whole file.
Not a test: on a shared machine the speed-up depends on what else runs (the figure
printed is what this machine gave now; two workers can give at most 2x, minus the
pool's start-up and the slowest flight at the end).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time


def run(flights: int, duration: float, seed: int, workers: int, out: str) -> float:
    cmd = [sys.executable, "-m", "mavguard", "evaluate", "--suite", "attacks", "--flights", str(flights),
           "--duration", str(duration), "--seed", str(seed), "--workers", str(workers), "--no-progress",
           "--json", out]
    t0 = time.perf_counter()
    p = subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    wall = time.perf_counter() - t0
    if p.returncode not in (0, 1):  # 1: stage errors, reported in the JSON; still comparable
        sys.exit(f"bench: {' '.join(cmd)} failed: {p.stderr.strip().splitlines()[-1:]}")
    return wall


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--flights", type=int, default=200)
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        one, many = os.path.join(d, "w1.json"), os.path.join(d, f"w{a.workers}.json")
        w1 = run(a.flights, a.duration, a.seed, 1, one)
        wn = run(a.flights, a.duration, a.seed, a.workers, many)
        same = open(one, "rb").read() == open(many, "rb").read()
    print(f"evaluate --suite attacks, {a.flights} flights of {a.duration:g} s (each flown twice), seed {a.seed}, "
          f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}")
    print(f"  --workers 1: {w1:.1f} s")
    print(f"  --workers {a.workers}: {wn:.1f} s  speed-up {w1 / wn:.2f}x")
    print(f"  JSON identical: {same}")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
