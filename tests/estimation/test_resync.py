"""(15.7): PX4's integrator from the vehicle's own report of one controller run.

The mock's PX4 controller (written from PX4's sources) flies a velocity jump that
saturates its thrust; at a run in the middle of it its velocity and acceleration
setpoints (what POSITION_TARGET_LOCAL_NED carries) give back the integrator it held
before that run's update, on the 50 Hz telemetry around the report.  No engine, no
flight: the loop's functions on the controller's own numbers.
"""

from __future__ import annotations

import numpy as np

from mavguard.estimation.velloop import VelocityLoop
from sitl_mock.dynamics import Setpoint, make_plant

from .test_velloop import _px4_model


def test_the_integrator_from_one_report_of_the_controller():
    plant = make_plant("px4", None, position=(0.0, 0.0, -5.0), yaw=0.0)
    ctl = plant.controller
    model = _px4_model(ctl.param_values())
    loop = VelocityLoop.of(model, model.kd_lp)
    plant.set_setpoint(Setpoint(position=(0.0, 0.0, -5.0)))
    dt, trk, seen = 0.002, None, 0
    for k in range(1, 1500):
        if k == 250:
            plant.set_setpoint(Setpoint(velocity=(2.8, -4.7, -1.5)))  # a jump: tilt and thrust saturate
        st = plant.state
        x_run = (tuple(st.position), tuple(st.velocity))
        I_before = np.array(ctl.velocity_integral)
        plant.step(dt)
        cmd = plant.command
        if k % 10 == 0:  # a telemetry sample (50 Hz) at the run's state
            trk = loop.tracked(trk, k * dt, *x_run, max_gap=1.0)
        if k % 10 == 9 and k > 260 and trk is not None:  # a report 2 ms before the next sample
            nxt = plant.state  # the next sample's state (the report's run was the step before)
            t_e, t = k * dt, (k + 1) * dt
            I, x_e, vd_e, t_s, vd = loop.from_report(trk, t_e, cmd.velocity_setpoint, cmd.accel_demand,
                                                      np.zeros(3), t, nxt.position, nxt.velocity, 1.0)
            # what is left: the 50 Hz interpolation of the velocity and of the D filter
            assert np.all(np.abs(I - I_before) < 0.05), (k, I, I_before)
            seen += 1
    assert seen > 50


def test_a_report_not_before_the_sample_or_with_nothing_tracked():
    plant = make_plant("px4", None, position=(0.0, 0.0, -5.0), yaw=0.0)
    model = _px4_model(plant.controller.param_values())
    loop = VelocityLoop.of(model, model.kd_lp)
    loop.I = np.array((0.1, 0.2, 0.3))
    nan = float("nan")
    for trk in (None, (0.98, np.zeros(6), np.zeros(3))):
        # a report stamped at or after the sample: taken at the sample, no interpolation
        I, x_e, vd_e, t_s, vd = loop.from_report(trk, 1.0, (1.0, 0.0, 0.0), (0.5, 0.0, 0.2), np.zeros(3), 1.0,
                                                  (0.0, 0.0, -5.0), (0.5, 0.0, 0.0), 1.0)
        assert t_s == 1.0 and np.allclose(I, (0.5 - model.kv[0] * 0.5, 0.0, 0.2))
    # an acceleration-only report: no horizontal loop (reset), the vertical I held
    I, *_ = loop.from_report(None, 1.0, (nan, nan, nan), (1.0, 0.0, 0.0), np.zeros(3), 1.0,
                             (0.0, 0.0, -5.0), (0.0, 0.0, 0.0), 1.0)
    assert np.allclose(I, (0.0, 0.0, 0.3))
