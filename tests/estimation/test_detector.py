import math

import numpy as np
import pytest

from mavguard.estimation.detector import (ATTACK, AUD, AUD_AND_ATTACK, SAFE, Detector, DetectorConfig,
                                          Persistent, noise_threshold)

Z3, Z6 = np.zeros(3), np.zeros(6)


def test_persistence_needs_t_on_to_rise_and_t_off_to_fall():
    p = Persistent(0.06, 0.5)
    seq = [p.update(0.02, True) for _ in range(3)]
    assert seq == [False, False, True]
    assert all(p.update(0.02, False) for _ in range(24))  # 0.48 s without: still on
    assert not p.update(0.02, False)


def test_one_noisy_sample_does_not_flip_the_verdict():
    d = Detector(DetectorConfig(warmup=0.0))
    flags = [d.update(0.02, Z3, Z6, 1.0 if k == 10 else -1.0, False) for k in range(50)]
    assert set(flags) == {SAFE}


def _run(d, n, e_p=Z3, xt=Z6, r=-1.0, comp=False):
    for _ in range(n):
        f = d.update(0.02, e_p, xt, r, comp)
    return f


def test_the_verdicts_of_the_repaired_eq28():
    big = np.array([0.2, 0.0, 0.0])
    xt = np.r_[big, 0, 0, 0]
    d = Detector(DetectorConfig(warmup=0.0))
    assert _run(d, 20) == SAFE
    # tracking error, no UIO error, r <= 0: a bounded AUD along B (Eq. 28 would say attack)
    assert _run(d, 20, e_p=big) == AUD
    d.reset()
    assert _run(d, 20, e_p=big, xt=xt) == AUD
    d.reset()
    assert _run(d, 20, e_p=big, r=0.5) == ATTACK
    d.reset()
    assert _run(d, 20, e_p=big, xt=xt, r=0.5) == AUD_AND_ATTACK
    # compensation cancels the attack: e_p back to 0, r still > 0 -> attack, compensated
    assert _run(d, 40, r=0.5, comp=True) == ATTACK
    assert d.compensated


def test_warmup_holds_the_verdict():
    d = Detector(DetectorConfig(warmup=1.0))
    assert _run(d, 40, r=1.0) == SAFE
    assert _run(d, 12, r=1.0) == ATTACK  # 10 samples to 1 s, then t_on


def test_thresholds_rise_with_the_telemetry_noise():
    assert noise_threshold(0.05, 0.0, 0.02, 0.05) == 0.05
    k = 1 - math.exp(-0.02 / 0.05)
    assert noise_threshold(0.05, 0.02, 0.02, 0.05) == pytest.approx(5 * math.sqrt(3) * 0.02 * math.sqrt(k / (2 - k)))
    # the threshold is what it claims: filtered noise norms stay under it
    rng = np.random.default_rng(5)
    d = Detector(DetectorConfig(warmup=0.0), sigma_p=0.02, rate=50.0)
    worst = 0.0
    for _ in range(30000):  # 10 minutes at 50 Hz
        d.update(0.02, rng.normal(0, 0.02, 3), np.r_[rng.normal(0, 0.02, 3), 0, 0, 0], -1.0, False)
        worst = max(worst, d.ep_f, d.xt_f)
    assert worst < d.thresholds["eps"]


def test_a_tracking_error_the_vehicle_was_told_to_make_is_not_an_aud():
    """e_p above eps with F_hat ~ 0 (a held setpoint) is safe; with F_hat above f
    (a force the vehicle did not command) it is an AUD."""
    big = np.array([0.2, 0.0, 0.0])
    d = Detector(DetectorConfig(warmup=0.0), kp_min=6.0)
    assert d.thresholds["f"] == pytest.approx(0.5 * 6.0 * 0.05)
    flags = [d.update(0.02, big, Z6, -1.0, False, np.array([0.01, 0.0, 0.0])) for _ in range(40)]
    assert set(flags) == {SAFE}
    flags = [d.update(0.02, big, Z6, -1.0, False, np.array([0.0, 0.3, 0.0])) for _ in range(40)]
    assert flags[-1] == AUD
    # one sample of F_hat (the reference jump at the end of a pause) is filtered out
    d.reset()
    flags = [d.update(0.02, big, Z6, -1.0, False, np.array([0.5 if k == 10 else 0.0, 0.0, 0.0]))
             for k in range(40)]
    assert set(flags) == {SAFE}
    # the vectorised path agrees
    d2 = Detector(DetectorConfig(warmup=0.0), kp_min=6.0)
    F = np.zeros((40, 3))
    F[10, 0] = 0.5
    F[20:, 1] = 0.3
    f2 = d2.run(0.02, np.tile(big, (40, 1)), np.zeros((40, 6)), -np.ones(40), F)
    d3 = Detector(DetectorConfig(warmup=0.0), kp_min=6.0)
    f3 = [d3.update(0.02, big, Z6, -1.0, False, F[k]) for k in range(40)]
    assert list(f2) == f3 and f3[-1] == AUD and f3[15] == SAFE
