"""When a setpoint takes effect (estimation/delivery.py, docs/theory.md 17): the parts of a
step each setpoint is in force, and the compensation loop through a late link (slow)."""

import math

import numpy as np
import pytest

from mavguard.config import GuardConfig
from mavguard.estimation.delivery import over
from mavguard.estimation.gains import load_gains
from mavguard.paths import shipped
from mavguard.sim import run_arm
from sitl_mock.scenario import load_scenario


def test_the_parts_of_a_step_follow_the_arrivals():
    rng = np.random.default_rng(7)
    for _ in range(2000):
        t0, h = float(rng.uniform(0, 100)), float(rng.uniform(0.005, 0.05))
        t1 = t0 + h
        lat = float(rng.choice([0.0, rng.uniform(0, 2 * h)]))
        n = int(rng.integers(0, 5))
        sent = np.sort(rng.uniform(t0 - h, t1 + h, n))
        events = [(float(te), f"sp{i}") for i, te in enumerate(sent)]
        segs, cur, keep = over(events, t0, t1, "before", lat)
        arr = [(te + lat, f) for te, f in events]
        # in force at t1: the last one that arrived by then
        want = "before"
        for ta, f in arr:
            if ta < t1:
                want = f
        assert cur == want
        # the parts: positive, in time order, summing to the step
        assert all(w > 0 for w, _ in segs)
        assert math.isclose(sum(w for w, _ in segs), 1.0, rel_tol=0, abs_tol=1e-12)
        # each part is the setpoint in force over it: check at the middle of each part
        tc = t0
        for w, f in segs:
            mid = tc + 0.5 * w * h
            in_force = "before"
            for ta, g in arr:
                if ta <= mid:
                    in_force = g
            assert f == in_force
            tc += w * h
        # what arrives at or after t1 stays queued, in order
        assert [f for _, f in keep] == [f for ta, f in arr if ta >= t1]


def test_nothing_new_in_a_step_is_one_whole_part():
    assert over([], 0.0, 0.02, "a") == (((1.0, "a"),), "a", [])
    segs, cur, keep = over([(-0.01, "b")], 0.0, 0.02, "a")
    assert segs == ((1.0, "b"),) and cur == "b" and keep == []


@pytest.fixture(scope="module")
def paper():
    return (load_scenario("paper-bias"), GuardConfig.load(str(shipped("guard.toml"))),
            load_gains(shipped("gains/default.json")))


def _high(tr, a, b):
    """u_c's content above 2 Hz (rms per axis) between vehicle times a and b."""
    t = np.array([x["t"] for x in tr])
    u = np.array([x["u_c"] for x in tr])
    w = (t >= a) & (t < b)
    x = u[w] - u[w].mean(0)
    X = np.fft.rfft(x, axis=0)
    X[np.fft.rfftfreq(len(x), t[1] - t[0]) < 2.0] = 0
    return np.sqrt((np.fft.irfft(X, n=len(x), axis=0) ** 2).mean(0))


@pytest.mark.slow
def test_a_late_link_told_the_arrival_is_as_quiet_as_an_immediate_one(paper):
    """Section 17's table: the correction reaches the plant 16 ms (0.8 of a step) late. Told
    the arrival, the correction's content above 2 Hz after onset and the tracking error
    stay those of an immediate delivery (measured 0.60-0.90 against 0.27-0.81 m/s^2, Y_p
    0.0105 against 0.0085 m); told the send, the loop diverges (Y_p 3 m)."""
    sc, cfg, gains = paper
    onset = sc.attack.onset
    ref_tr, late_tr = [], []
    ref = run_arm(sc, cfg, gains, "ismsc", setpoint_rate=50.0, trace=ref_tr)
    late = run_arm(sc, cfg, gains, "ismsc", setpoint_rate=50.0, delivery=0.016, trace=late_tr)
    assert late.mae_p <= ref.mae_p + 0.005
    assert np.all(_high(late_tr, onset + 0.1, onset + 1.5) <= np.maximum(1.5 * _high(ref_tr, onset + 0.1, onset + 1.5), 1.0))
    assert np.all(_high(late_tr, onset + 0.5, sc.duration) <= 0.5)  # issue 10's smooth correction
    blind = run_arm(sc, cfg, gains, "ismsc", setpoint_rate=50.0, delivery=0.016, told=0.0)
    assert blind.mae_p > 100 * ref.mae_p  # what not knowing it does: the loop diverges
