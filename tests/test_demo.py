"""``mavguard demo``: the README's main command, end to end, and Ctrl-C."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sitl_mock.testing import wait_until

pytestmark = pytest.mark.slow

MAIN = [sys.executable, "-c", "import sys; from mavguard.cli import main; sys.exit(main(sys.argv[1:]))"]


def _children(pid: int) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                out.append(int(d.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def test_demo_runs_and_writes_its_folder(tmp_path):
    t0 = time.monotonic()
    r = subprocess.run(MAIN + ["demo"], cwd=tmp_path, capture_output=True, text=True, timeout=180)
    wall = time.monotonic() - t0
    print("\n" + r.stdout)
    assert r.returncode == 0, r.stderr[-3000:]
    out = tmp_path / "demo-out"
    assert f"output folder: {out.resolve()}/" in r.stdout
    for name in ("monitor.mcap", "monitor.tlog", "compensate.mcap", "compensate.tlog", "position.png",
                 "error.png", "flag.png", "estimate.png", "correction.png", "summary.json"):
        assert (out / name).stat().st_size > 0, name
    summary = json.loads((out / "summary.json").read_text())
    mon, comp = summary["runs"]["monitor"], summary["runs"]["compensate"]
    assert mon["sequence"] == comp["sequence"] == [0, 1, 3]
    assert mon["metrics"]["mae_p"] >= 1.0 and comp["metrics"]["phases"][0]["mae_p"] <= 0.05
    assert "flag timeline" in r.stdout and "Y_p [m]" in r.stdout
    assert wall < 90.0, f"the demo took {wall:.1f} s"
    print(f"demo wall time {wall:.1f} s (its own count: {summary['wall_s']:.1f} s)")


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_ctrl_c_stops_every_process_it_started(tmp_path, sig):
    p = subprocess.Popen(MAIN + ["demo", "--out", str(tmp_path / "o"), "--no-plots"], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        kids = []
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            line = p.stdout.readline()
            if "started (" in line:
                break

        def started():  # it said "flying": the guard, the attacker and the vehicle run
            found = _children(p.pid)
            return found if len(found) >= 3 else None

        kids = wait_until(started, 30, what="the demo's guard, attacker and vehicle")
        os.kill(p.pid, sig)
        out, err = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 130, err[-2000:]
    assert "interrupted" in out
    # stopped before the demo exited; the poll only leaves the kernel time to reap them
    wait_until(lambda: not [k for k in kids if _alive(k)], 5, what=f"the demo's processes {kids} to end")
