"""The lag-aware estimator on the rigid body, the plant whose attitude lag defeats the RAO."""

import numpy as np
import pytest
import scipy.linalg as sl

from mavguard.estimation.engine import Engine
from mavguard.estimation.lagaware import AxisModel, LagAwareDesign, attitude_accel, dare_filter
from mavguard.estimation.linalg import expm
from mavguard.estimation.model import Reference
from sitl_mock.dynamics import RigidBody, Setpoint

from .helpers import GAINS, RIGID_BODY


def test_attitude_gives_the_achieved_acceleration():
    rng = np.random.default_rng(7)
    pl = RigidBody(position=(0, 0, -5.0))
    for k in range(600):
        if k % 100 == 0:
            pl.set_setpoint(Setpoint(acceleration=tuple(rng.uniform(-4, 4, 3))))
        pl.step(0.002)
        s = pl.state
        ax, ay, _, _ = attitude_accel((*s.attitude, *s.rates), s.acceleration[2])
        np.testing.assert_allclose([ax, ay], s.acceleration[:2], atol=1e-9)


@pytest.mark.parametrize("dt,rows", [(0.02, 2), (0.02, 4), (0.1, 4)])
def test_steady_state_riccati_matches_scipy(dt, rows):
    ax = AxisModel(15.17, 0.648, 1.0, LagAwareDesign())
    C, R = ax.C[:rows], ax.R[:rows, :rows]
    phi, Q = expm(ax.M * dt), ax._Qd(dt)
    ref = sl.solve_discrete_are(phi.T, C.T, Q, R)
    np.testing.assert_allclose(dare_filter(phi, C, Q, R), ref, rtol=1e-6, atol=1e-9 * np.abs(ref).max())


@pytest.mark.parametrize("use_attitude", [True, False])
def test_estimate_follows_a_step_attack_through_the_lag(use_attitude):
    """The engine (monitor arm, so the vehicle keeps feeling the attack) against an
    acceleration attack injected at the command level of the rigid body."""
    cfg = RIGID_BODY.updated("telemetry", use_attitude=use_attitude).engine_config(GAINS, compensation="none")
    engine = Engine(cfg)
    pl = RigidBody(position=(0, 0, -5.0))
    hold = Reference(np.array([0.0, 0.0, -5.0]), np.zeros(3), np.zeros(3))
    attack = np.array([2.0, -1.5, 1.0])  # m/s^2 at the command level, from t = 1 s
    errs = []
    for k in range(int(4.0 / 0.002)):
        t = k * 0.002
        if k % 10 == 0:
            s = pl.state
            out = engine.step(t, s.position, s.velocity, hold, (*s.attitude, *s.rates) if use_attitude else None)
            errs.append((t, float(np.linalg.norm(out.F_hat - (attack if t >= 1.0 else 0)))))
        f = attack if t >= 1.0 else np.zeros(3)
        pl.set_setpoint(Setpoint((0.0, 0.0, -5.0), (0, 0, 0), tuple(f)))
        pl.step(0.002)
    late = [e for t, e in errs if t > 2.5]
    assert max(late) < 0.05, max(late)
    settle = min(t for t, e in errs if t > 1.0 and all(e2 < 0.3 for t2, e2 in errs if t2 >= t)) - 1.0
    assert settle < (0.3 if use_attitude else 0.8), settle
