"""mavguard evaluate --suite attacks / budget: the attack kinds, the counters, the baselines, the command.

In process (the lockstep loop opens no socket); the multi-process comparison is slow.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from mavguard.cli import main
from mavguard.evaluate import baselines
from mavguard.evaluate.attacks import (ATTACK_KINDS, LENGTH, NEEDS, ONSET_MANEUVERS, RANGES, AttackPlan, fly_pair,
                                       make_attack, plan)
from mavguard.evaluate.baselines.common import alarm_states, rising
from mavguard.evaluate.budget import _noise_config
from mavguard.evaluate.flights import Flight, Segment, flight
from mavguard.evaluate.suites import tuning_path
from sitl_mock.attack_kinds import InPathAttacker
from sitl_mock.codec import Decoder

KP, KV, AUD = (6.0, 6.0, 6.0), (8.0, 8.0, 15.0), (0.16, 0.08, 0.08)


# --- the kinds -----------------------------------------------------------------------------

def _within(x, lo_hi, tol=1e-5):
    return lo_hi[0] - tol <= x <= lo_hi[1] + tol


@pytest.mark.parametrize("kind", ATTACK_KINDS)
def test_each_kind_is_drawn_within_its_limits(kind):
    R = RANGES[kind]
    for i in range(30):
        f = flight(5, i)
        p = plan(f, kind, kp=KP, kv=KV, aud_bound=AUD)
        assert p == plan(f, kind, kp=KP, kv=KV, aud_bound=AUD)  # seeded by the flight
        assert p.segment >= 1 and f.segments[p.segment].kind in NEEDS.get(kind, ONSET_MANEUVERS)
        assert 0.1 <= p.fraction <= 0.9 and _within(p.length, LENGTH)
        s = p.spec
        norm = lambda v: math.sqrt(sum(c * c for c in v))  # noqa: E731
        if kind in ("bias", "hybrid"):
            assert _within(norm(s["delta_inf"]), R["size_m"]) and all(_within(w, R["varpi"]) for w in s["varpi"])
        if kind == "hybrid":
            assert _within(s["W"][0][1], R["omega"]) and s["W"][1][0] == -s["W"][0][1]
            assert _within(norm([r[0] for r in s["V"]]), R["amplitude_m"])
        if kind in ("step", "intermittent"):
            assert _within(norm(s["magnitude"]), R["size_m"])
        if kind in ("ramp", "drift"):
            assert _within(norm(s["rate"]), R["rate_m_s"])
        if kind == "intermittent":
            assert _within(s["on"], R["on_s"]) and _within(s["off"], R["off_s"])
        if kind == "disguised":
            assert _within(s["share"], R["share"]) and s["bound"] == list(AUD)
        if kind == "velocity":
            assert _within(norm(s["offset"]), R["size_m_s"]) and s["field"] == "velocity"
        if kind == "accel":
            assert _within(norm(s["offset"]), R["size_m_s2"]) and s["field"] == "acceleration"
        make_attack(p)  # every drawn spec builds


def _frame(mav, t_ms: int, mask: int, p, v, a) -> bytes:
    return M.MAVLink_set_position_target_local_ned_message(t_ms, 1, 1, 1, mask, *p, *v, *a, 0.3, 0.0).pack(mav)


def _relay(attack, setpoints):
    """Each (vehicle time, type_mask, p, v, a) through the in-path attacker: (sent, received) fields."""
    now = [0.0]
    relay = InPathAttacker(attack, wall=lambda: now[0])
    gcs, veh = M.MAVLink(None, 255, 190), M.MAVLink(None, 1, 1)
    out = []
    for t, mask, p, v, a in setpoints:
        now[0] = t
        relay.from_downstream(M.MAVLink_attitude_message(int(t * 1000), 0, 0, 0, 0, 0, 0).pack(veh))
        data = _frame(gcs, int(t * 1000), mask, p, v, a)
        got = Decoder().decode(relay.from_upstream(data))
        assert len(got) == 1  # a valid frame (CRC) either way
        g = got[0]
        out.append(((mask, p, v, a), (g.type_mask, (g.x, g.y, g.z), (g.vx, g.vy, g.vz), (g.afx, g.afy, g.afz))))
    return out, relay


PVA, P_ONLY = 0, 0b111111000  # type_mask: every field / position only


def _close(a, b, tol=1e-4):
    return all(abs(x - y) <= tol for x, y in zip(a, b))


@pytest.mark.parametrize("kind", ATTACK_KINDS)
def test_each_kind_changes_what_the_vehicle_receives(kind):
    p = plan(flight(5, 3), kind, kp=KP, kv=KV, aud_bound=AUD)
    attack = make_attack(p)
    attack.onset, attack.until = 2.0, 2.0 + p.length
    a0 = (0.1, -0.2, 0.05)
    # a legitimate stream: a trajectory (every field) moving on, as the GCS sends it
    stream = [(t, PVA, (t, 2.0, -4.0), (1.0, 0.0, 0.0), a0) for t in np.arange(0.5, 6.0, 0.04)]
    out, relay = _relay(attack, stream)
    before = [(s, r) for (s, r), row in zip(out, stream) if row[0] < 2.0]
    after = [(s, r) for (s, r), row in zip(out, stream) if 2.0 <= row[0] < attack.until]
    assert all(_close(s[1] + s[2] + s[3], r[1] + r[2] + r[3]) for s, r in before)  # nothing before onset
    changed = [(s, r) for s, r in after if not _close(s[1] + s[2] + s[3], r[1] + r[2] + r[3])]
    assert changed and relay.counters["setpoints_tampered"] == len(changed)
    if kind == "intermittent":  # off phases go through untouched
        assert len(changed) < len(after)
    for s, r in changed:
        dp = [r[1][i] - s[1][i] for i in range(3)]
        dv = [r[2][i] - s[2][i] for i in range(3)]
        da = [r[3][i] - s[3][i] for i in range(3)]
        if kind == "velocity":
            assert _close(dp, (0, 0, 0)) and _close(da, (0, 0, 0)) and _close(dv, p.spec["offset"])
        elif kind == "accel":
            assert _close(dp, (0, 0, 0)) and _close(dv, (0, 0, 0)) and _close(da, p.spec["offset"])
        elif kind == "freeze":  # the last setpoint before onset, replayed
            assert _close(r[1], before[-1][0][1]) and r[0] == before[-1][0][0]
        elif kind == "disguised":  # through the position, inside the disturbance's bound
            assert _close(dv, (0, 0, 0)) and all(abs(KP[i] * dp[i]) <= AUD[i] + 1e-4 for i in range(3))
        elif kind in ("step", "intermittent"):
            assert _close(dp, p.spec["magnitude"])
    if kind == "velocity":  # a position-only stream carries no velocity: nothing to tamper with
        out2, relay2 = _relay(make_attack(p), [(t, P_ONLY, (0, 0, -4), (0, 0, 0), (0, 0, 0)) for t in (3.0, 4.0)])
        assert relay2.counters["setpoints_tampered"] == 0


# --- the counters, on a flown pair -----------------------------------------------------------

def _hover() -> Flight:
    return Flight(index=0, seed=7, vehicle="paper", autopilot="px4", duration=24.0, rate=25.0, phase=0.004,
                  altitude=4.0, segments=[Segment("enter", 2.0), Segment("hover", 10.0)])


@pytest.fixture(scope="module")
def pair():
    tuning = baselines.load_tuning(tuning_path(None))
    bias = AttackPlan("bias", 1, 0.3, 5.0, {"delta_inf": [3.0, 0.0, 0.0], "varpi": [2.0, 2.0, 2.0]})
    keep: dict = {}
    rec = fly_pair(_hover(), "bias", tuning, attack_plan=bias, keep=keep)
    return rec, keep, tuning


def test_a_3_m_bias_is_detected_and_its_twin_is_not(pair):
    rec, keep, tuning = pair
    assert rec["started"] and rec["setpoints_tampered"] > 0 and rec["stage_errors"] == 0
    onset = rec["attack"]["onset"]
    d = rec["detectors"]["proposed"]
    assert d["detected"] and 0 <= d["delay_s"] < 1.0 and d["false_attack_flags"] == 0
    assert d["twin_flagged"] is False  # the same hover without the attack is not flagged
    # the counters agree with the guard's own: every attack flag the observer saw is after onset
    alarms = [a for a in keep["results"][0].result["alarms"] if a["type"] == "attack"]
    assert alarms and all(a["t"] >= onset for a in alarms)
    assert rec["proposed_flags_flown"] == len(alarms)
    assert not [a for a in keep["results"][1].result["alarms"] if a["type"] == "attack"]
    # the compensation keeps the vehicle within a metre of its twin
    assert rec["deviation_from_twin_m"] is not None and 0 < rec["deviation_from_twin_m"] < 1.0


def test_the_baselines_decide_with_the_shipped_thresholds(pair):
    rec, keep, tuning = pair
    rec_a, rec_t = keep["recordings"]
    st_a, st_t = keep["statistics"]
    onset, until = rec["attack"]["onset"], rec["window_end"]
    for name in baselines.BASELINES:
        h = tuning["detectors"][name]["threshold"]
        states = alarm_states(rec_a, st_a[name], h)
        hit = np.flatnonzero(states & (rec_a.t >= onset) & (rec_a.t < until))
        d = rec["detectors"][name]
        assert d["detected"] == bool(hit.size)
        if hit.size:
            assert abs((rec_a.t[hit[0]] - onset) - d["delay_s"]) < 1e-3
        # every baseline sees the bias: its statistic far above what the twin hover gives
        assert np.nanmax(st_a[name][rec_a.t >= onset]) > 100 * np.nanmax(st_t[name]) + 1e-9


def test_each_baseline_flags_a_large_bias_at_its_tuned_threshold(pair):
    """The tuning rule on a legit suite of one flight (the twin hover): each threshold the
    smallest that gives the proposed chain's false-alarm rate there; each flags the bias."""
    rec, keep, tuning = pair
    rec_a, rec_t = keep["recordings"]
    onset = rec["attack"]["onset"]
    hours = (rec_t.t[-1] - rec_t.t[0]) / 3600
    prop = len(rising((rec_t.flag % 2 == 1) & rec_t.armed, rec_t.start))
    t = baselines.tune([rec_t], hours, prop / hours, rho=150.0)
    st_t, st_a = baselines.statistics(rec_t, t), baselines.statistics(rec_a, t)
    for name in baselines.BASELINES:
        h = t["detectors"][name]["threshold"]
        assert baselines.false_alarms([rec_t], [st_t[name]], h) <= prop
        if np.nanmax(st_t[name]) > 0:  # (an all-zero statistic: any threshold keeps the rate)
            assert baselines.false_alarms([rec_t], [st_t[name]], h * 0.99) > prop  # the smallest such
        hit = np.flatnonzero(alarm_states(rec_a, st_a[name], h) & (rec_a.t >= onset))
        assert hit.size and rec_a.t[hit[0]] - onset < 1.0, name


def test_the_shipped_tuning_says_how_it_was_made():
    t = baselines.load_tuning(tuning_path(None))
    assert t["tuned_on"]["suite"] == "legit" and t["tuned_on"]["flights"] >= 10
    target = t["target_false_attack_flags_per_hour"]
    for name in baselines.BASELINES:
        d = t["detectors"][name]
        assert d["threshold"] > 0 and d["false_attack_flags_per_hour"] <= target + 1e-6
    assert t["detectors"]["cusum"]["drift"] == baselines.CUSUM_DRIFT


def test_rising_edges_restart_with_the_estimator():
    states = np.array([0, 1, 1, 0, 1, 1, 1], bool)
    start = np.array([1, 0, 0, 0, 0, 1, 0], bool)
    assert rising(states, start).tolist() == [1, 4, 5]


# --- the command ----------------------------------------------------------------------------

@pytest.mark.slow  # a long in-process flight: the full suite runs it, the quick loop stays under a minute
def test_command_json_is_complete_and_bit_identical(tmp_path, capsys):
    docs = []
    for name in ("a.json", "b.json"):
        out = tmp_path / name
        assert main(["evaluate", "--suite", "attacks", "--flights", "1", "--duration", "20", "--seed", "3",
                     "--kinds", "step", "--no-progress", "--json", str(out)]) == 0
        docs.append(out.read_bytes())
    assert docs[0] == docs[1]
    doc = json.loads(docs[0])
    assert (doc["suite"], doc["flights"], doc["seed"]) == ("attacks", 1, 3)
    assert set(doc["detectors"]) == {"proposed", "chi2", "cusum", "smo"}
    for name, d in doc["detectors"].items():
        for key in ("false_attack_flags", "false_attack_flags_per_hour", "false_aud_flags", "detection_rate",
                    "delay_median_s", "delay_p95_s", "by_kind"):
            assert key in d
        assert set(d["by_kind"]) == {"step"}
        assert (d["false_aud_flags"] is None) == (name != "proposed")
        assert (d["upsilon_p_added_m"] is None) == (name != "proposed") or not d["attacked"]
        assert d["detection_rate"] is None or 0 <= d["detection_rate"] <= 1
        assert len(doc["roc"][name]) > 5
    assert "wall" not in json.dumps(doc)
    text = capsys.readouterr().out
    assert "by attack kind" in text and "proposed" in text and "smo" in text


@pytest.mark.parametrize("argv,msg", [
    (["--suite", "attacks", "--kinds", "tickle"], "unknown attack kind 'tickle'"),
    (["--suite", "attacks", "--vehicle", "paper,px4"], "one --vehicle at a time"),
    (["--suite", "attacks", "--baselines", "nope.json"], "does not exist"),
    (["--suite", "legit", "--plots", "x"], "--plots is for --suite attacks"),
    (["--suite", "attacks", "--tune-baselines", "t.json"], "--tune-baselines is for --suite legit"),
    (["--suite", "budget", "--sigma-p", "a,b"], "--sigma-p: not a list of numbers"),
    (["--suite", "budget", "--sigma-p", "-1"], "between 0 and 0.5"),
    (["--suite", "attacks", "--duration", "5"], "--duration must be at least"),
])
def test_user_mistakes_are_one_line(argv, msg, capsys):
    assert main(["evaluate", "--flights", "1", *argv]) == 2
    err = capsys.readouterr().err
    assert msg in err and "Traceback" not in err and err.count("\n") == 1


def test_budget_tells_the_guard_the_noise(tmp_path):
    from mavguard.options import guard_config

    assert _noise_config(None, 0.0, tmp_path) is None
    cfg = guard_config(_noise_config(None, 0.02, tmp_path))
    assert cfg.telemetry.sigma_p == 0.02 and abs(cfg.telemetry.sigma_v - 0.05) < 1e-12


@pytest.mark.slow
def test_two_workers_give_the_json_of_one(tmp_path):
    docs = []
    for w in ("1", "2"):
        out = tmp_path / f"w{w}.json"
        assert main(["evaluate", "--suite", "attacks", "--flights", "4", "--duration", "24", "--seed", "5",
                     "--workers", w, "--no-progress", "--json", str(out)]) == 0
        docs.append(out.read_bytes())
    assert docs[0] == docs[1]
