"""Recording throughput, measured and printed (never asserted: wall-clock limits are flaky).

Run ``python -m tests.recording.test_perf`` (from the repository root) or
``pytest tests/recording/test_perf.py -s`` to see the figures.  Targets for the
proxy's sake: >= 50k frames/s for tlog, >= 20k frames/s for MCAP raw frames.
The test asserts only that what it timed was written and reads back.
"""

from __future__ import annotations

import random
import tempfile
import time
from pathlib import Path

import numpy as np

from mavguard.protocol import split
from mavguard.recording import McapRecorder, TlogWriter, iter_mcap_frames, iter_tlog

from .test_rec_support import traffic

T0_US = 1_700_000_000_000_000


def _frames(n_distinct: int = 2000) -> list[bytes]:
    return [raw for _, _, raw in traffic(random.Random(1), n_distinct, unknown=False)]


def measure(directory: Path, n: int = 100_000) -> dict[str, float]:
    frames = _frames()
    parsed = [split(raw)[0] for raw in frames]
    k = len(frames)
    rates = {}

    def timed(name, fn):
        t = time.perf_counter()
        fn()
        rates[name] = n / (time.perf_counter() - t)

    def tlog(source):
        def run():
            with TlogWriter(directory / "p.tlog") as w:
                for i in range(n):
                    w.write(source[i % k], T0_US + i)
        return run

    timed("tlog write, bytes (validated)", tlog(frames))
    timed("tlog write, protocol.Frame", tlog(parsed))
    assert sum(1 for _ in iter_tlog(directory / "p.tlog")) == n
    timed("tlog read", lambda: sum(1 for _ in iter_tlog(directory / "p.tlog")))

    for compression in ("zstd", "lz4"):
        def mcap(compression=compression):
            with McapRecorder(directory / "p.mcap", compression=compression) as rec:
                t0 = T0_US * 1000
                for i in range(n):
                    rec.frame("vehicle_to_gcs", parsed[i % k], t0 + i)
        timed(f"mcap write raw frames, {compression}", mcap)
    assert sum(1 for _ in iter_mcap_frames(directory / "p.mcap")) == n
    timed("mcap read raw frames", lambda: sum(1 for _ in iter_mcap_frames(directory / "p.mcap")))

    p = np.array([0.1, 0.2, -1.0])

    def records():
        with McapRecorder(directory / "r.mcap") as rec:
            t0 = T0_US * 1000
            for i in range(n):
                rec.record("/guard/state", {"p": p, "v": p, "attitude": None, "telemetry_rate_hz": 50.0},
                           t0 + i, vehicle_time_s=i * 0.02)
    timed("mcap write /guard/state JSON records", records)
    return rates


def report(rates: dict[str, float]) -> str:
    width = max(map(len, rates))
    return "\n".join(f"{name:<{width}}  {rate / 1000:8.0f} k/s" for name, rate in rates.items())


def test_throughput_is_printed(tmp_path):
    rates = measure(tmp_path, n=50_000)
    print("\n" + report(rates))
    assert all(rate > 0 for rate in rates.values())


if __name__ == "__main__":
    with tempfile.TemporaryDirectory() as d:
        print(report(measure(Path(d), n=200_000)))
