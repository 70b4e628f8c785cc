"""ArduCopter 4.5 GUIDED controller (sitl_mock.arducopter) on the rigid body, in process.

Deterministic: no noise, fixed 500 Hz steps (the mock vehicle's plant rate).
"""

from __future__ import annotations

import math

import pytest

from sitl_mock.arducopter import (AIRFRAME, PARAMS, ArduCopterController, arducopter_airframe, guided_submode,
                                  setpoint_submode)
from sitl_mock.controller import GRAVITY
from sitl_mock.dynamics import Setpoint, make_plant

DT = 0.002  # the mock vehicle's plant step


def fly(plant, seconds, probe=None):
    for i in range(int(round(seconds / DT))):
        plant.step(DT)
        if probe is not None:
            probe(plant)


def tilt_deg(att):
    return math.degrees(math.acos(math.cos(att[0]) * math.cos(att[1])))


def hovering(**params):
    pl = make_plant("arducopter", position=(0.0, 0.0, -5.0), controller_params=params or None)
    pl.set_setpoint(Setpoint(position=(0.0, 0.0, -5.0)))
    return pl


# ------------------------------------------------------------------------------------------------
# GCS_Mavlink.cpp handle_message_set_position_target_local_ned
# ------------------------------------------------------------------------------------------------
POS, VEL, ACC, FORCE, YAW, YAW_RATE = 0x007, 0x038, 0x1C0, 0x200, 0x400, 0x800


@pytest.mark.parametrize("mask, submode", [
    (VEL | ACC | YAW_RATE, "Pos"),                      # 3576: position + yaw
    (VEL | ACC | YAW | YAW_RATE, "Pos"),                # 3580... position only
    (POS | ACC | YAW | YAW_RATE, "VelAccel"),           # set_velocity
    (POS | YAW | YAW_RATE, "VelAccel"),                 # set_velaccel
    (POS | VEL | YAW | YAW_RATE, "Accel"),              # set_accel
    (ACC | YAW | YAW_RATE, "PosVelAccel"),              # pos + vel
    (YAW | YAW_RATE, "PosVelAccel"),                    # pos + vel + acc
    (0, "PosVelAccel"),
    (VEL | YAW | YAW_RATE, None),                       # pos + acc: rejected
    (POS | VEL | ACC | YAW | YAW_RATE, None),           # nothing: rejected
    (POS | VEL | FORCE, None),                          # force with acceleration: rejected
    (VEL | ACC | FORCE, "Pos"),                         # force bit, acceleration ignored: fine
    (0x001 | VEL | ACC, None),                          # x ignored: the whole position group is ignored
    (0x002 | ACC, "VelAccel"),                          # y ignored, velocity present: velocity
    (0x100, "PosVelAccel"),                             # az ignored: acceleration dropped
])
def test_type_mask_maps_as_gcs_mavlink_does(mask, submode):
    assert guided_submode(mask) == submode


def test_setpoint_fields_map_the_same_way():
    p, v, a = (1.0, 2.0, -3.0), (0.5, 0.0, 0.0), (0.1, 0.0, 0.0)
    assert setpoint_submode(Setpoint(position=p)) == guided_submode(VEL | ACC) == "Pos"
    assert setpoint_submode(Setpoint(velocity=v)) == guided_submode(POS | ACC)
    assert setpoint_submode(Setpoint(velocity=v, acceleration=a)) == guided_submode(POS)
    assert setpoint_submode(Setpoint(acceleration=a)) == guided_submode(POS | VEL)
    assert setpoint_submode(Setpoint(position=p, velocity=v)) == guided_submode(ACC)
    assert setpoint_submode(Setpoint(position=p, velocity=v, acceleration=a)) == guided_submode(0)
    assert setpoint_submode(Setpoint(position=p, acceleration=a)) is None
    assert setpoint_submode(Setpoint()) is None


# ------------------------------------------------------------------------------------------------
# The airframe
# ------------------------------------------------------------------------------------------------
def test_hover_throttle_holds_the_mass_and_normalised_one_is_full_authority():
    af = arducopter_airframe(2.0)
    assert af.max_thrust * PARAMS["MOT_THST_HOVER"][0] == pytest.approx(2.0 * GRAVITY)
    t_motor = af.max_thrust / 4
    assert af.max_torque[0] == pytest.approx(math.sqrt(2) * t_motor * 0.175)
    assert af.max_torque[2] == pytest.approx(2 * 0.06 * t_motor)
    assert AIRFRAME.mass == 3.0


@pytest.mark.slow  # a long in-process flight: the full suite runs it, the quick loop stays under a minute
def test_hover_holds_altitude():
    pl = hovering()
    zs = []
    fly(pl, 20.0, lambda p: zs.append(p.state.position[2]))
    assert max(abs(z + 5.0) for z in zs) < 1e-3
    cmd = pl.command
    assert cmd.thrust_normalised == pytest.approx(PARAMS["MOT_THST_HOVER"][0], abs=1e-4)


@pytest.mark.slow  # a long in-process flight: the full suite runs it, the quick loop stays under a minute
def test_wrong_hover_throttle_is_integrated_out():
    """MOT_THST_HOVER set 0.1 too high: the PSC_ACCZ I term takes the difference up."""
    pl = hovering(MOT_THST_HOVER=0.45)
    zs = []
    fly(pl, 20.0, lambda p: zs.append(p.state.position[2]))
    peak = max(abs(z + 5.0) for z in zs)
    assert 0.05 < peak < 1.5  # it does climb first: the controller believes too much throttle is hover
    assert abs(zs[-1] + 5.0) < 0.02
    assert pl.command.thrust_normalised == pytest.approx(0.35, abs=2e-3)
    assert pl.controller._pid_accz.integrator == pytest.approx(-100.0, abs=3.0)


# ------------------------------------------------------------------------------------------------
# Position: the kinematic shaping of set_destination (input_pos_xyz)
# ------------------------------------------------------------------------------------------------
def _step_to(pl, goal, seconds):
    rec = {"v": [], "a": [], "tilt": [], "tilt_target": [], "pos": []}
    def probe(p):
        s = p.state
        tgt = p.controller.target
        rec["v"].append(math.hypot(s.velocity[0], s.velocity[1]))
        rec["a"].append(tgt["acceleration"])
        rec["tilt"].append(tilt_deg(s.attitude))
        rec["tilt_target"].append(tilt_deg(p.command.attitude_target))
        rec["pos"].append(s.position)
    pl.set_setpoint(Setpoint(position=goal))
    fly(pl, seconds, probe)
    return rec


def test_destination_4m_reached_with_default_limits():
    pl = hovering()
    fly(pl, 1.0)
    rec = _step_to(pl, (4.0, 0.0, -5.0), 12.0)
    final = rec["pos"][-1]
    assert math.dist(final, (4.0, 0.0, -5.0)) < 0.02
    accel = [math.hypot(a[0], a[1]) for a in rec["a"]]
    assert max(accel) <= 2.5 + 1e-9  # WPNAV_ACCEL
    assert max(accel) > 2.0  # ... and used
    jerk = max(math.hypot(b[0] - a[0], b[1] - a[1]) / DT for a, b in zip(rec["a"], rec["a"][1:]))
    assert jerk <= 5.0 + 1e-6  # PSC_JERK_XY
    assert max(rec["v"]) < 10.0  # WPNAV_SPEED does not bind over 4 m
    overshoot = max(p[0] for p in rec["pos"]) - 4.0
    assert overshoot < 0.15


def test_destination_speed_limited_to_wpnav_speed_set_by_param():
    pl = hovering()
    fly(pl, 1.0)
    pl.controller.set_param("WPNAV_SPEED", 150.0)  # cm/s
    rec = _step_to(pl, (4.0, 0.0, -5.0), 12.0)
    assert 1.40 < max(rec["v"]) < 1.5 * 1.05
    assert math.dist(rec["pos"][-1], (4.0, 0.0, -5.0)) < 0.02


@pytest.mark.slow  # a long in-process flight: the full suite runs it, the quick loop stays under a minute
def test_param_change_takes_effect_jerk_and_accel():
    pl = hovering(WPNAV_ACCEL=100.0, PSC_JERK_XY=2.0)
    fly(pl, 1.0)
    rec = _step_to(pl, (4.0, 0.0, -5.0), 15.0)
    accel = [math.hypot(a[0], a[1]) for a in rec["a"]]
    assert 0.9 < max(accel) <= 1.0 + 1e-9
    jerk = max(math.hypot(b[0] - a[0], b[1] - a[1]) / DT for a, b in zip(rec["a"], rec["a"][1:]))
    assert 1.5 < jerk <= 2.0 + 1e-6


@pytest.mark.slow  # a long in-process flight: the full suite runs it, the quick loop stays under a minute
def test_climb_and_descent_limited_to_wpnav_speed_up_dn():
    """The shaped path keeps to WPNAV_SPEED_UP/DN exactly; the body, behind it by the
    vertical loops (PSC_VELZ_P, PSC_ACCZ, the 2 Hz throttle filter), within 6 %."""
    pl = hovering()
    vz, vd = [], []
    def probe(p):
        vz.append(p.state.velocity[2])
        vd.append(p.controller.target["velocity"][2])
    pl.set_setpoint(Setpoint(position=(0.0, 0.0, -30.0)))  # 25 m: room to reach 2.5 m/s at 1 m/s/s
    fly(pl, 20.0, probe)
    assert min(vd) == pytest.approx(-2.5, abs=1e-6)  # WPNAV_SPEED_UP 250 cm/s
    assert -2.5 * 1.06 < min(vz) < -2.4
    pl.set_setpoint(Setpoint(position=(0.0, 0.0, -5.0)))
    vz.clear()
    vd.clear()
    fly(pl, 25.0, probe)
    assert max(vd) == pytest.approx(1.5, abs=1e-6)  # WPNAV_SPEED_DN 150 cm/s
    assert 1.4 < max(vz) < 1.5 * 1.06
    assert abs(pl.state.position[2] + 5.0) < 0.02


# ------------------------------------------------------------------------------------------------
# Lean angle limit, velocity and acceleration commands
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("angle_max_cd, psc_angle_max", [(3000, 0.0), (2000, 0.0), (3000, 15.0)])
def test_lean_angle_never_exceeds_angle_max(angle_max_cd, psc_angle_max):
    """An 8 m/s/s demand (a lean of 39 deg) against ANGLE_MAX / PSC_ANGLE_MAX."""
    pl = hovering(ANGLE_MAX=angle_max_cd, PSC_ANGLE_MAX=psc_angle_max)
    limit = psc_angle_max if psc_angle_max > 0 else angle_max_cd / 100.0
    tilt, target = [], []
    def probe(p):
        tilt.append(tilt_deg(p.state.attitude))
        target.append(tilt_deg(p.command.attitude_target))
    pl.set_setpoint(Setpoint(acceleration=(8.0 * 0.6, -8.0 * 0.8, 0.0)))
    fly(pl, 4.0, probe)
    assert max(target) <= limit + 1e-6
    assert max(target) > limit - 0.1  # it does lean to the limit
    assert max(tilt) <= limit + 0.5  # the body follows the shaped attitude target closely
    assert abs(pl.state.velocity[2]) < 0.05  # and holds its height while it does


@pytest.mark.slow  # a long in-process flight: the full suite runs it, the quick loop stays under a minute
def test_velocity_command_is_tracked():
    pl = hovering()
    v_sp = (2.0, -1.0, -0.5)
    pl.set_setpoint(Setpoint(velocity=v_sp))
    fly(pl, 6.0)
    v = pl.state.velocity
    assert all(abs(v[i] - v_sp[i]) < 0.02 for i in range(3))
    assert pl.command.velocity_setpoint == pytest.approx(v_sp, abs=0.03)
    assert pl.controller.submode == "VelAccel"
    # a velocity of zero afterwards: it stops and holds where it stopped
    pl.set_setpoint(Setpoint(velocity=(0.0, 0.0, 0.0)))
    fly(pl, 10.0)
    here = pl.state.position
    fly(pl, 4.0)
    assert math.dist(here, pl.state.position) < 0.01


def test_acceleration_command_is_flown():
    pl = hovering()
    pl.set_setpoint(Setpoint(acceleration=(1.0, 0.0, 0.0)))
    v0 = pl.state.velocity[0]
    fly(pl, 2.0)
    v1 = pl.state.velocity[0]
    fly(pl, 1.0)
    v2 = pl.state.velocity[0]
    assert pl.controller.submode == "Accel"
    assert v2 - v1 == pytest.approx(1.0, abs=0.05)  # after the jerk-limited onset, 1 m/s per s
    assert v1 > v0


def test_rejected_setpoint_stops_the_vehicle():
    pl = hovering()
    pl.set_setpoint(Setpoint(velocity=(3.0, 0.0, 0.0)))
    fly(pl, 4.0)
    assert pl.state.velocity[0] > 2.9
    pl.set_setpoint(Setpoint(position=(50.0, 0.0, -5.0), acceleration=(1.0, 0.0, 0.0)))  # pos + acc
    fly(pl, 6.0)
    assert abs(pl.state.velocity[0]) < 0.02
    assert pl.state.position[0] < 15.0  # stopped where it was, not flown to the position


def test_yaw_setpoint_is_held_and_default_yaw_faces_travel():
    pl = hovering()
    pl.set_setpoint(Setpoint(position=(0.0, 0.0, -5.0), yaw=math.radians(90)))
    fly(pl, 4.0)
    assert math.degrees(pl.state.attitude[2]) == pytest.approx(90.0, abs=0.5)
    pl2 = hovering()
    pl2.set_setpoint(Setpoint(velocity=(0.0, 2.0, 0.0)))  # WP_YAW_BEHAVIOR 2: face the velocity
    fly(pl2, 6.0)
    assert math.degrees(pl2.state.attitude[2]) == pytest.approx(90.0, abs=1.0)
    pl3 = hovering(WP_YAW_BEHAVIOR=0)
    pl3.set_setpoint(Setpoint(velocity=(0.0, 2.0, 0.0)))
    fly(pl3, 6.0)
    assert abs(math.degrees(pl3.state.attitude[2])) < 0.5


def test_params_are_served_in_ardupilot_units_and_validated():
    ctl = ArduCopterController()
    assert ctl.get_param("WPNAV_SPEED") == 1000.0 and ctl.get_param("ANGLE_MAX") == 3000.0
    ctl.set_param("ANGLE_MAX", 2500.4)
    assert ctl.get_param("ANGLE_MAX") == 2500.0  # INT16
    with pytest.raises(ValueError):
        ctl.set_param("NOT_A_PARAM", 1.0)
    for name, (default, ptype, doc) in PARAMS.items():
        assert doc and isinstance(ptype, int) and math.isfinite(default), name
