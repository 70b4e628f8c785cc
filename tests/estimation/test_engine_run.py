"""Engine.run (many samples at once, the replay path) gives what step() gives."""

import numpy as np
import pytest

from mavguard.config import GuardConfig
from mavguard.estimation.calllog import CallLog
from mavguard.estimation.engine import FORWARDED, Engine
from mavguard.paths import shipped
from mavguard.sim import guard_for, run_arm
from sitl_mock.scenario import load_scenario

from .helpers import GAINS

# whole paper flights in process, replayed messy: the full suite runs them; the quick loop
# keeps tests/estimation/test_batch.py's randomised equivalence of the two paths
pytestmark = pytest.mark.slow


def recorded_calls(name, plant, config, arm, rate=50.0, noise=False):
    """The engine calls of a live (lockstep) flight: what a replay of its log makes."""
    sc = load_scenario(name)
    g = guard_for(sc, GuardConfig.load(str(shipped(config))), noise, rate)
    calls = []
    step, fwd = Engine.step, Engine.forwarded

    def spy(self, t, p, v, ref, att=None):
        calls.append((t, tuple(p), tuple(v), ref, att))
        return step(self, t, p, v, ref, att)

    def spy_fwd(self, ref, t=None):
        calls.append((FORWARDED, ref, t))
        return fwd(self, ref, t)
    Engine.step, Engine.forwarded = spy, spy_fwd
    try:
        run_arm(sc, g, GAINS, arm, plant, rate, noise)
    finally:
        Engine.step, Engine.forwarded = step, fwd
    return g, calls


@pytest.mark.parametrize("name,plant,config,arm", [
    ("paper-bias", "rigid-body", "guard.toml", "ismsc"),
    ("paper-aud-hybrid", "rigid-body", "guard.toml", "none"),
    ("paper-hybrid", "point-mass", "guard-point-mass.toml", "ismsc"),
    ("paper-aud-bias", "point-mass", "guard-point-mass.toml", "compensation"),
])
def test_run_matches_step_by_step(name, plant, config, arm):
    g, calls = recorded_calls(name, plant, config, arm)
    rng = np.random.default_rng(30)
    # make the log messy: jitter, a dropped stretch, a reboot, missing attitude
    messy = []
    k = -1
    for c in calls:
        if c[0] is FORWARDED:
            messy.append(c)
            continue
        k += 1
        t, p, v, ref, att = c
        if 600 <= k < 620:
            continue
        if k % 97 == 0:
            att = None
        t = t + (rng.uniform(-0.002, 0.002) if 700 <= k < 760 else 0.0)
        if k >= 1200:
            t -= 20.0  # time_boot_ms went back
        if k == 900:
            messy.append(None)  # the guard restarted the estimator (a pause)
            messy.append((FORWARDED, ref, None))  # a setpoint before the vehicle clock is known
        messy.append((t, p, v, ref, att))
    compensation = {"compensation": "estimate"}.get(arm, arm)
    a = Engine(g.engine_config(GAINS, compensation=compensation))
    b = Engine(g.engine_config(GAINS, compensation=compensation))
    seq = []
    for c in messy:
        if c is None:
            a.restart()
        elif c[0] is FORWARDED:
            a.forwarded(c[1], c[2])
        else:
            seq.append(a.step(*c))
    fast = b.run(messy)
    assert [(o.t, o.flag, o.compensated, o.restarted) for o in seq] == \
           [(o.t, o.flag, o.compensated, o.restarted) for o in fast]
    for x, y in zip(seq, fast):
        np.testing.assert_allclose(y.F_hat, x.F_hat, atol=1e-8, rtol=1e-9)
        np.testing.assert_allclose(y.u_c, x.u_c, atol=1e-8, rtol=1e-9)
        np.testing.assert_allclose(y.upper, x.upper, atol=1e-9)
        assert y.r == pytest.approx(x.r, abs=1e-9)


def test_call_log_holds_the_calls_exactly():
    _, calls = recorded_calls("paper-hybrid", "rigid-body", "guard.toml", "ismsc")
    calls = calls[:3000] + [None] + calls[3000:]
    log = CallLog.from_calls(calls)
    log.check()
    back = log.to_calls()
    assert len(back) == len(calls)
    for a, b in zip(calls, back):
        if a is None or b is None:
            assert a is None and b is None
        elif a[0] is FORWARDED:
            assert b[0] == FORWARDED and b[1] is a[1] and b[2] == a[2]
        else:
            assert a[0] == b[0] and tuple(a[1]) == b[1] and tuple(a[2]) == b[2] and b[3] is a[3]
            assert (a[4] is None and b[4] is None) or tuple(a[4]) == b[4]
