"""Fuzz into both sides of the guard while the paper's circle is flown through it.

    python bench/fuzz.py                     # 10^6 datagrams a side (~4-6 min on 2 vCPUs)
    python bench/fuzz.py -n 20000 --json out.json

The real stack on loopback (scripted GCS -> relay -> guard -> relay -> mock PX4 vehicle,
``mavguard.testing_faults.fuzz_flight``); each relay sends the fuzz from the guard's
trusted peer on its side, paced on the sockets' receive queues so that the kernel drops
nothing.  Prints the figures (fuzz rate per side, the GCS's lowest telemetry rate in any
1 s during the fuzz, the trusted frames forwarded and missing, crashes, kernel drops,
the recordings read back) and checks them as ``tests/proxy/test_fuzz_flight.py`` does;
exit status 1 if a check fails.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from mavguard.testing_faults import check_fuzz, fuzz_flight  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("-n", type=int, default=1_000_000, help="datagrams into each side (default 10^6)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--mode", choices=("monitor", "compensate"), default="compensate")
    p.add_argument("--no-record", action="store_true", help="the guard writes no MCAP / tlog")
    p.add_argument("--readback", action="store_true",
                   help="read the recordings back after the run (mcap, mavguard's and pymavlink's readers: "
                        "~1.5 min per 10^5 datagrams a side)")
    p.add_argument("--max-seconds", type=float, default=1800.0, help="bound of the fuzz run [wall s]")
    p.add_argument("--json", metavar="OUT", help="write the figures there")
    p.add_argument("--keep", metavar="DIR", help="keep the run's files (recordings, logs) in DIR")
    a = p.parse_args(argv)
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="mavguard-fuzz-") as tmp:
        work = Path(a.keep) if a.keep else Path(tmp)
        res = fuzz_flight(work, a.n, a.seed, mode=a.mode, record=not a.no_record,
                          max_seconds=a.max_seconds, readback=a.readback, log=lambda s: print(s, flush=True))
    res = {k: v for k, v in res.items() if not k.startswith("_")}
    wall = time.monotonic() - t0
    fz = res["fuzz"]
    print(f"\n{a.n} datagrams into each side in {res['fuzz_wall_s']} s of flight ({wall:.0f} s in all)")
    for side in ("gcs", "vehicle"):
        f = fz.get(side, {})
        print(f"  {side:8s} side: {f.get('sent')} sent at {f.get('per_second')} datagrams/s, "
              f"{f.get('waits')} pacing waits, largest receive queue {f.get('max_rx_queue')} B; kinds {f.get('kinds')}")
    print(f"  GCS telemetry: lowest {res['telemetry_hz_min']} Hz in any 1 s of the fuzz "
          f"({res['telemetry_samples_during']} LOCAL_POSITION_NED samples)")
    print(f"  trusted frames: {res['trusted_frames']} (during the fuzz {res['trusted_frames_during_fuzz']}), "
          f"missing {res['missing']}")
    print(f"  guard: alive {res['guard_alive_at_end']}, exit {res['guard_returncode']}, traceback "
          f"{res['guard_traceback']}, stage errors {res['stage_errors']}, flags {res['flags']}")
    print(f"  guard frames: {res['guard_frames']}; link drops {res['link_dropped']}")
    print(f"  kernel drops per socket: {res['kernel_drops']}; recordings {res.get('recording_sizes')} "
          f"read back {res.get('recordings', 'not asked (--readback)')}")
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1, default=str))
    try:
        check_fuzz(res)
    except AssertionError as exc:
        print(f"FAILED: {exc!r}")
        return 1
    print("all checks passed")
    return 0


if __name__ == "__main__":
    sys.exit(main())
