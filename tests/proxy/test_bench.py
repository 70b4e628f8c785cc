"""A tiny run of bench/latency.py: it works, its report adds up, and the compensate path
really compensates.

The figures are not asserted (they depend on the machine); ``python bench/latency.py``
prints them.
"""

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

BENCH = Path(__file__).resolve().parents[2] / "bench" / "latency.py"


def test_bench_runs_and_reports_ratios(tmp_path):
    out = tmp_path / "bench.json"
    r = subprocess.run([sys.executable, str(BENCH), "--seconds", "0.5", "--warmup", "1.5",
                        "--throughput-frames", "500", "--paths", "direct,asyncio,compensate",
                        "--no-estimator", "--json", str(out)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-3000:]
    print("\n" + r.stdout)
    res = json.loads(out.read_text())
    for name in ("direct", "asyncio", "compensate"):
        lat, thr = res[name]["latency"], res[name]["throughput"]
        assert lat["n"] > 50 and lat["lost"] == 0 and 0 < lat["median_us"] <= lat["p99_us"]
        # every filler frame is accounted for: delivered, or counted lost after 50 ms
        assert thr["frames"] + thr["lost"] == 2 * 500 and thr["frames"] > 0
    comp, ref = res["compensate"], res["asyncio"]
    assert comp["guard"]["setpoints_rewritten"] > 0  # the attack path was measured
    assert comp["throughput_ratio"] == pytest.approx(comp["throughput"]["frames_per_s"]
                                                     / ref["throughput"]["frames_per_s"])
    assert comp["latency_ratio"] is not None and "ratio compensate / asyncio" in r.stdout
