"""Many logs at once: ``mavguard replay DIR --out FOLDER [--workers N | --scheduler ADDRESS]``
and the engine under it, ``mavguard.fleet.run_many``.

The logs are the first six flights of ``synthetic_fleet`` (seed 0: the bench's, at
12 s instead of 60 so the quick loop stays quick), a corrupt one and an empty one.  Every
run must give, log by log, the report ``mavguard replay FILE --json`` gives (without its
wall-clock fields), and the same summary whatever the number of workers.  The runs on
worker processes and on a dask cluster are marked slow.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import shutil
from pathlib import Path

import pytest

from mavguard import fleet
from mavguard.cli import main
from mavguard.fleet import Outcome, Progress, run_many
from mavguard.replay.fleet import CSV_COLUMNS, expand, fleet_specs, synthetic_fleet, untimed

N = 6
DUR = 12.0  # vehicle seconds: the attacks start at 5 s


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    d = tmp_path_factory.mktemp("fleet")
    paths = synthetic_fleet(d, N, seed=0, duration=DUR)
    good = Path(paths[0]).read_bytes()
    (d / "corrupt.tlog").write_bytes(b"\x00not a tlog record\xff" * 7 + good[:40])  # junk, a torn record
    (d / "empty.tlog").write_bytes(b"")
    (d / "notes.txt").write_text("not a log: a folder's .txt files are not replayed\n")
    return d, paths


@pytest.fixture(scope="module")
def single(logs, tmp_path_factory):
    """``mavguard replay FILE --json`` one log at a time: name -> document (without wall-clock fields)."""
    d, paths = logs
    out = tmp_path_factory.mktemp("single")
    docs = {}
    for p in paths:
        js = out / (Path(p).name + ".json")
        assert main(["replay", p, "--json", str(js), "--no-progress"]) == 0
        docs[Path(p).name] = untimed(json.loads(js.read_text()))
    return docs


def _fleet(argv, capsys):
    rc = main(["replay", *argv])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def _check_run(out: Path, logs, single) -> dict:
    """The run's reports as one by one, the corrupt and empty logs reported; its summary."""
    d, paths = logs
    summary = json.loads((out / "summary.json").read_text())
    files = [e["file"] for e in summary["files"]]
    assert files == sorted(str(d / n) for n in [*(Path(p).name for p in paths), "corrupt.tlog", "empty.tlog"])
    by = {Path(e["file"]).name: e for e in summary["files"]}
    for name, doc in single.items():
        assert untimed(json.loads((out / (name + ".json")).read_text())) == doc, name
        e = by[name]
        assert e["error"] is None and e["format"] == "tlog" and e["duration_s"] == pytest.approx(DUR, abs=0.1)
        v = doc["vehicles"]["1"]
        ve = e["vehicles"][0]
        assert ve["sysid"] == 1 and ve["analysed"] == v["counters"]["estimated"] > 0
        assert ve["reference"] == "setpoints" and ve["upsilon_p"] == v["metrics"]["whole"]["mae_p"]
        assert ve["flags"] == list(dict.fromkeys(t["flag"] for t in v["transitions"]))
        assert ve["first_attack_s"] == (v["onsets"][0] if v["onsets"] else None)
    # the corrupt log: its report (what the single command writes too) and its error line
    assert by["corrupt.tlog"]["error"].startswith("stopped at byte offset ") and (out / "corrupt.tlog.json").exists()
    assert by["empty.tlog"]["error"] == "the file is empty" and not (out / "empty.tlog.json").exists()
    assert summary["logs"] == N + 2 and summary["failed"] == 2
    rows = list(csv.DictReader(io.StringIO((out / "summary.csv").read_text())))
    assert tuple(rows[0]) == CSV_COLUMNS
    assert [r["file"] for r in rows] == [f for f in files for _ in (by[Path(f).name]["vehicles"] or [None])]
    return summary


# --- the engine -----------------------------------------------------------------------------

def _maybe_fail(x):
    if x % 3 == 1:
        raise ValueError(f"item {x}\nsecond line")
    return x * x


def test_run_many_in_process_keeps_order_and_captures_each_failure():
    seen = []
    out = run_many(_maybe_fail, range(7), workers=1, progress=lambda d, n: seen.append((d, n)))
    assert [o.index for o in out] == list(range(7))
    assert [o.value for o in out if o.ok] == [0, 4, 9, 25, 36]
    bad = [o for o in out if not o.ok]
    assert [o.index for o in bad] == [1, 4]
    assert bad[0].error == "ValueError: item 1 second line" and "Traceback" in bad[0].traceback
    assert seen == [(k, 7) for k in range(8)]
    assert run_many(_maybe_fail, [], workers=4) == []


def test_progress_shows_count_rate_and_eta():
    s = io.StringIO()
    p = Progress("replay", "logs", every=0.0, stream=s)
    for k in range(4):
        p(k, 3)
    lines = s.getvalue().splitlines()
    assert lines[0].startswith("replay: 0/3 logs, ") and "ETA" in lines[1] and "logs/s" in lines[1]
    assert lines[-1].startswith("replay: 3/3 logs") and "ETA" not in lines[-1]
    quiet = io.StringIO()
    Progress("x", enabled=False, stream=quiet)(1, 2)
    assert quiet.getvalue() == ""


def test_more_than_one_worker_without_dask_says_what_to_install(monkeypatch, logs, tmp_path, capsys):
    monkeypatch.setattr(fleet, "have_dask", lambda: False)
    with pytest.raises(fleet.FleetError, match=r"pip install 'mavguard\[fleet\]'"):
        run_many(_maybe_fail, range(3), workers=2)
    monkeypatch.setattr("mavguard.replay.fleet.have_dask", lambda: False)
    d, _ = logs
    for extra in (["--workers", "2"], ["--scheduler", "tcp://127.0.0.1:8786"]):
        rc, out, err = _fleet([str(d), "--out", str(tmp_path / "o"), *extra], capsys)
        lines = err.splitlines()
        assert rc == 2 and len(lines) == 1 and "pip install 'mavguard[fleet]'" in lines[0], err
        assert "Traceback" not in err and not (tmp_path / "o").exists()


# --- the command --------------------------------------------------------------------------

def test_fleet_specs_are_seeded_and_do_not_depend_on_the_count():
    assert fleet_specs(3, seed=4) == fleet_specs(9, seed=4)[:3]
    assert fleet_specs(3, seed=4) != fleet_specs(3, seed=5)
    assert len({json.dumps(s, sort_keys=True) for s in fleet_specs(50)}) == 50


def test_inputs_folders_globs_files(logs, tmp_path):
    d, paths = logs
    names = sorted([*(Path(p).name for p in paths), "corrupt.tlog", "empty.tlog"])
    assert expand([str(d)]) == [str(d / n) for n in names]  # notes.txt left out
    assert expand([str(d / "flight-000[12].tlog"), paths[0], str(d)])[:3] == [paths[1], paths[2], paths[0]]
    assert len(expand([str(d), str(d / "*.tlog")])) == len(names)  # each log once
    other = tmp_path / "other"
    other.mkdir()
    shutil.copy(paths[0], other / Path(paths[0]).name)
    from mavguard.options import UserError

    with pytest.raises(UserError, match="two logs are named flight-0000.tlog"):
        expand([str(d), str(other)])
    with pytest.raises(UserError, match="no such file or folder"):
        expand([str(tmp_path / "missing.tlog")])
    with pytest.raises(UserError, match="no file matches"):
        expand([str(tmp_path / "*.mcap")])
    with pytest.raises(UserError, match="no .tlog or .mcap file"):
        expand([str(tmp_path)])


@pytest.mark.parametrize("argv, says", [
    (["{d}"], "give --out FOLDER"),
    (["{p}", "{p2}"], "give --out FOLDER"),
    (["{p}", "--workers", "2"], "give --out FOLDER"),
    (["{d}", "--out", "{o}", "--json", "x.json"], "--json takes one log"),
    (["{d}", "--out", "{o}", "--plots", "figs"], "--plots takes one log"),
    (["{d}", "--out", "{p}"], "not a folder"),
    (["{d}", "--out", "{o}", "--config", "{o}/missing.toml"], "missing.toml"),
    (["{o}/nothing-*.tlog", "--out", "{o}"], "no file matches"),
])
def test_mistakes_are_one_line(argv, says, logs, tmp_path, capsys):
    d, paths = logs
    fmt = {"d": str(d), "p": paths[0], "p2": paths[1], "o": str(tmp_path / "o")}
    rc, out, err = _fleet([a.format(**fmt) for a in argv], capsys)
    lines = err.splitlines()
    assert rc == 2 and len(lines) == 1 and says in lines[0] and "Traceback" not in err, err


def test_workers_must_be_a_positive_number(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["replay", "x.tlog", "--out", "o", "--workers", "0"])
    assert exc.value.code == 2 and "must be positive" in capsys.readouterr().err


def test_help_explains_the_fleet(capsys):
    with pytest.raises(SystemExit):
        main(["replay", "--help"])
    out = capsys.readouterr().out
    for word in ("--out FOLDER", "--workers N", "--scheduler ADDRESS", "summary.csv", "mavguard[fleet]"):
        assert word in out


def test_a_folder_in_this_process_gives_each_log_its_report_and_a_summary(logs, single, tmp_path, capsys):
    d, _ = logs
    out = tmp_path / "out"
    out.mkdir()
    (out / "empty.tlog.json").write_text("{}")  # a previous run's report of a log that now has none
    rc, so, err = _fleet([str(d), "--out", str(out)], capsys)
    assert rc == 1, err  # two logs failed
    assert "Traceback" not in err and f"replay: {N + 2}/{N + 2} logs" in err
    assert f"replayed {N + 2} logs in this process" in so and "6 without error, 2 with" in so
    assert "corrupt.tlog: stopped at byte offset " in so
    _check_run(out, logs, single)
    # the bench's flights differ from each other: the check above tells them apart
    assert len({json.dumps(doc["vehicles"], sort_keys=True) for doc in single.values()}) == N


# --- on worker processes and on a cluster (slow) --------------------------------------------

@pytest.mark.slow
def test_two_local_workers_give_the_same_results(logs, single, tmp_path, capsys):
    d, _ = logs
    rc, so, err = _fleet([str(d), "--out", str(tmp_path / "w1"), "--no-progress"], capsys)
    assert rc == 1, err
    rc, so, err = _fleet([str(d), "--out", str(tmp_path / "w2"), "--workers", "2", "--no-progress"], capsys)
    assert rc == 1 and "in 2 local worker processes" in so, err
    assert "Traceback" not in err
    s2 = _check_run(tmp_path / "w2", logs, single)
    assert (tmp_path / "w2" / "summary.json").read_text() == (tmp_path / "w1" / "summary.json").read_text()
    assert (tmp_path / "w2" / "summary.csv").read_text() == (tmp_path / "w1" / "summary.csv").read_text()
    assert s2["failed"] == 2


@pytest.fixture
def cluster():
    """A dask.distributed LocalCluster: its scheduler on 127.0.0.1, an ephemeral TCP port,
    two single-threaded worker processes; closed after the test, pass or fail."""
    distributed = pytest.importorskip("distributed")
    c = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                 scheduler_port=0, dashboard_address=None, silence_logs=logging.ERROR)
    try:
        yield c
    finally:
        c.close()


@pytest.mark.slow
def test_a_dask_cluster_over_tcp_gives_the_same_results(cluster, logs, single, tmp_path, capsys):
    addr = cluster.scheduler_address
    assert addr.startswith("tcp://127.0.0.1:") and not addr.endswith(":8786")
    d, _ = logs
    rc, so, err = _fleet([str(d), "--out", str(tmp_path / "c"), "--scheduler", addr, "--no-progress"], capsys)
    assert rc == 1 and f"on the dask cluster at {addr}" in so, err
    assert "Traceback" not in err
    _check_run(tmp_path / "c", logs, single)
    rc, so, err = _fleet([str(d), "--out", str(tmp_path / "w1"), "--no-progress"], capsys)
    assert (tmp_path / "c" / "summary.json").read_text() == (tmp_path / "w1" / "summary.json").read_text()
    # each worker: a process of its own, one thread, BLAS single-threaded
    info = [o.value for o in run_many(fleet.worker_info, range(8), scheduler=addr)]
    assert len({i["pid"] for i in info}) == 2
    for i in info:
        assert i["worker_threads"] == 1 and i["OPENBLAS_NUM_THREADS"] == "1"
        assert i["blas_threads"] and set(i["blas_threads"].values()) == {1}, i


@pytest.mark.slow
def test_local_workers_are_single_threaded_and_capped_at_the_cpus():
    info = [o.value for o in run_many(fleet.worker_info, range(6), workers=64)]
    assert all(isinstance(i, dict) for i in info)
    assert 1 <= len({i["pid"] for i in info}) <= fleet.usable_cpus()
    for i in info:
        assert i["worker_threads"] == 1 and set(i["blas_threads"].values()) == {1}, i


@pytest.mark.slow
def test_an_unreachable_scheduler_is_one_line(monkeypatch, logs, tmp_path, capsys):
    import socket

    monkeypatch.setattr(fleet, "CONNECT_TIMEOUT", 1.0)
    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    d, _ = logs
    rc, out, err = _fleet([str(d), "--out", str(tmp_path / "o"), "--scheduler", f"tcp://127.0.0.1:{port}"],
                          capsys)
    lines = [ln for ln in err.splitlines() if ln.startswith("mavguard:")]
    assert rc == 2 and len(lines) == 1 and "cannot reach the dask scheduler" in lines[0], err
    assert "Traceback" not in err
