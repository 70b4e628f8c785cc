"""The mavguard command line: sim's JSON document, design, identify, and user mistakes."""

import json
import subprocess
import sys

import numpy as np
import pytest

from mavguard.cli import main
from mavguard.estimation.gains import load_gains
from sitl_mock.scenario import find_scenario


def test_sim_json_document(tmp_path, capsys):
    """The document of a short paper-bias run (the attack, not the AUD from 15 s: the
    paper's figures are tests/test_sim.py's), its three arms in this process."""
    out = tmp_path / "r.json"
    scenario = tmp_path / "paper-bias.toml"
    text = find_scenario("paper-bias").read_text()
    assert "duration = 30.0" in text
    scenario.write_text(text.replace("duration = 30.0", "duration = 10.0"))
    # --jobs 1: a pool would start processes (tests/conftest.py)
    assert main(["sim", "--scenario", str(scenario), "--plant", "point-mass", "--jobs", "1", "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert {"flags", "metrics", "detection", "scenario"} <= set(doc)
    assert set(doc["metrics"]) == {"none", "compensation", "ismsc"}
    for m in doc["metrics"].values():
        assert {"mae_p", "std_p", "mae_att", "std_att"} <= set(m)
    for f in doc["flags"]:
        assert set(f) >= {"t", "flag", "compensated"} and f["flag"] in (0, 1, 2, 3)
    assert doc["detection"]["onset"] == 5.0
    assert 5.0 <= doc["detection"]["first_attack_flag"] <= 5.5
    assert doc["scenario"]["name"] == "paper-bias"
    text = capsys.readouterr().out
    assert "flag timeline" in text and "ismsc" in text


@pytest.mark.parametrize("argv,msg", [
    (["sim", "--scenario", "no-such-scenario"], "no scenario named"),
    (["sim", "--scenario", "paper-bias", "--gains", "missing.json"], "does not exist"),
    (["sim", "--scenario", "paper-bias", "--config", "missing.toml"], "does not exist"),
    (["sim"], "give --scenario"),
])
def test_user_mistakes_are_one_line_and_exit_2(argv, msg, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert msg in err and "Traceback" not in err and err.count("\n") == 1


def test_bad_config_keys_and_files_are_named(tmp_path, capsys):
    bad = tmp_path / "g.toml"
    bad.write_text("[vehicle]\nkp = [6, 6]\n")
    assert main(["sim", "--scenario", "paper-bias", "--config", str(bad)]) == 2
    assert "vehicle.kp must be 3 finite numbers" in capsys.readouterr().err
    bad.write_text("[vehicel]\n")
    assert main(["sim", "--scenario", "paper-bias", "--config", str(bad)]) == 2
    assert "unknown section(s): vehicel" in capsys.readouterr().err
    sc = tmp_path / "s.toml"
    sc.write_text("duration = -1\n")
    assert main(["sim", "--scenario", str(sc)]) == 2
    assert "duration must be positive" in capsys.readouterr().err


@pytest.mark.slow  # a subprocess, as a user runs it
def test_design_writes_gains_that_reload(tmp_path):
    out = tmp_path / "g.json"
    r = subprocess.run([sys.executable, "-m", "mavguard.cli", "design", "--out", str(out)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "paper's certificate (Eq. C.6) for these gains: found" in r.stdout
    g = load_gains(out)
    meta = g["meta"]
    assert meta["interval"]["metzler"] is True
    assert max(e[0] for e in meta["rao"]["eig_error_dynamics"]) < 0
    assert meta["solver_times_s"]["total"] < 10.0
    np.testing.assert_allclose(g["uio"]["R"] + g["uio"]["H"], np.eye(6), atol=1e-12)


def test_identify_recovers_the_rigid_body_lag(capsys):
    assert main(["identify", "--plant", "rigid-body"]) == 0
    out = capsys.readouterr().out
    assert "x: wn = 15.17 rad/s" in out and "z: no lag" in out
