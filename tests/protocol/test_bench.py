"""A tiny in-process run of bench/protocol.py: it still runs against the current API,
and its own checks hold (both rewrites set the acceleration, every frame written reads
back).  The figures are not asserted: ``python bench/protocol.py`` prints them."""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

BENCH = Path(__file__).resolve().parents[2] / "bench" / "protocol.py"


def test_bench_reports_every_figure(tmp_path, capsys):
    spec = importlib.util.spec_from_file_location("bench_protocol", BENCH)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    assert bench.main(["--quick", "--dir", str(tmp_path), "--json", str(tmp_path / "b.json")]) == 0
    res = json.loads((tmp_path / "b.json").read_text())
    assert len(res["protocol"]) == 5 and len(res["recording"]) == 7
    figures = [r[k] for r in res["protocol"] for k in ("mavguard_us", "pymavlink_us")]
    figures += [r["frames_per_s"] for r in res["recording"]] + [res["linear_split"]["ratio_per_byte"]]
    assert len(res["signing"]["rows"]) == 4  # the gate's verification and signing against pymavlink's
    figures += [r[k] for r in res["signing"]["rows"] for k in ("mavguard_us", "pymavlink_us")]
    assert all(math.isfinite(x) and x > 0 for x in figures)
    out = capsys.readouterr().out
    assert all(r["what"] in out for r in res["protocol"] + res["recording"]) and "linear time" in out
