"""A tiny run of bench/latency.py: it works, and the compensate path really compensates.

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
        assert lat["n"] > 50 and lat["lost"] == 0 and lat["median_us"] > 0
        assert thr["frames"] > 0
    assert res["compensate"]["guard"]["setpoints_rewritten"] > 0  # the attack path was measured
    assert res["compensate"]["latency_ratio"] is not None and res["compensate"]["throughput_ratio"] > 0
    assert "ratio compensate / asyncio" in r.stdout
