"""mavguard replay on recorded flights: clean, messy and broken files."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mavguard.cli import main
from mavguard.replay.synth import SynthOptions, write_flight_tlog

DUR = 12.0  # vehicle seconds: attack at 5 s, long enough to detect and compensate


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    d = tmp_path_factory.mktemp("logs")
    out = {}
    out["clean"] = d / "clean.tlog"
    out["live"] = write_flight_tlog(str(out["clean"]), SynthOptions("paper-bias", duration=DUR))
    out["messy"] = d / "messy.tlog"
    write_flight_tlog(str(out["messy"]), SynthOptions("paper-bias", duration=DUR, reboot_at=8.0, gap=(3.0, 3.6),
                                                     mavlink1_every=7, second_vehicle=True))
    out["global"] = d / "global.tlog"
    write_flight_tlog(str(out["global"]), SynthOptions("paper-bias", duration=4.0, global_setpoints_only=True))
    return out


def _run(argv, capsys):
    rc = main(argv)
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


@pytest.mark.slow  # a long in-process flight: the full suite runs it, the quick loop stays under a minute
def test_clean_log_reports_the_attack_and_its_compensation(logs, tmp_path, capsys):
    js = tmp_path / "r.json"
    rc, out, err = _run(["replay", str(logs["clean"]), "--json", str(js), "--plots", str(tmp_path / "p")], capsys)
    assert rc == 0, err
    doc = json.loads(js.read_text())
    v = doc["vehicles"]["1"]
    seq = [t["flag"] for t in v["transitions"]]
    assert seq[:2] == [0, 1] and v["onsets"] and 5.0 <= v["onsets"][0] <= 5.5
    assert any(t["compensated"] for t in v["transitions"])
    assert doc["mode"] == "compensate" and doc["frames"]["rewritten"] > 0
    assert "reference: the GCS's setpoints" in out and "Y_p" in out
    pngs = sorted(Path(tmp_path / "p").glob("*.png"))
    assert len(pngs) == 7 and all(p.stat().st_size > 10_000 for p in pngs)


def test_messy_log_is_analysed_and_explained(logs, capsys):
    rc, out, err = _run(["replay", str(logs["messy"])], capsys)
    assert rc == 0, err
    assert "MAVLink 1" in out and "MAVLink 2" in out
    assert "1 reboot" in out
    assert "> 0.5 s between analysed samples" in out
    assert "Vehicle 2" in out  # the second system is reported
    assert "Traceback" not in err


def test_a_mission_without_local_setpoints_says_what_it_could_not_do(logs, capsys):
    rc, out, err = _run(["replay", str(logs["global"])], capsys)
    assert rc == 0, err
    assert "reference: none" in out and "Not analysed" in out


def test_a_truncated_file_gives_one_error_line_with_the_offset(logs, tmp_path, capsys):
    data = logs["clean"].read_bytes()
    cut = tmp_path / "cut.tlog"
    cut.write_bytes(data[: len(data) // 2 + 5])
    rc, out, err = _run(["replay", str(cut)], capsys)
    assert rc == 1
    lines = [l for l in err.splitlines() if l]
    assert len(lines) == 1 and "byte offset" in lines[0] and "Traceback" not in err
    assert "Vehicle 1" in out  # the frames before the cut were analysed


def test_random_bytes_give_one_error_line(tmp_path, capsys):
    junk = tmp_path / "junk.tlog"
    junk.write_bytes(np.random.default_rng(1).integers(0, 256, 50_000, dtype=np.uint8).tobytes())
    rc, out, err = _run(["replay", str(junk)], capsys)
    assert rc == 1
    lines = [l for l in err.splitlines() if l]
    assert len(lines) == 1 and "byte offset 0" in lines[0]


@pytest.mark.parametrize("argv,msg", [(["replay", "missing.tlog"], "no such file"),
                                      (["replay", "--truth", "nope.jsonl", "X"], "cannot read nope.jsonl")])
def test_user_mistakes(argv, msg, tmp_path, capsys, logs):
    if argv[-1] == "X":
        argv = argv[:-1] + [str(logs["clean"])]
    rc, out, err = _run(argv, capsys)
    assert rc == 2 and "Traceback" not in err and err.count("\n") == 1
    assert msg in err


@pytest.mark.slow  # a subprocess whose stderr is a real pipe
def test_no_progress_bar_on_a_pipe(logs):
    r = subprocess.run([sys.executable, "-m", "mavguard.cli", "replay", str(logs["clean"])],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "\r" not in r.stderr and "replay [" not in r.stderr
