"""The lag-aware estimator on the rigid body, the plant whose attitude lag defeats the RAO."""

import numpy as np
import pytest

from mavguard.estimation.lagaware import LagAwareEstimator, attitude_accel
from mavguard.estimation.model import LagFilter, Reference, ResponseLag, VehicleModel
from sitl_mock.dynamics import RigidBody, Setpoint

LAG = ResponseLag((15.17, 15.15, 0.0), (0.648, 0.666, 0.7))


def test_attitude_gives_the_achieved_acceleration():
    rng = np.random.default_rng(7)
    pl = RigidBody(position=(0, 0, -5.0))
    for k in range(600):
        if k % 100 == 0:
            pl.set_setpoint(Setpoint(acceleration=tuple(rng.uniform(-4, 4, 3))))
        pl.step(0.002)
        s = pl.state
        a, _ = attitude_accel(s.attitude, s.rates, s.acceleration[2])
        np.testing.assert_allclose(a[:2], s.acceleration[:2], atol=1e-9)


@pytest.mark.parametrize("use_attitude", [True, False])
def test_estimate_follows_a_step_attack_through_the_lag(use_attitude):
    model = VehicleModel(lag=LAG)
    est = LagAwareEstimator(LAG.wn, LAG.zeta)
    lag = LagFilter(LAG)
    pl = RigidBody(position=(0, 0, -5.0))
    hold = Reference(np.array([0.0, 0.0, -5.0]), np.zeros(3), np.zeros(3))
    attack = np.array([2.0, -1.5, 1.0])  # m/s^2 at the command level, from t = 1 s
    errs = []
    for k in range(int(4.0 / 0.002)):
        t = k * 0.002
        s = pl.state
        if k % 10 == 0:
            x = np.r_[s.position, s.velocity]
            u = model.control(x, hold)
            a = lag.step(0.02, u) if k else (lag.reset(u) or u)
            if k == 0:
                est.reset(x)
            meas = None
            if use_attitude:
                acc, rate = attitude_accel(s.attitude, s.rates, a[2] + est.F_hat[2])
                meas = np.stack([acc - a, rate - lag.rate], axis=1)
            est.step(0.02 if k else 0.0, x, a, meas)
            errs.append((t, np.linalg.norm(est.F_hat - (attack if t >= 1.0 else 0))))
        f = attack if t >= 1.0 else np.zeros(3)
        pl.set_setpoint(Setpoint((0.0, 0.0, -5.0), (0, 0, 0), tuple(f)))
        pl.step(0.002)
    late = [e for t, e in errs if t > 2.5]
    assert max(late) < 0.05, max(late)
    settle = min(t for t, e in errs if t > 1.0 and all(e2 < 0.3 for t2, e2 in errs if t2 >= t)) - 1.0
    assert settle < (0.3 if use_attitude else 0.8), settle
