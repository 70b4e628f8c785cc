"""The guard's model of PX4's velocity loop (mavguard/estimation/velloop.py, docs/theory.md
section 15) against the mock's PX4 controller (sitl_mock/px4.py), two implementations
written from PX4's PositionControl.cpp that share no code."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mavguard.estimation.model import ControlTerms, Reference, VehicleModel
from mavguard.estimation.velloop import VelocityLoop, constrain_xy
from sitl_mock import px4 as mock_px4
from sitl_mock.dynamics import Setpoint, make_plant


def _px4_model(g) -> VehicleModel:
    xy, z = g["MPC_XY_VEL_P_ACC"], g["MPC_Z_VEL_P_ACC"]
    return VehicleModel(kp=[g["MPC_XY_P"] * xy] * 2 + [g["MPC_Z_P"] * z], kv=[xy, xy, z], structure="px4",
                        ki=[g["MPC_XY_VEL_I_ACC"]] * 2 + [g["MPC_Z_VEL_I_ACC"]],
                        kd=[g["MPC_XY_VEL_D_ACC"]] * 2 + [g["MPC_Z_VEL_D_ACC"]],
                        vel_max=[g["MPC_XY_VEL_MAX"], g["MPC_Z_VEL_MAX_UP"], g["MPC_Z_VEL_MAX_DN"]],
                        kd_lp=g["MPC_VELD_LP"])


def _fly(setpoints, seconds: float):
    """The mock's PX4 x500 flying ``setpoints(t)``; every 20 ms (50 Hz telemetry) the
    guard's loop is stepped on the true state: the largest |c_guard - c_vehicle| per axis
    and the largest |c_vehicle| (c = I - kd v'_f, the vehicle's own integrator and
    filtered velocity derivative)."""
    plant = make_plant("px4", None, position=(0.0, 0.0, -5.0), yaw=0.0)
    ctl = plant.controller
    model = _px4_model(ctl.param_values())
    loop, terms = VelocityLoop.of(model, model.kd_lp), ControlTerms(model.kp, model.kv)
    dt, k, cur, started = 0.002, 0, None, False
    err, size = np.zeros(3), np.zeros(3)
    while k * dt < seconds:
        sp = setpoints(k * dt)
        if sp is not cur:
            plant.set_setpoint(sp)
            cur = sp
        plant.step(dt)
        k += 1
        if k % 10:
            continue
        st = plant.state
        x = np.array(list(st.position) + list(st.velocity))
        tr = terms.of(Reference(sp.position, sp.velocity, sp.acceleration))
        if not started:
            loop.start(x, tr)
            started = True
            continue
        c = loop.step(0.02, x, tr)
        c_vehicle = np.array(ctl.velocity_integral) - loop.kd * np.array(ctl._vel_dot)
        err = np.maximum(err, np.abs(c - c_vehicle))
        size = np.maximum(size, np.abs(c_vehicle))
    return err, size


HOLD = Setpoint(position=(0.0, 0.0, -5.0))


@pytest.mark.parametrize("name, setpoints", [
    ("3 m step", lambda t: HOLD if t < 1.0 else Setpoint(position=(3.0, 0.0, -5.0))),
    ("velocity dash and stop", lambda t: HOLD if t < 1.0 else (
        Setpoint(velocity=(2.0, 1.0, 0.0)) if t < 5.0 else Setpoint(velocity=(0.0, 0.0, 0.0)))),
    ("climb", lambda t: HOLD if t < 1.0 else Setpoint(position=(0.0, 0.0, -7.0))),
])
def test_the_loop_follows_the_vehicles_integrator_and_derivative(name, setpoints):
    err, size = _fly(setpoints, 8.0)
    # the vehicle's own terms reach tens of cm/s^2; the guard's, from 50 Hz samples of
    # the state, follow them to within what the 500 Hz loop's discretisation leaves
    assert size.max() > 0.05, (name, size)
    assert err.max() < 0.05 and err.max() < 0.5 * size.max(), (name, err, size)


def test_paper_and_loopless_vehicles_have_no_loop():
    assert VelocityLoop.of(VehicleModel()) is None
    assert VelocityLoop.of(VehicleModel(structure="px4")) is None  # no I, no D, no limit: Eq. 5
    assert VelocityLoop.of(VehicleModel(structure="px4", ki=[0.4, 0.4, 2.0])) is not None
    assert VelocityLoop.of(VehicleModel(structure="ardupilot", ki=[0.4, 0.4, 2.0])) is None


def test_constrain_xy_agrees_with_the_mocks():
    rng = np.random.default_rng(7)
    for _ in range(2000):
        v0 = rng.normal(0.0, 6.0, 2) * (rng.random() > 0.1)
        v1 = rng.normal(0.0, 6.0, 2) * (rng.random() > 0.1)
        vmax = float(rng.uniform(0.5, 12.0))
        a = constrain_xy(v0[0], v0[1], v1[0], v1[1], vmax)
        b = mock_px4._constrain_xy(tuple(v0), tuple(v1), vmax)
        assert np.allclose(a, b, atol=1e-12), (v0, v1, vmax, a, b)
        assert math.hypot(*a) <= vmax * (1 + 1e-12) or math.hypot(*(v0 + v1)) <= vmax


def test_the_descent_limit_cuts_the_command():
    m = VehicleModel(kp=[1.71, 1.71, 4.0], kv=[1.8, 1.8, 4.0], structure="px4", vel_max=[12.0, 3.0, 1.5])
    loop, terms = VelocityLoop.of(m), ControlTerms(m.kp, m.kv)
    x = np.array([0.0, 0.0, -5.0, 0.0, 0.0, 0.0])
    # a 2 m descent: v_sp,z = 1.0 x 2 = 2 m/s, limited to MPC_Z_VEL_MAX_DN 1.5
    lim = loop.limit(x, terms.of(Reference(position=(0.0, 0.0, -3.0))))
    assert lim is not None and np.allclose(lim, [0.0, 0.0, 4.0 * (1.5 - 2.0)])
    assert loop.limit(x, terms.of(Reference(position=(1.0, 0.0, -5.5)))) is None


def test_an_engine_with_the_loop_steps_and_feeds_it_to_its_command():
    from mavguard.config import GuardConfig
    from mavguard.estimation.engine import Engine
    from mavguard.estimation.gains import load_gains
    from mavguard.paths import shipped

    cfg = GuardConfig.load(str(shipped("guard.toml")))
    gains = load_gains(shipped("gains/default.json"))
    ec = cfg.engine_config(gains, compensation="none")
    model = VehicleModel(kp=[1.71, 1.71, 4.0], kv=[1.8, 1.8, 4.0], structure="px4", ki=[0.4, 0.4, 2.0],
                         kd=[0.2, 0.2, 0.0], vel_max=[12.0, 3.0, 1.5], lag=ec.model.lag)
    from dataclasses import replace
    eng = Engine(replace(ec, model=model))
    assert eng.loop is not None
    ref = Reference(position=(1.0, 0.0, -5.0))
    x = np.array([0.0, 0.0, -5.0, 0.0, 0.0, 0.0])
    for k in range(200):
        t = 0.02 * k
        x = x + 0.02 * np.array([x[3], x[4], x[5], 0.5, 0.0, -0.3 if k < 20 else 0.0])
        eng.step(t, x[:3], x[3:], ref)
    assert abs(eng.loop.I[0]) > 0.01 and abs(eng.loop.vd[0] - 0.5) < 0.01  # the loop ran on the samples
    # the command is Eq. 5 plus the loop's terms, through (15.4)
    tr = eng.terms.of(ref)
    u = eng._command(x, tr, eng.loop.c)
    from mavguard.estimation.model import control
    a = control(x, tr) + eng.loop.c
    assert np.allclose(u, [a[0] * (9.80665 - a[2]) / 9.80665, a[1] * (9.80665 - a[2]) / 9.80665, a[2]])


def _px4_engine():
    from dataclasses import replace

    from mavguard.config import GuardConfig
    from mavguard.estimation.engine import Engine
    from mavguard.estimation.gains import load_gains
    from mavguard.paths import shipped

    cfg = GuardConfig.load(str(shipped("guard.toml")))
    ec = cfg.engine_config(load_gains(shipped("gains/default.json")), compensation="none")
    model = VehicleModel(kp=[1.71, 1.71, 4.0], kv=[1.8, 1.8, 4.0], structure="px4", ki=[0.4, 0.4, 2.0],
                         kd=[0.2, 0.2, 0.0], vel_max=[12.0, 3.0, 1.5], lag=ec.model.lag)
    return lambda: Engine(replace(ec, model=model))


def _coasting_calls():
    """A PX4 vehicle flying to a setpoint 2 m away; the GCS's stream stops for 1.5 s (the
    guard coasts, then restarts its estimator) and resumes."""
    from mavguard.estimation.calllog import COAST

    ref = Reference(position=(2.0, 0.0, -5.0))
    x = np.array([0.0, 0.0, -5.0, 0.0, 0.0, 0.0])
    calls = []
    for k in range(300):
        t = 0.02 * k
        acc = 1.71 * (2.0 - x[0]) - 1.8 * x[3]
        x = x + 0.02 * np.array([x[3], x[4], x[5], acc, 0.0, 0.0])
        p, v = tuple(float(c) for c in x[:3]), tuple(float(c) for c in x[3:])
        if 100 <= k < 175:
            calls.append((COAST, t, p, v))
        else:
            if k == 175:
                calls.append(None)  # the estimator starts again
            calls.append((t, p, v, ref, None))
    return calls


def test_a_pause_coasts_the_integrator_and_the_batch_path_makes_the_same_calls():
    from mavguard.estimation.calllog import CallLog

    make = _px4_engine()
    calls = _coasting_calls()
    log = CallLog.from_calls(calls)
    assert log.to_calls() == calls  # the list form, to the bit
    live = make()
    outs = []
    for c in calls:
        if c is None:
            live.restart()
        elif c[0] == "coast":
            live.coast(*c[1:])
        else:
            outs.append(live.step(*c))
    # the integrator went on integrating through the pause
    paused = make()
    for c in calls[:100]:
        paused.step(*c)
    assert abs(live.loop.I[0] - paused.loop.I[0]) > 0.05
    batch = make().run_log(log)
    assert np.allclose(batch.F_hat, np.array([o.F_hat for o in outs]), atol=1e-9, rtol=0)
    assert list(batch.flag) == [o.flag for o in outs]


def _ramp_drift(pieces: bool, rate: float = 19.0, phase: float = 0.013, speed: float = 1.0, seconds: float = 8.0):
    """The mock's PX4 following a position ramp (1 s of hover, then ``speed`` m/s for 4 s,
    then a hold) whose setpoints come at ``rate`` Hz, off the 50 Hz telemetry grid; the
    guard's loop stepped at 50 Hz on the true state, given each setpoint with the time it
    arrived (``pieces``, 15.3a) or the one sent before the step's middle for the whole
    step.  Returns the largest |I_guard - I_vehicle| on x."""
    plant = make_plant("px4", None, position=(0.0, 0.0, -5.0), yaw=0.0)
    ctl = plant.controller
    model = _px4_model(ctl.param_values())
    loop, terms = VelocityLoop.of(model, model.kd_lp), ControlTerms(model.kp, model.kv)
    of = lambda s: terms.of(Reference(s.position, s.velocity, s.acceleration))  # noqa: E731
    dt, k, sent, nxt, last, worst = 0.002, 0, [], phase, None, 0.0
    while k * dt < seconds:
        t = k * dt
        if t >= nxt - 1e-9:
            tt = max(0.0, t - 1.0)
            sp = Setpoint(position=(speed * min(tt, 4.0), 0.0, -5.0),
                          velocity=(speed if 0.0 < tt < 4.0 else 0.0, 0.0, 0.0), acceleration=(0.0, 0.0, 0.0))
            plant.set_setpoint(sp)
            sent.append((t, sp))
            nxt += 1.0 / rate
        plant.step(dt)
        k += 1
        if k % 10:
            continue
        ts = k * dt
        st = plant.state
        x = np.array(list(st.position) + list(st.velocity))
        if last is None:
            loop.start(x, of(sent[-1][1]))
        elif pieces:
            before = [s for (u, s) in sent if u <= last + 1e-9][-1]
            changes = [((u - last) / (ts - last), of(s)) for (u, s) in sent if last + 1e-9 < u < ts - 1e-9]
            loop.step(ts - last, x, of(before), changes)
        else:
            mid = last + 0.5 * (ts - last)
            loop.step(ts - last, x, of([s for (u, s) in sent if u <= mid][-1]))
        last = ts
        worst = max(worst, abs(loop.I[0] - ctl.velocity_integral[0]))
    return worst


# two of the three in the full suite only: the quick loop stays under a minute
@pytest.mark.parametrize("rate, phase", [(19.0, 0.013), pytest.param(23.0, 0.007, marks=pytest.mark.slow),
                                         pytest.param(37.0, 0.011, marks=pytest.mark.slow)])
def test_the_integrator_takes_each_setpoint_from_its_arrival(rate, phase):
    """15.3a: a setpoint that arrives within a step is integrated from its arrival.  The
    step's middle rule (the observers') leaves the integrator half a step of each change
    short on average, which a moving setpoint accumulates into a drift."""
    with_pieces = _ramp_drift(True, rate, phase)
    middle = _ramp_drift(False, rate, phase)
    assert with_pieces < 0.005
    assert middle > 2.0 * with_pieces
