"""The batch path (``Engine.run_log``) gives what ``Engine.step`` gives, sample by sample,
on random call sequences: every kind of setpoint, forwarded reports at random times,
restarts, gaps, step-length changes, attitude coming and going, commands the envelope
clips, attacks that make the compensation engage and disengage.

Tolerance (docs/theory.md, "One engine, two evaluations"): both paths evaluate the same
functions, but the batch path reassociates products (a matrix-matrix product where step
makes a matrix-vector one, the low-pass in closed form, the sliding variable's integral
as a cumulative sum), so a value can differ by a few units in the last place per step.
The recursions are stable, so those do not grow: 1e-9 relative leaves a margin of ~1e4
over the ~1e-13 seen.  Flags and the engagement must be identical.
"""

import math

import numpy as np
import pytest

from mavguard.estimation.calllog import CallLog
from mavguard.estimation.engine import FORWARDED, Engine
from mavguard.estimation.model import Reference
from mavguard.estimation.validity import ModelError

from .helpers import GAINS, POINT_MASS, RIGID_BODY

RTOL = 1e-9

CONFIGS = {
    "rao-monitor": (POINT_MASS, "none"),
    "rao-estimate": (POINT_MASS, "estimate"),
    "rao-ismsc": (POINT_MASS, "ismsc"),
    "lagaware-monitor": (RIGID_BODY, "none"),
    "lagaware-ismsc": (RIGID_BODY, "ismsc"),
    "lagaware-estimate": (RIGID_BODY, "estimate"),
    # the model-error allowance (validity.py) on: the bounds' widening and F_hat's discount
    "lagaware-ismsc-validity": (RIGID_BODY, "ismsc", {"model_error": ModelError(lag=0.3, sat=0.3, coupling=True, rate=0.5,
                                                                                  memory=0.2)}),
    "rao-monitor-validity": (POINT_MASS, "none", {"model_error": ModelError(lag=0.3, sat=0.3, coupling=True)}),
    # the noise estimated from the telemetry (noise.py) on noisy samples: the thresholds move
    "lagaware-ismsc-noise": (RIGID_BODY, "ismsc", {"model_error": ModelError(lag=0.3, sat=0.3, memory=0.2, rate=0.5),
                                                   "estimate_noise": True}),
    "rao-monitor-noise": (POINT_MASS, "none", {"estimate_noise": True}),
    "rao-ismsc-noise": (POINT_MASS, "ismsc", {"model_error": ModelError(lag=0.3, sat=0.3, coupling=True),
                                              "estimate_noise": True}),
}
NOISY = {"lagaware-ismsc-noise": (0.03, 0.06), "rao-monitor-noise": (0.02, 0.05), "rao-ismsc-noise": (0.02, 0.05)}


def _config(name):
    guard, compensation, *over = CONFIGS[name]
    cfg = guard.engine_config(GAINS, compensation=compensation)
    if over:
        from dataclasses import replace
        cfg = replace(cfg, **{"model_error": ModelError(), "estimate_noise": False, **over[0]})
    return cfg, compensation


def _setpoint(rng, kind, t, centre):
    """A setpoint of ``kind`` on a circle around ``centre`` (the fields the kind carries)."""
    w = 0.6
    p = centre + np.array([np.cos(w * t), np.sin(w * t), 0.1 * np.sin(2 * w * t)])
    v = np.array([-w * np.sin(w * t), w * np.cos(w * t), 0.2 * w * np.cos(2 * w * t)])
    a = np.array([-w * w * np.cos(w * t), -w * w * np.sin(w * t), -0.4 * w * w * np.sin(2 * w * t)])
    return Reference(p if "p" in kind else None, v if "v" in kind else None, a if "a" in kind else None)


def _attitude(acc, prev, h, g=9.80665):
    """(roll, pitch, yaw, p, q, r) of a multirotor achieving ``acc`` (NED) at yaw 0: the
    thrust along (-a_x, -a_y, g - a_z), rates from the change since ``prev``."""
    b3 = np.array([-acc[0], -acc[1], g - acc[2]])
    b3 /= np.linalg.norm(b3)
    roll, pitch = math.asin(-b3[1]), math.atan2(b3[0], b3[2])
    if prev is None:
        return roll, pitch, 0.0, 0.0, 0.0, 0.0
    return roll, pitch, 0.0, (roll - prev[0]) / h, (pitch - prev[1]) / h, 0.0


def random_flight(seed: int, cfg, n: int = 600, noise=(0.0, 0.0), calm: bool = False, attack_max: float = 3.0):
    """A closed loop the live engine (``step``) flies, its calls recorded: a double
    integrator whose achieved acceleration lags Eq. 5 on what the guard forwarded (the
    configured lag, clipped by the envelope), plus attacks and AUDs that start and stop.
    ``noise``: the telemetry's (sigma_p, sigma_v), or a function of the sample index that
    gives them; ``calm``: the step length changes every 500 samples instead of 50, and
    restarts, gaps, dropped and duplicate samples are ten times rarer and the clock never
    goes back (runs long enough to cross the noise estimate's updates, which keep their
    schedule across a restart).  Returns the calls (the list form of
    ``Engine.run``) and step's outputs."""
    rng = np.random.default_rng(seed)
    eng = Engine(cfg)
    model, env = eng.model, eng.cfg.envelope
    wn, zeta = np.array(model.lag.wn), np.array(model.lag.zeta)
    lag = wn > 0
    x = np.array([0.0, 0.0, -5.0, 0.0, 0.0, 0.0])
    acc, acc_d = np.zeros(3), np.zeros(3)  # the achieved acceleration and its rate
    calls, outs = [], []
    t, dt, kind, centre = 0.0, 0.02, "pva", np.array([0.0, 0.0, -5.0])
    attack, aud, fwd, with_att, att = np.zeros(3), np.zeros(6), None, True, None
    for k in range(n):
        u = rng.random()
        if k % 40 == 0:
            kind = str(rng.choice(["p", "pv", "pva", "v", "pa"]))
        if k % (500 if calm else 50) == 25:
            dt = float(rng.choice([0.02, 0.02, 0.025, 0.01, 0.04]))
        if k % 60 == 30:
            with_att = bool(rng.random() < 0.7)
        if k % 75 == 40:  # an attack starts or stops
            attack = np.zeros(3) if attack.any() else rng.uniform(-attack_max, attack_max, 3)
        if k % 100 == 70:  # an AUD (Eq. 16's D dd, within its bounds) starts or stops
            aud = np.zeros(6) if aud.any() else model.D @ rng.uniform(model.dd_lower, model.dd_upper)
        if calm and u > 0.975 and rng.random() > 0.1:
            u = 0.5  # calm: the rare events ten times rarer
        if u < 0.01:
            centre = centre + rng.uniform(-8, 8, 3) * [1, 1, 0.2]  # a jump the envelope clips
        step = dt + (rng.uniform(-0.003, 0.003) if 200 <= k < 230 else 0.0)
        if u > 0.995:
            step = 1.5  # a gap longer than max_gap: the engine restarts
        elif 0.99 < u <= 0.995:
            step = 3 * dt  # dropped samples
        # the vehicle over the step, holding the setpoint it was sent last
        sp = fwd if fwd is not None else _setpoint(rng, kind, t, centre)
        sub = max(4, math.ceil(step / 0.0025))  # explicit Euler: keep wn h small
        h = step / sub
        for _ in range(sub):
            cmd = model.control(x, sp) + attack
            cmd = env.clip(cmd) if env is not None else cmd
            acc_dd = wn * wn * (cmd - acc) - 2 * zeta * wn * acc_d
            acc, acc_d = np.where(lag, acc + h * acc_d, cmd), np.where(lag, acc_d + h * acc_dd, 0.0)
            x = x + h * (np.concatenate([x[3:] + 0.5 * h * acc, acc]) + aud)
        t += step
        if 0.985 < u <= 0.99 and not calm:
            t -= 30.0  # time_boot_ms went back (the noise updates would wait for the old clock)
        # the sample, and what the guard does with it
        ref = _setpoint(rng, kind, t, centre)
        att = _attitude(acc, att, step)
        use = att if with_att else None
        if 0.98 < u <= 0.985:
            calls.append(None)  # the guard restarted the estimator (a pause)
            eng.restart()
        for _ in range(2 if 0.975 < u <= 0.98 else 1):  # sometimes a duplicate sample
            nk = noise(k) if callable(noise) else noise
            xs = x + np.concatenate([rng.normal(0.0, nk[0], 3), rng.normal(0.0, nk[1], 3)]) if nk[0] else x
            calls.append((t, tuple(xs[:3]), tuple(xs[3:]), ref, use))
            outs.append(eng.step(t, xs[:3], xs[3:], ref, use))
        # the setpoints sent until the next sample: none, one or several, reported with
        # their time sent, or with none (right after the last sample)
        for j in range(int(rng.integers(0, 3))):
            fwd = eng.forward(_setpoint(rng, kind, t + 0.005 * j, centre), t + 0.005 * j)
            ts = None if rng.random() < 0.2 else t + float(rng.uniform(0.0, step))
            calls.append((FORWARDED, fwd, ts))
            eng.forwarded(fwd, ts)
    return calls, outs


def _close(a, b, name, k):
    a, b = np.asarray(a, float), np.asarray(b, float)
    tol = RTOL * max(1.0, float(np.max(np.abs(a))))
    err = float(np.max(np.abs(a - b)))
    assert err <= tol, f"sample {k}: {name} differs by {err:.3g} (tolerance {tol:.3g})"
    return err


def _same(seq, fast):
    """step's outputs and the batch path's: the discrete ones identical, the values close."""
    assert len(fast) == len(seq)
    assert [(o.t, o.flag, o.compensated, o.compensating, o.restarted) for o in seq] == \
           [(o.t, o.flag, o.compensated, o.compensating, o.restarted) for o in fast]
    for k, (x, y) in enumerate(zip(seq, fast)):
        for f in ("F_hat", "u_c", "e_p", "x_tilde", "upper", "lower", "sigma"):
            _close(getattr(x, f), getattr(y, f), f, k)
        _close(x.r, y.r, "r", k)


@pytest.mark.parametrize("name", list(CONFIGS))
# the second seed in the full suite only: the quick loop stays under a minute
@pytest.mark.parametrize("seed", [1, pytest.param(2, marks=pytest.mark.slow)])
def test_batch_path_equals_step(name, seed):
    cfg, compensation = _config(name)
    # with noise, the engagement's threshold on F_hat rises to 5 sigma of F_hat's noise (3 m/s^2
    # for the RAO at 2 cm, 5 cm/s: docs/theory.md 7): attacks up to 8 m/s^2 there still engage it
    calls, seq = random_flight(seed, cfg, noise=NOISY.get(name, (0.0, 0.0)),
                               attack_max=8.0 if name == "rao-ismsc-noise" else 3.0)
    res = Engine(_config(name)[0]).run_log(CallLog.from_calls(calls))
    _same(seq, res.outputs())
    # the sequence exercised what it is meant to: the flags, engagement both ways,
    # restarts, and runs long enough for the batch path
    flags = {o.flag for o in seq}
    assert len(flags) >= 2 and any(o.restarted for o in seq)
    if compensation != "none":
        on = [o.compensating for o in seq]
        assert any(a and not b for a, b in zip(on, on[1:])) and any(b and not a for a, b in zip(on, on[1:]))


def test_batch_path_clips_where_step_does():
    """The envelope: a run stops before the first command the vehicle would clip, and
    step feeds the estimators the clipped command; with clips in the flight the
    outputs still agree (the test above), and here some commands are clipped."""
    cfg = RIGID_BODY.engine_config(GAINS, compensation="ismsc")
    calls, seq = random_flight(3, cfg)
    env = cfg.envelope
    eng = Engine(cfg)
    clipped = 0
    orig = env.excess

    def spy(net, gravity=9.80665):
        nonlocal clipped
        e = orig(net, gravity)
        clipped += 0 if e is None else int(np.count_nonzero(np.any(e != 0, axis=-1)))
        return e
    object.__setattr__(env, "excess", spy)
    try:
        eng.run_log(CallLog.from_calls(calls))
    finally:
        object.__delattr__(env, "excess")
    assert clipped > 0
    assert math.isfinite(seq[-1].r)


def test_the_validity_configurations_exercise_the_allowance():
    """The model-error configurations above widen the bounds and discount F_hat on their
    random flights (else their equivalence would prove nothing about it)."""
    from dataclasses import replace
    cfg, _ = _config("lagaware-ismsc-validity")
    calls, seq = random_flight(1, cfg)
    _, plain = random_flight(1, replace(cfg, model_error=ModelError(), estimate_noise=False))
    wider = [np.max(a.upper - b.upper) for a, b in zip(seq, plain) if a.t == b.t]
    assert max(wider) > 1e-3
    assert all(np.all(a.upper - a.lower >= b.upper - b.lower - 1e-9) for a, b in zip(seq, plain)
               if a.t == b.t and not a.restarted)


def test_the_noise_configurations_exercise_the_estimate():
    """The noisy configurations above change the noise in force during their flights."""
    for name in NOISY:
        cfg, _ = _config(name)
        calls, _ = random_flight(1, cfg, noise=NOISY[name])
        eng = Engine(_config(name)[0])
        eng.run_log(CallLog.from_calls(calls))
        assert eng.sigma_in_force[0] > 0.5 * NOISY[name][0], name


def _noise_steps(k, n=3000):
    """The telemetry noise of a long flight: a third at each of three levels (a rise, a fall)."""
    return [(0.02, 0.05), (0.05, 0.12), (0.01, 0.03)][min(2, 3 * k // n)]


@pytest.mark.parametrize("name", [pytest.param("rao-monitor-noise", marks=pytest.mark.slow), "rao-ismsc-noise"])
def test_batch_path_crosses_noise_updates(name):
    """A minute of noisy telemetry whose noise rises and falls: ~60 updates of the noise
    estimate, most inside the batch path's runs (the value in force held, section 14), a
    few that change it and end a run.  The batch path still gives what step gives, and
    puts the same noise in force at the same samples.  (The point mass: on these random
    flights the lag-aware filter's F_hat grows without bound within a minute, noise or
    not, beyond 1e100 with it, where no relative tolerance means anything.)"""
    cfg, _ = _config(name)
    calls, seq = random_flight(4, cfg, n=3000, noise=_noise_steps, calm=True)
    live = Engine(cfg)
    held = []
    set_live = live.set_noise
    live.set_noise = lambda sp, sv: (held.append((live.t, sp, sv)), set_live(sp, sv))
    for c in calls:
        if c is None:
            live.restart()
        elif c[0] == FORWARDED:
            live.forwarded(c[1], c[2])
        else:
            live.step(*c)
    eng = Engine(_config(name)[0])
    changes, inside = [], [0]
    set_fast, commit = eng.set_noise, eng.noise.commit
    eng.set_noise = lambda sp, sv: (changes.append((eng.t, sp, sv)), set_fast(sp, sv))

    def counted(plan, r):
        inside[0] += sum(1 for i, _, changed in plan[2] if i < r and not changed)
        return commit(plan, r)
    eng.noise.commit = counted
    res = eng.run_log(CallLog.from_calls(calls))
    _same(seq, res.outputs())
    assert changes == held and eng.sigma_in_force == live.sigma_in_force
    # the window fills over the first 10 s (each update taken), then the level changes
    # at 20 s and 40 s move it; the updates in between pass inside the runs
    assert sum(1 for t, *_ in held if t > 12.0) >= 2
    assert inside[0] >= 20, inside[0]
