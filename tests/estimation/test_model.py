"""The model of Eq. 5/7/16 against the mock's independent implementation of the same
autopilot, and the frame conventions."""

import math

import numpy as np
import pytest

from mavguard.estimation.linalg import Discretizer
from mavguard.estimation.model import Envelope, Reference, ResponseLag, VehicleModel, lag_model
from mavguard.identify import second_order_step
from sitl_mock.attacks import Bias
from sitl_mock.dynamics import GRAVITY, Params, PointMass, RigidBody, Setpoint, position_control
from sitl_mock.scenario import enu_to_ned, load_scenario

from .helpers import circle


def _random_setpoint(rng, fields):
    p = rng.uniform(-5, 5, 3) if "p" in fields else None
    v = rng.uniform(-2, 2, 3) if "v" in fields else None
    a = rng.uniform(-3, 3, 3) if "a" in fields else None
    return p, v, a


@pytest.mark.parametrize("fields", ["p", "pv", "pva", "v", "va", "a", ""])
def test_guard_and_mock_agree_on_eq5_for_every_field_combination(fields):
    rng = np.random.default_rng(3)
    model, params = VehicleModel(), Params()
    for _ in range(50):
        x = rng.uniform(-3, 3, 6)
        p, v, a = _random_setpoint(rng, fields)
        ours = model.control(x, Reference(p, v, a))
        theirs = position_control(Setpoint(p, v, a), x[:3], x[3:], params)
        np.testing.assert_allclose(ours, theirs, atol=1e-12)


@pytest.mark.parametrize("fields", ["p", "pv", "pva"])
def test_attack_effect_is_what_the_tampered_setpoint_does(fields):
    """Eq. 7 with consistent signs: F_a = kp delta + kv delta' + delta'' for the fields present.
    The paper prints +Kp delta + Kv delta' + delta'' with Kp = -diag(kp): the wrong sign."""
    rng = np.random.default_rng(4)
    model = VehicleModel()
    attack = Bias(varpi=(0.5, 0.6, 0.3), delta_inf=(5.0, -4.0, 3.0), onset=0.0)
    for t in rng.uniform(0.0, 10.0, 20):
        x = rng.uniform(-2, 2, 6)
        p, v, a = _random_setpoint(rng, fields)
        sp = Setpoint(p, v, a)
        tampered = attack.tamper(sp, t)
        diff = (model.control(x, Reference(tampered.position, tampered.velocity, tampered.acceleration))
                - model.control(x, Reference(p, v, a)))
        d, dd, ddd = attack.at(t)
        np.testing.assert_allclose(model.attack_effect(Reference(p, v, a), d, dd, ddd), diff, atol=1e-9)
        paper = -model.kp * np.array(d) - (model.kv * np.array(dd) if "v" in fields else 0)
        if np.linalg.norm(diff) > 1e-6:
            assert not np.allclose(paper + (np.array(ddd) if "a" in fields else 0), diff)


def test_enu_to_ned_is_a_rotation_and_scenarios_convert_at_load():
    R = np.array([enu_to_ned(e) for e in np.eye(3)]).T
    np.testing.assert_allclose(R @ R.T, np.eye(3))
    assert np.linalg.det(R) == pytest.approx(1.0)
    sc = load_scenario("paper-bias")  # written in the paper's z-up frame
    p0, v0, a0 = sc.trajectory.at(0.0)
    np.testing.assert_allclose(p0, circle(0.0)[0], atol=1e-12)  # 1 m up is z = -1 in NED
    for t in (0.3, 2.0, 7.7):
        for got, want in zip(sc.trajectory.at(t), circle(t)):
            np.testing.assert_allclose(got, want, atol=1e-12)
    assert sc.attack.delta_inf == (5.0, 5.0, -5.0)  # [5, 5, 5] up -> z = -5 down
    assert sc.attack.varpi == (0.6, 0.5, 0.0)  # x and y swap
    assert sc.disturbances.windows[0].value == (0.3, 0.5, -0.4)


@pytest.mark.parametrize("cls", [PointMass, RigidBody])
def test_gravity_is_plus_z_and_the_plant_hovers_on_its_setpoint(cls):
    pl = cls(position=(0.0, 0.0, -1.0))
    pl.set_setpoint(Setpoint(position=(0.0, 0.0, -1.0)))
    for _ in range(2000):
        pl.step(0.002)
    np.testing.assert_allclose(pl.state.position, (0.0, 0.0, -1.0), atol=1e-6)
    if cls is RigidBody:
        assert pl.state.thrust == pytest.approx(Params().mass * GRAVITY, rel=1e-6)


def test_lag_model_reproduces_the_second_order_step_response():
    lag = ResponseLag((15.0, 10.0, 0.0), (0.65, 0.9, 0.7))
    axes, M, N, C, D = lag_model(lag)
    assert axes == [0, 1]
    phi, g0, g1 = Discretizer(M, N)(0.005)
    u = np.array([1.0, 2.0, 3.0])
    s = np.zeros(M.shape[0])
    t, out = [], []
    for k in range(1, 200):
        s = phi @ s + g0 @ u  # a held step: first-order hold with equal ends
        out.append(C @ s + D @ u)
        t.append(k * 0.005)
    out, t = np.array(out), np.array(t)
    np.testing.assert_allclose(out[:, 0], second_order_step(t, 15.0, 0.65), atol=1e-12)
    np.testing.assert_allclose(out[:, 1] / 2.0, second_order_step(t, 10.0, 0.9), atol=1e-12)
    np.testing.assert_allclose(out[:, 2], 3.0)  # no lag on z


def test_envelope_clips_like_the_autopilot_tilt_limit():
    env = Envelope(math.radians(45.0))
    a = env.clip(np.array([30.0, -40.0, 0.0]))
    assert math.hypot(a[0], a[1]) == pytest.approx(GRAVITY * math.tan(math.radians(45.0)))
    assert a[0] / a[1] == pytest.approx(30.0 / -40.0)
    np.testing.assert_allclose(env.clip(np.array([1.0, 2.0, 0.5])), [1.0, 2.0, 0.5])
