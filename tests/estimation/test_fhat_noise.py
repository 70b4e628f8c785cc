"""F_hat's own noise (docs/theory.md 7, "F_hat's noise"): the threshold the tracking rule
and the engagement take from it bounds what white telemetry noise puts into the
detector's filtered F_hat, for the chain as configured (the lag-aware filter with PX4's
velocity loop, and the paper's RAO)."""

from dataclasses import replace

import numpy as np
import pytest

from mavguard.estimation.engine import Engine, noise_response
from mavguard.estimation.model import Reference, VehicleModel
from mavguard.estimation.validity import ModelError

from .helpers import GAINS, POINT_MASS, RIGID_BODY


def _px4(ec):
    model = VehicleModel(kp=[1.71, 1.71, 4.0], kv=[1.8, 1.8, 4.0], structure="px4", ki=[0.4, 0.4, 2.0],
                         kd=[0.2, 0.2, 0.0], vel_max=[12.0, 3.0, 1.5], lag=ec.model.lag, D=ec.model.D)
    return replace(ec, model=model)


CASES = {
    "px4 lag-aware": lambda: _px4(RIGID_BODY.engine_config(GAINS, compensation="none")),
    "rigid body lag-aware": lambda: RIGID_BODY.engine_config(GAINS, compensation="none"),
    "point mass rao": lambda: POINT_MASS.engine_config(GAINS, compensation="none"),
}


# the paper's two chains in the full suite only: the quick loop stays under a minute
@pytest.mark.parametrize("name", [n if n.startswith("px4") else pytest.param(n, marks=pytest.mark.slow)
                                  for n in CASES])
def test_the_filtered_fhat_noise_is_what_its_response_predicts_and_stays_under_the_bound(name):
    cfg = replace(CASES[name](), model_error=ModelError(), envelope=None, estimate_noise=False)
    sp, sv = 0.02, 0.05
    eng = Engine(cfg)
    rng = np.random.default_rng(5)
    dt = 1.0 / cfg.rate
    ref = Reference.trusted(np.zeros(3), np.zeros(3), np.zeros(3), 0.0)
    k = 1.0 - np.exp(-dt / cfg.detector.tau)
    y, ys = np.zeros(3), []
    n = 4000  # 80 s at 50 Hz
    for s in range(n):
        x = np.concatenate([rng.normal(0.0, sp, 3), rng.normal(0.0, sv, 3)])
        F = eng.step(s * dt, x[:3], x[3:], ref, (0.0,) * 6).F_hat
        y = y + k * (F - y)  # the detector's low-pass
        if s >= 100:
            ys.append(y.copy())
    Y = np.array(ys)
    Sp, Sv = noise_response(cfg)
    want = np.sqrt(sp * sp * Sp + sv * sv * Sv)
    got = Y.std(axis=0)
    # the response predicts the noise (the chain is linear; 3,900 correlated samples)
    assert np.all(np.abs(got / want - 1.0) < 0.15), (got, want)
    # and the threshold bounds the filtered norm
    f = eng.noise_f(sp, sv)
    assert float(np.linalg.norm(Y, axis=1).max()) < f
    assert np.all(np.abs(Y).max(axis=0) < 5.0 * want)


def test_no_noise_no_change():
    eng = Engine(RIGID_BODY.engine_config(GAINS, compensation="ismsc"))
    assert eng.noise_f(0.0, 0.0) == 0.0
    eng.set_noise(0.0, 0.0)
    assert eng._engage_at == tuple(eng.cfg.engage_threshold.tolist())
    f0 = eng.detector.thresholds["f"]
    assert f0 == pytest.approx(0.5 * 6.0 * 0.05)
