"""The PX4 v1.14 controller of the mock vehicle (sitl_mock.px4) and the FlightController refactor."""

from __future__ import annotations

import math

import pytest

from sitl_mock.controller import controller_class
from sitl_mock.dynamics import PaperController
from sitl_mock.dynamics import GRAVITY, Params, RigidBody, Setpoint, make_plant
from sitl_mock.px4 import AIRFRAME, Px4Controller
from sitl_mock.vehicle import STEP_US, Vehicle, VehicleConfig

DT = STEP_US * 1e-6


def hover_plant(z=-10.0, **params):
    pl = make_plant("px4", position=(0.0, 0.0, z), controller_params=params or None)
    pl.set_setpoint(Setpoint((0.0, 0.0, z)))
    return pl


def tilt_deg(att):
    return math.degrees(math.acos(math.cos(att[0]) * math.cos(att[1])))


# -- the refactor ---------------------------------------------------------------------

def test_paper_controller_is_bit_identical_to_the_old_rigid_body():
    # Numbers printed by the rigid body before the controller was split out of it
    # (dynamics.RigidBody.step with Eq. 5 / Eq. 3 / the attitude law inline).
    pl = RigidBody(position=(0.0, 0.0, -5.0), yaw=0.3)
    assert isinstance(pl.controller, PaperController)
    pl.set_setpoint(Setpoint((3.0, -2.0, -6.0), (0.5, 0.0, 0.0), (0.0, 0.1, 0.0), yaw=0.7))
    pl.set_disturbance((0.5, -0.3, 0.2))
    for _ in range(1000):
        pl.step(DT)
    s = pl.state
    assert s.position == (2.9296867034887257, -1.609290501339682, -5.539198646855877)
    assert s.velocity == (0.6332287939254062, -0.3209418071102251, -0.1870777282936231)
    assert s.attitude == (0.07484250699755032, 0.03135013840774681, 0.6997065941848875)
    assert s.rates == (-0.08813707250837882, -0.04478666926280078, 0.005119259054037941)
    assert s.thrust == 10.97641427863682
    pl2 = RigidBody(Params(max_tilt=None, max_accel=3.0), position=(0.0, 0.0, -5.0))
    pl2.set_setpoint(Setpoint(velocity=(4.0, 1.0, -1.0)))
    for _ in range(500):
        pl2.step(DT)
    s = pl2.state
    assert s.position == (1.1159466072744446, 0.2773457581390623, -5.936221256255951)
    assert s.attitude == (0.0710180189384751, -0.2885322615517477, 4.7923717061415516e-05)
    assert s.thrust == 11.496265226875186


def test_make_plant_names_and_the_unavailable_controller_error():
    assert isinstance(make_plant("paper").controller, PaperController)
    assert isinstance(make_plant("rigid-body").controller, PaperController)
    px = make_plant("px4")
    assert isinstance(px.controller, Px4Controller)
    assert px.params.mass == AIRFRAME.mass == 2.0  # the body is the controller's airframe
    with pytest.raises(ValueError, match="unknown plant"):
        make_plant("iris")
    with pytest.raises(ValueError, match="unknown flight controller"):
        controller_class("betaflight")


# -- hover and thrust -------------------------------------------------------------------

def test_hover_thrust_holds_altitude():
    pl = hover_plant()
    pl.advance(5.0, DT)
    assert abs(pl.state.position[2] + 10.0) < 1e-9
    assert pl.command.thrust_normalised == pytest.approx(0.5, abs=1e-12)
    assert pl.command.thrust == pytest.approx(AIRFRAME.mass * GRAVITY, rel=1e-12)


@pytest.mark.slow  # a long in-process flight: the full suite runs it, the quick loop stays under a minute
def test_wrong_hover_thrust_is_taken_up_by_the_z_integrator():
    pl = hover_plant(MPC_THR_HOVER=0.4)  # the airframe needs 0.5
    pl.advance(3.0, DT)
    sag = pl.state.position[2] + 10.0
    assert sag > 0.05  # it sank first
    pl.advance(20.0, DT)
    assert abs(pl.state.position[2] + 10.0) < 0.01
    # thrust = (a_z h / g - h): 0.5 needs a_z = -g (0.5 / 0.4 - 1) from the integrator
    assert pl.controller.velocity_integral[2] == pytest.approx(-GRAVITY * 0.25, rel=1e-3)


# -- position step: velocity and tilt limits ------------------------------------------------

@pytest.mark.slow  # a long in-process flight: the full suite runs it, the quick loop stays under a minute
def test_position_step_saturates_velocity_and_tilt_and_settles():
    # 10 m with MPC_XY_P 0.95 asks 9.5 m/s: MPC_XY_VEL_MAX 8 clips it, and the velocity
    # loop's 1.8 x 8 = 14.4 m/s^2 asks more tilt than MPC_TILTMAX_AIR's g tan(45) = 9.8.
    pl = hover_plant(MPC_XY_VEL_MAX=8.0)
    pl.set_setpoint(Setpoint((10.0, 0.0, -10.0), yaw=0.0))
    vsp_max = speed_max = tilt_max = target_tilt_max = 0.0
    for _ in range(int(25.0 / DT)):
        pl.step(DT)
        s, c = pl.state, pl.command
        vsp_max = max(vsp_max, math.hypot(*c.velocity_setpoint[:2]))
        speed_max = max(speed_max, math.hypot(*s.velocity[:2]))
        tilt_max = max(tilt_max, tilt_deg(s.attitude))
        target_tilt_max = max(target_tilt_max, tilt_deg(c.attitude_target))
    assert vsp_max == pytest.approx(8.0, abs=1e-9)  # MPC_XY_VEL_MAX clips the setpoint
    assert target_tilt_max == pytest.approx(45.0, abs=1e-6)  # limitTilt
    assert 44.0 < tilt_max < 47.0  # the body follows within its attitude loop's overshoot
    # 10 m is too short to reach 8 m/s at 45 degrees of tilt and stop again
    assert 6.0 < speed_max < 8.0
    assert abs(pl.state.position[0] - 10.0) < 0.1
    assert math.hypot(*pl.state.velocity) < 0.05


def test_default_horizontal_velocity_limit_is_12():
    pl = hover_plant()
    pl.set_setpoint(Setpoint((20.0, 0.0, -10.0)))
    pl.step(DT)
    assert pl.command.velocity_setpoint[0] == pytest.approx(12.0)  # 0.95 x 20 = 19, clipped


def test_vertical_velocity_limits_up_and_down():
    pl = hover_plant()
    pl.set_setpoint(Setpoint((0.0, 0.0, -30.0)))
    pl.step(DT)
    assert pl.command.velocity_setpoint[2] == pytest.approx(-3.0)  # MPC_Z_VEL_MAX_UP
    pl.set_setpoint(Setpoint((0.0, 0.0, 10.0)))
    pl.step(DT)
    assert pl.command.velocity_setpoint[2] == pytest.approx(1.5)  # MPC_Z_VEL_MAX_DN


# -- velocity tracking with the integrator ---------------------------------------------------

@pytest.mark.parametrize("i_gain, steady", [(0.4, 0.0), (0.0, -1.0 / 1.8)])
@pytest.mark.slow  # a long in-process flight: the full suite runs it, the quick loop stays under a minute
def test_velocity_setpoint_tracked_under_constant_disturbance(i_gain, steady):
    pl = hover_plant(MPC_XY_VEL_I_ACC=i_gain)
    pl.set_setpoint(Setpoint(velocity=(2.0, 0.0, 0.0), yaw=0.0))
    pl.set_disturbance((5.0, 0.0, 0.0))  # D_v dd: 0.2 x 5 = 1 m/s^2 along x
    pl.advance(40.0, DT)
    err = 2.0 - pl.state.velocity[0]
    # with the integrator the error goes to zero, without it the push leaves -dd / P
    assert err == pytest.approx(steady, abs=2e-3)
    if i_gain:
        assert pl.controller.velocity_integral[0] == pytest.approx(-1.0, abs=1e-2)


# -- each type_mask combination (PX4: NaN for an absent field) -------------------------------

def first_command(sp, position=(0.0, 0.0, -10.0), velocity=(0.0, 0.0, 0.0)):
    pl = make_plant("px4", position=position, velocity=velocity)
    pl.set_setpoint(sp)
    pl.step(DT)
    return pl.command


def test_position_only_runs_the_position_and_velocity_loops():
    c = first_command(Setpoint((2.0, -1.0, -11.0)))
    assert c.velocity_setpoint == pytest.approx((0.95 * 2.0, -0.95 * 1.0, -1.0))
    # from rest, the velocity loop's P gives the acceleration demand
    assert c.accel_demand[0] == pytest.approx(1.8 * 1.9)
    assert c.accel_demand[2] == pytest.approx(4.0 * -1.0)


def test_velocity_only_has_no_position_loop():
    c = first_command(Setpoint(velocity=(1.0, 0.5, -0.5)), position=(7.0, 7.0, -10.0))
    assert c.velocity_setpoint == pytest.approx((1.0, 0.5, -0.5))
    assert c.accel_demand == pytest.approx((1.8, 0.9, -2.0))


def test_position_plus_velocity_adds_the_feed_forward():
    c = first_command(Setpoint((1.0, 0.0, -10.0), (0.5, 0.0, 0.0)))
    assert c.velocity_setpoint == pytest.approx((0.95 + 0.5, 0.0, 0.0))


def test_position_velocity_acceleration_adds_the_acceleration_feed_forward():
    base = first_command(Setpoint((1.0, 0.0, -10.0), (0.5, 0.0, 0.0)))
    ff = first_command(Setpoint((1.0, 0.0, -10.0), (0.5, 0.0, 0.0), (0.3, -0.2, 0.1)))
    assert ff.accel_demand == pytest.approx((base.accel_demand[0] + 0.3, base.accel_demand[1] - 0.2,
                                             base.accel_demand[2] + 0.1))


def test_acceleration_only_is_open_loop_and_resets_the_xy_integrator():
    pl = hover_plant()
    pl.set_disturbance((5.0, 5.0, 0.0))
    pl.advance(2.0, DT)
    assert abs(pl.controller.velocity_integral[0]) > 0.1
    pl.set_setpoint(Setpoint(acceleration=(1.0, 0.0, 0.0)))
    pl.step(DT)
    assert pl.command.velocity_setpoint is None
    assert pl.command.accel_demand == (1.0, 0.0, 0.0)
    assert pl.controller.velocity_integral[:2] == (0.0, 0.0)
    # the thrust vector of a = (1, 0, 0): tilted atan(1 / g) from vertical
    assert tilt_deg(pl.command.attitude_target) == pytest.approx(math.degrees(math.atan(1.0 / GRAVITY)), abs=1e-7)


def test_empty_setpoint_is_the_failsafe_stop():
    c = first_command(Setpoint(), velocity=(1.0, 0.0, 0.0))
    assert c.velocity_setpoint == (0.0, 0.0, 0.0)
    assert c.accel_demand[0] == pytest.approx(-1.8)


def test_yaw_ignored_holds_the_heading_and_yaw_rate_is_a_feed_forward():
    pl = make_plant("px4", position=(0.0, 0.0, -10.0), yaw=0.4)
    pl.set_setpoint(Setpoint((0.0, 0.0, -10.0)))
    pl.step(DT)
    assert pl.command.attitude_target[2] == pytest.approx(0.4)
    assert pl.command.torque_normalised[2] == pytest.approx(0.0, abs=1e-12)
    pl.set_setpoint(Setpoint((0.0, 0.0, -10.0), yaw=1.0))
    pl.step(DT)
    assert pl.command.attitude_target[2] == pytest.approx(1.0)
    assert pl.command.torque_normalised[2] > 0.0
    pl2 = make_plant("px4", position=(0.0, 0.0, -10.0))
    pl2.set_setpoint(Setpoint((0.0, 0.0, -10.0), yaw_rate=0.5))
    pl2.step(DT)
    assert pl2.command.torque_normalised[2] == pytest.approx(0.2 * 0.5)  # MC_YAWRATE_P x rate


def test_yaw_step_is_rate_limited_and_reached():
    pl = hover_plant()
    pl.set_setpoint(Setpoint((0.0, 0.0, -10.0), yaw=2.5))
    rmax = 0.0
    for _ in range(int(6.0 / DT)):
        pl.step(DT)
        rmax = max(rmax, abs(pl.state.rates[2]))
    assert rmax <= math.radians(200.0) + 1e-6  # MC_YAWRATE_MAX
    assert pl.state.attitude[2] == pytest.approx(2.5, abs=0.01)


# -- parameters --------------------------------------------------------------------------

def test_param_change_takes_effect_at_once():
    pl = hover_plant()
    pl.set_setpoint(Setpoint((2.0, 0.0, -10.0)))
    pl.step(DT)
    assert pl.command.velocity_setpoint[0] == pytest.approx(1.9)
    pl.controller.set_param("MPC_XY_P", 0.5)
    pl.step(DT)
    assert pl.command.velocity_setpoint[0] == pytest.approx(0.5 * (2.0 - pl.state.position[0]), rel=1e-3)
    with pytest.raises(ValueError, match="unknown parameter"):
        pl.controller.set_param("MPC_NOPE", 1.0)


def test_px4_face_serves_exactly_the_controller_params():
    v = Vehicle(VehicleConfig(autopilot="px4"))
    assert v.config.plant == "px4"
    ctl = v.plant.controller
    for name, (default, ptype, _doc) in Px4Controller.PARAMS.items():
        p = v.params.lookup(name)
        assert p is not None and p.value == default and p.type == ptype, name
    v.params.set("MPC_Z_VEL_P_ACC", 6.0)
    assert ctl.get_param("MPC_Z_VEL_P_ACC") == 6.0
    v.params.set("MPC_THR_HOVER", 0.05)  # below MPC_THR_MIN: PX4 constrains it
    assert v.params.get("MPC_THR_HOVER") == ctl.get_param("MPC_THR_HOVER") == 0.12
    # the paper's vehicle keeps its derived gains
    paper = Vehicle(VehicleConfig(autopilot="px4", plant="paper"))
    assert paper.params.get("MPC_XY_P") == pytest.approx(6.0 / 8.0)
    assert "MC_ROLLRATE_P" not in paper.params


# -- ground contact with the new controller ----------------------------------------------

def test_takeoff_and_land_on_the_px4_plant():
    v = Vehicle(VehicleConfig(autopilot="px4"))
    assert v.on_ground
    assert v.arm() == 0
    assert v.request_mode("takeoff") == 0
    for _ in range(int(12.0 / DT)):
        v.step()
    assert not v.on_ground
    assert v.mode == "hold"
    assert v.true_state.position[2] == pytest.approx(-2.5, abs=0.1)  # MIS_TAKEOFF_ALT
    assert v.request_mode("land") == 0
    for _ in range(int(15.0 / DT)):
        v.step()
        if v.on_ground:
            break
    assert v.on_ground
    assert v.plant.controller.velocity_integral == (0.0, 0.0, 0.0)  # reset on touchdown


# -- over UDP --------------------------------------------------------------------------------

@pytest.mark.slow
def test_default_px4_vehicle_answers_mpc_xy_p(sitl_vehicle):
    from sitl_mock.testing import MavClient

    veh = sitl_vehicle("px4", speed=1.0)
    assert veh.ready["plant"] == "px4"
    client = MavClient(veh.client_url)
    try:
        msg = None
        for _ in range(3):
            client.mav.param_request_read_send(1, 1, b"MPC_XY_P", -1)
            msg = client.recv("PARAM_VALUE", timeout=2.0, condition=lambda m: m.param_id == "MPC_XY_P")
            if msg is not None:
                break
        assert msg is not None
        assert msg.param_value == pytest.approx(0.95, abs=1e-6)
    finally:
        client.close()
