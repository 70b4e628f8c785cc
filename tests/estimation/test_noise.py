"""The telemetry noise estimated from the telemetry (estimation/noise.py): the estimate
recovers white noise, is not fooled by maneuvers, and the engine's thresholds follow it."""

import math
from dataclasses import replace

import numpy as np
import pytest

from mavguard.estimation.engine import Engine
from mavguard.estimation.model import Reference
from mavguard.estimation.noise import HOLD_SE, MEDIAN_SE, NoiseEstimate, second_differences

from .helpers import GAINS, RIGID_BODY


@pytest.mark.parametrize("sigma", [0.003, 0.02, 0.05])
def test_white_noise_is_recovered(sigma):
    rng = np.random.default_rng(1)
    est = NoiseEstimate(50.0)
    T = np.arange(1000) * 0.02 + rng.uniform(-0.002, 0.002, 1000)  # jittered samples
    X = np.zeros((1000, 6))
    X[:, :3] = rng.normal(0, sigma, (1000, 3))
    X[:, 3:] = rng.normal(0, 2 * sigma, (1000, 3))
    for t, x in zip(T, X):
        est.push(float(t), x)
    assert est.update(float(T[-1]))
    # the estimate sits three standard errors above: within 0-15 % above the truth
    assert sigma <= est.sigma_p <= 1.15 * sigma
    assert 2 * sigma <= est.sigma_v <= 1.15 * 2 * sigma


def test_maneuvers_do_not_look_like_noise():
    """A noise-free flight of steps and turns at 50 Hz: the estimate stays near zero."""
    est = NoiseEstimate(50.0)
    T = np.arange(3000) * 0.02
    p = np.stack([5 * np.tanh(T - 20) + 3 * np.sin(0.5 * T), 2 * np.cos(0.8 * T), -5 + np.sin(0.3 * T)], axis=1)
    v = np.gradient(p, T, axis=0)
    for t, x in zip(T, np.hstack([p, v])):
        est.push(float(t), x)
    assert est.update(float(T[-1]))
    assert est.sigma_p < 1e-3 and est.sigma_v < 1e-3


def test_rows_and_samples_give_the_same_differences():
    rng = np.random.default_rng(2)
    T = np.cumsum(rng.uniform(0.015, 0.025, 200))
    X = rng.normal(0, 0.01, (200, 6))
    a, b = NoiseEstimate(50.0), NoiseEstimate(50.0)
    for t, x in zip(T, X):
        a.push(float(t), x)
    b.push_rows(T[:70], X[:70])
    b.push_rows(T[70:], X[70:])
    assert np.allclose(list(a.d_p), list(b.d_p), rtol=1e-12, atol=1e-15)
    assert np.allclose(list(a.d_v), list(b.d_v), rtol=1e-12, atol=1e-15)
    d = second_differences(T, X)
    assert d.shape == (198, 6)


def _hover(cfg, sigma_p, sigma_v, seconds=120.0, seed=3):
    """Noisy hover telemetry of a vehicle holding its setpoint; flags raised."""
    rng = np.random.default_rng(seed)
    eng = Engine(cfg)
    ref = Reference(position=np.array([0.0, 0.0, -5.0]))
    flags = set()
    for k in range(int(seconds * 50)):
        t = k * 0.02
        p = np.array([0.0, 0.0, -5.0]) + rng.normal(0, sigma_p, 3)
        v = rng.normal(0, sigma_v, 3)
        flags.add(eng.step(t, p, v, ref).flag)
        eng.forwarded(ref, t)
    return eng, flags


def test_unannounced_noise_raises_no_flag_when_estimated():
    """Telemetry noise the configuration does not know (sigma_p 0.05 m, sigma_v 0.1 m/s):
    with the estimate the thresholds follow and the hover stays clean; without it the
    guard cries wolf (the check can fail)."""
    base = RIGID_BODY.engine_config(GAINS, compensation="none")
    eng, flags = _hover(replace(base, estimate_noise=True), 0.05, 0.1)
    assert flags == {0}
    # in force: the held value (section 14), at least the window's bound (0-15 % above the
    # truth) and at most (1 + K c) / (1 - K c) above it, K c = 3 sqrt(2) 1.2533 / sqrt(N)
    kc = HOLD_SE * MEDIAN_SE / math.sqrt(len(eng.noise.d_p))
    assert 0.05 <= eng.noise.sigma_p <= eng.sigma_in_force[0] <= eng.noise.sigma_p * (1 + kc) / (1 - kc)
    assert eng.sigma_in_force[0] == pytest.approx(0.05, rel=0.15 + 2 * kc)
    _, flags_off = _hover(replace(base, estimate_noise=False), 0.05, 0.1, seconds=20.0)
    assert flags_off != {0}


def test_the_noise_in_force_holds_and_bounds():
    """The rule of section 14 on ten minutes of white noise that doubles halfway: at every
    update the value in force is at least the window's bound (the old rule's value), it
    changes at every update only while the window fills, a few times over the steady
    minutes, and follows the rise."""
    rng = np.random.default_rng(0)
    est = NoiseEstimate(50.0)
    n = 30000
    T = np.arange(n) * 0.02
    scale = np.where(np.arange(n) < n // 2, 1.0, 2.0)[:, None]
    X = np.hstack([rng.normal(0, 0.02, (n, 3)), rng.normal(0, 0.05, (n, 3))]) * scale
    changes, updates = [], 0
    for t, x in zip(T, X):
        est.push(float(t), x)
        if est.due(t):
            updates += 1
            if est.update(t):
                changes.append(t)
            assert est.held[0] >= est.sigma_p and est.held[1] >= est.sigma_v
    filling = [t for t in changes if t < 11.0]
    steady = [t for t in changes if 11.0 <= t < 300.0]
    assert len(filling) >= 9 and len(steady) <= 6, (filling, steady)
    assert updates > 590 and len(changes) < 40
    assert est.held[0] >= 0.04 and est.held[1] >= 0.1  # the rise followed
