"""ArduCopter GUIDED's shaped target (mavguard/estimation/apshaping.py, docs/theory.md section 16)
against the mock's ArduCopter (sitl_mock/arducopter/, written separately from ArduPilot's
sources): the mock flies its rigid body at 500 Hz; the guard's shaper is stepped at 50 Hz
on the same setpoint and the flown state, and its target (pos_target, vel_desired,
accel_desired) is compared with the mock's at every sample.

The bound: the two step the same continuous-time shaping at different rates (the guard
at ArduCopter's 400 Hz, the mock at 500 Hz).  The jerk limit moves the acceleration by
j dt a step, so one step's difference in when a phase of the path switches is
j (1/400 - 1/500) = 5 m/s^3 x 0.5 ms = 2.5e-3 m/s^2 on the acceleration, less on the
velocity and the position it integrates into; measured: 1.2e-3 m/s^2, 6e-4 m/s, 6e-4 m.
The test bound is 5e-3 (m, m/s, m/s^2), twice the one-step difference.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from mavguard import vehicle_params as vp
from mavguard.estimation import apshaping as aps
from mavguard.estimation.apshaping import GuidedShaper
from mavguard.estimation.model import Reference, VehicleModel
from sitl_mock import arducopter as mock
from sitl_mock.dynamics import Setpoint, make_plant

BOUND = 5e-3
RATE = 50.0
START = (0.0, 0.0, -5.0)


def stock_model(**over) -> VehicleModel:
    vals = {k: v[0] for k, v in mock.PARAMS.items()}
    vals.update(over)
    mv = vp.model_values("ardupilot", vals)
    return VehicleModel(kp=mv["kp"], kv=mv["kv"], ki=mv["ki"], structure="ardupilot", vel_max=mv["vel_max"],
                        accel_max_xy=mv["accel_max_xy"], jerk_max_xy=mv["jerk_max_xy"],
                        accel_max_z=mv["accel_max_z"], jerk_max_z=mv["jerk_max_z"])


def fly(sp: Setpoint, ref: Reference, seconds: float):
    """The mock hovering at START, then ``sp``; the guard's shaper on ``ref``.  Returns the
    largest difference of the targets (position, velocity, acceleration) and the largest
    size of the mock's target acceleration."""
    pl = make_plant("arducopter", position=START)
    pl.set_setpoint(Setpoint(position=START))
    pl.advance(2.0, 0.002)
    sh = GuidedShaper.of(stock_model())
    st = pl.state
    x_prev = np.r_[st.position, st.velocity]
    sh.start(x_prev, Reference(position=START))
    pl.set_setpoint(sp)
    worst, peak = np.zeros(3), 0.0
    for _ in range(int(seconds * RATE)):
        pl.advance(1.0 / RATE, 0.002)
        st = pl.state
        x = np.r_[st.position, st.velocity]
        sh.advance(1.0 / RATE, ref, x_prev, x)
        x_prev = x
        tg, mine = pl.controller.target, sh.target()
        for i, key in enumerate(("position", "velocity", "acceleration")):
            worst[i] = max(worst[i], float(np.max(np.abs(np.asarray(tg[key]) - mine[i]))))
        peak = max(peak, float(np.max(np.abs(tg["acceleration"]))))
    return worst, peak


def test_position_step_target_agrees_with_the_mock():
    p = (4.0, 0.0, -6.0)  # 4 m north and 1 m up: input_pos_xyz with kinematic_limit
    worst, peak = fly(Setpoint(position=p), Reference(position=p), 8.0)
    assert peak == pytest.approx(2.5, abs=0.01)  # WPNAV_ACCEL: the path is the shaped one
    assert np.all(worst < BOUND), worst


def test_velocity_command_target_agrees_with_the_mock():
    v = (3.0, 1.0, 0.0)
    worst, peak = fly(Setpoint(velocity=v), Reference(velocity=v), 6.0)
    assert peak > 2.0
    assert np.all(worst < BOUND), worst


def test_only_ardupilot_with_its_limits_has_the_shaping():
    assert GuidedShaper.of(VehicleModel()) is None
    assert GuidedShaper.of(VehicleModel(structure="ardupilot")) is None  # no limits reported
    assert GuidedShaper.of(stock_model()) is not None


def test_submodes_follow_gcs_mavlink():
    p, v, a = np.zeros(3), np.ones(3), np.ones(3)
    assert aps.submode(Reference(position=p)) == aps.POS
    assert aps.submode(Reference(position=p, velocity=v)) == aps.PVA
    assert aps.submode(Reference(position=p, velocity=v, acceleration=a)) == aps.PVA
    assert aps.submode(Reference(velocity=v)) == aps.VA
    assert aps.submode(Reference(acceleration=a)) == aps.ACC
    assert aps.submode(Reference(position=p, acceleration=a)) == aps.VA  # rejected: init(true)
    assert aps.submode(Reference()) == aps.VA


def test_sqrt_controller_matches_the_mock_and_correction_is_its_nonlinear_part():
    rng = np.random.default_rng(0)
    for e, p, d in rng.uniform([-30, 0.2, 0.5], [30, 3, 5], (500, 3)):
        assert aps.sqrt_controller(e, p, d, 0.0025) == pytest.approx(mock.sqrt_controller(e, p, d, 0.0025))
        assert aps.inv_sqrt_controller(e, p, d) == pytest.approx(mock.inv_sqrt_controller(e, p, d))
    sh = GuidedShaper.of(stock_model())
    terms = (None, np.array([1.0, 0.0, -0.5]))
    assert sh.correction(np.zeros(6), terms) is None  # inside the linear range (2.5 m, 1 m)
    far = sh.correction(np.zeros(6), (None, np.array([5.0, 0.0, 0.0])))
    # v = sqrt(2 a (e - a / (2 P^2))) = sqrt(5 (5 - 1.25)), less the linear P e = 5, times kv = 2
    assert far[0] == pytest.approx(2.0 * (math.sqrt(5.0 * 3.75) - 5.0))


def test_a_new_submode_starts_at_the_state_with_the_measured_acceleration_and_integrates_I():
    sh = GuidedShaper.of(stock_model())
    x0 = np.array([1.0, 2.0, -5.0, 1.5, 0.0, -0.2])
    sh.start(x0, Reference(position=x0[:3]))
    x1 = x0 + np.array([0.03, 0.0, -0.004, -0.04, 0.0, 0.01])  # 20 ms decelerating at 2 m/s^2
    sh.advance(0.02, Reference(velocity=np.zeros(3)), x0, x1)  # Pos -> VelAccel: init_xy/z_controller
    p, v, a = sh.start_ref.position, sh.start_ref.velocity, sh.start_ref.acceleration
    assert np.allclose(p, x0[:3]) and np.allclose(v, x0[3:])
    assert a[:2] == pytest.approx([0.0, 0.0]) and a[2] == pytest.approx(0.5)  # z: measured, x, y: zero
    # the horizontal integrator takes the acceleration of the lean (measured), then I' = ki e
    assert sh.start_c == pytest.approx([-2.0, 0.0, 0.0])
    e = sh.velocity_error(x1)
    assert sh.c[:2] == pytest.approx(np.array([-2.0, 0.0]) + 1.0 * 0.01 * e[:2])  # PSC_VELXY_I = 1
