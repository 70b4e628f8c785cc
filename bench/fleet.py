"""Fleet replay speed: many logs through ``mavguard replay DIR --out FOLDER --workers N``.

    python bench/fleet.py                    # 200 one-minute flights, --workers 1 against --workers 2
    python bench/fleet.py --logs 50 --minutes 0.5 --workers 1 2

The flights are ``mavguard.replay.fleet.synthetic_fleet`` (seeded: the four paper
scenarios, guard compensating or not, each with a telemetry gap, some with a reboot,
MAVLink 1 frames or a second vehicle), written once into the system's temporary folder
and reused.  Each worker count runs the whole command in a fresh interpreter (its
imports and, above one worker, the dask LocalCluster's start included), best of
``--repeat`` (the counts taken in turn, so that the machine's other load falls on
each alike); printed: the wall seconds of each, the logs per second, and the speed-up
against the first count, beside what two processes can get from the machine at that
moment (a pure-Python loop run twice at once against once: 2.00x on two idle cores,
less while other work shares them).  Then the results: every log's report from each run against
``mavguard replay FILE --json`` one log at a time (without the wall-clock fields,
``untimed``), and the summaries of the runs against each other.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _machine() -> str:
    """bench/replay.py's machine line, with the CPUs this process may use."""
    from mavguard.fleet import usable_cpus
    from replay import _machine as machine  # bench/replay.py, beside this script

    return f"{machine()}, {usable_cpus()} usable"


def _command(folder: Path, out: Path, workers: int) -> float:
    """Wall seconds of ``mavguard replay FOLDER --out OUT --workers N`` in a fresh interpreter."""
    shutil.rmtree(out, ignore_errors=True)
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "mavguard", "replay", str(folder), "--out", str(out),
                        "--workers", str(workers), "--no-progress"], capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"--workers {workers} exited {r.returncode}: {r.stderr[-800:]}")
    return wall


_SPIN = "import time\nt = time.perf_counter()\nx = 0\nfor i in range(20_000_000): x += i\nprint(time.perf_counter() - t)"


def _ceiling() -> float:
    """What two processes get from this machine now: the wall of one pure-Python loop
    over the wall of two running at once (2.0 on two idle cores; less while other work
    shares them)."""
    def run(k: int) -> float:
        t0 = time.perf_counter()
        procs = [subprocess.Popen([sys.executable, "-c", _SPIN], stdout=subprocess.DEVNULL) for _ in range(k)]
        for p in procs:
            p.wait()
        return time.perf_counter() - t0
    one = run(1)
    return 2.0 * one / run(2)


def _one_by_one(paths: list, out: Path) -> None:
    """``mavguard replay FILE --json OUT/NAME.json`` for each log, in this interpreter."""
    from mavguard.cli import main

    out.mkdir(parents=True, exist_ok=True)
    for p in paths:
        with contextlib.redirect_stdout(io.StringIO()):
            rc = main(["replay", p, "--json", str(out / (Path(p).name + ".json")), "--no-progress"])
        if rc != 0:
            raise SystemExit(f"mavguard replay {p} exited {rc}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--logs", type=int, default=200, help="how many flights (default 200)")
    ap.add_argument("--minutes", type=float, default=1.0, help="each flight's length (default 1)")
    ap.add_argument("--seed", type=int, default=0, help="the flights' seed (default 0)")
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="worker counts (default 1 2)")
    ap.add_argument("--repeat", type=int, default=3, help="runs of each count, the best is quoted (default 3)")
    args = ap.parse_args(argv)
    if args.logs < 1 or args.minutes <= 0 or args.repeat < 1 or min(args.workers) < 1:
        ap.error("--logs, --minutes, --repeat and --workers must be positive")

    import mavguard  # noqa: F401  (one BLAS thread, before numpy loads)
    from mavguard.fleet import Progress, usable_cpus
    from mavguard.replay.fleet import synthetic_fleet, untimed

    folder = Path(tempfile.gettempdir()) / f"mavguard-bench-fleet-s{args.seed}-{args.minutes:g}min"
    t0 = time.perf_counter()
    paths = synthetic_fleet(folder, args.logs, seed=args.seed, duration=60.0 * args.minutes,
                            workers=usable_cpus(), reuse=True, progress=Progress("writing flights", "logs"))
    # the folder may hold more flights of an earlier, longer run: replay exactly these
    run_dir = folder / f"first-{args.logs}"
    run_dir.mkdir(exist_ok=True)
    for p in paths:
        link = run_dir / Path(p).name
        if not link.exists():
            os.symlink(p, link)
    paths = [str(run_dir / Path(p).name) for p in paths]
    size = sum(Path(p).stat().st_size for p in paths)
    print(f"{time.strftime('%Y-%m-%d %H:%M')}  {_machine()}")
    print(f"{len(paths)} flights of {args.minutes:g} min in {folder} ({size / 1e6:.0f} MB; "
          f"ready in {time.perf_counter() - t0:.1f} s)")

    work = Path(tempfile.mkdtemp(prefix="mavguard-bench-fleet-out-"))
    try:
        # the counts interleaved, so that each sees the machine's other load alike
        runs: dict = {w: [] for w in args.workers}
        ceilings = []
        for _ in range(args.repeat):
            ceilings.append(_ceiling())
            for w in args.workers:
                runs[w].append(_command(run_dir, work / f"w{w}", w))
        walls = {w: min(r) for w, r in runs.items()}
        print("  two processes get from this machine (pure-Python loop, 2 at once against 1): "
              + ", ".join(f"{c:.2f}x" for c in ceilings) + " (2.00x on two idle cores)")
        base = args.workers[0]
        for w in args.workers:
            print(f"  --workers {w}: {walls[w]:6.2f} s wall, {len(paths) / walls[w]:5.1f} logs/s, "
                  f"{walls[base] / walls[w]:.2f}x --workers {base}   (runs: "
                  + ", ".join(f"{x:.2f}" for x in runs[w]) + ")")

        _one_by_one(paths, work / "single")
        same = True
        for w in args.workers:
            differ = [p for p in paths if untimed(json.loads((work / f"w{w}" / (Path(p).name + ".json")).read_text()))
                      != untimed(json.loads((work / "single" / (Path(p).name + ".json")).read_text()))]
            summary = (work / f"w{w}" / "summary.json").read_text()
            same_summary = summary == (work / f"w{base}" / "summary.json").read_text()
            print(f"  --workers {w}: {len(paths) - len(differ)}/{len(paths)} reports as one by one"
                  + (f" (differ: {', '.join(differ[:5])})" if differ else "")
                  + f"; summary.json {'identical to' if same_summary else 'DIFFERS from'} --workers {base}'s")
            same &= not differ and same_summary
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
