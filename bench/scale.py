"""Many vehicles behind one guard: every sample estimated, nothing dropped, the guard's CPU.

    python bench/scale.py                        # ten vehicles, 20 s of flight at real time
    python bench/scale.py --vehicles 4 --seconds 10 --mode compensate

    GCS (one socket, FleetGcs) --> mavguard proxy --> mux --+--> vehicle 1
                                                            +--> vehicle 2 ... N

The same stack as ``tests/proxy/test_two_vehicles.py`` with N mock PX4 vehicles (the
paper's rigid body, sysids 1..N, 50 Hz telemetry, each on the paper's circle shifted 2 m
north of the one before, no attacker) behind one guard endpoint: the multiplexer
(``mavguard.testing_fleet``) hands each frame from the guard to the vehicle of its
target_system, as a radio or a router in front of a fleet does.  Printed:

* the guard process's CPU over the flight (user + system time from /proc over the wall
  time between the first and the last vehicle's offboard flight), as a share of one core;
* per vehicle: the telemetry samples the guard took (LOCAL_POSITION_NED), the estimator's
  steps, the samples it did not estimate while it ran (``samples - steps`` counted from
  the first step), the estimator's own cost per step as the guard measured it (mean, p99),
  flags raised (every one is a false alarm: nothing attacks);
* the guard's own counters: entries dropped from its queue, fail-open events, stage
  errors, its forwarding loop's longest gap;
* the mux's counters (frames it could not route) and the telemetry samples the GCS got.

The figures depend on the machine (run it on a quiet one: every process here shares its
cores); nothing is asserted.  The tests fly a short version (``tests/proxy/test_scale.py``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from mavguard.testing_fleet import scale_flight  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--vehicles", type=int, default=10, help="mock vehicles behind the guard (default 10)")
    ap.add_argument("--seconds", type=float, default=20.0, help="vehicle seconds of offboard flight (default 20)")
    ap.add_argument("--mode", choices=("monitor", "compensate"), default="monitor",
                    help="the guard's mode (default monitor: detection on)")
    ap.add_argument("--json", help="write the figures here")
    args = ap.parse_args(argv)
    if not 1 <= args.vehicles <= 30 or args.seconds < 2:
        ap.error("--vehicles must be 1..30 and --seconds at least 2")
    print(f"{time.strftime('%Y-%m-%d %H:%M')}  {os.cpu_count()} CPUs, Python {sys.version.split()[0]}, "
          f"load {os.getloadavg()[0]:.2f}")
    res = scale_flight(args.vehicles, args.seconds, mode=args.mode, progress=print)
    g = res["guard"]
    print(f"\n{args.vehicles} vehicles, {args.seconds:g} s, {args.mode}: guard CPU "
          f"{100 * g['cpu_share']:.1f} % of one core over {g['wall_s']:.1f} s wall "
          f"({g['cpu_s']:.2f} s CPU); stage errors {g['stage_errors']}, entries dropped {g['entries_dropped']}, "
          f"fail-open events {g['fail_open_events']}, longest loop gap {g['longest_loop_gap_ms']} ms")
    print(f"{'sysid':>5} {'samples':>8} {'steps':>7} {'missed':>7} {'rate Hz':>8} {'cost us':>8} "
          f"{'p99 us':>7} {'flags':>6} {'gcs got':>8}")
    for s, v in sorted(res["vehicles"].items()):
        print(f"{s:>5} {v['samples']:>8} {v['steps']:>7} {v['missed']:>7} {v['rate_hz']:>8.2f} "
              f"{v['cost_mean_us']:>8.1f} {v['cost_p99_us']:>7.1f} {v['flags']:>6} {v['gcs_samples']:>8}")
    c = res["mux"]
    print(f"mux: {c.get('frames_routed')} frames routed, {c.get('frames_broadcast')} broadcast, "
          f"{c.get('frames_unknown_target')} to no vehicle, {c.get('send_errors')} send errors")
    print(f"estimator cost per sample over all vehicles: mean {res['cost_mean_us']:.1f} us, "
          f"worst p99 {res['cost_p99_us']:.1f} us")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
