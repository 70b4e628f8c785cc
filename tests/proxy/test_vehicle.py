"""Per-vehicle state: setpoint interpretation per autopilot, modes, clock, rate meter."""

import math

import numpy as np
import pytest

from mavguard.protocol import SetPositionTargetLocalNed
from mavguard.proxy.autopilot import (
    AUTOPILOT_ARDUPILOT,
    AUTOPILOT_PX4,
    following_setpoints,
    interpret_setpoint,
    mode_name,
)
from mavguard.proxy.vehicle import AttitudeSample, RateMeter, VehicleClock

NAN = math.nan


def sp(mask, frame=1, p=(1.0, 2.0, -3.0), v=(0.1, 0.2, 0.3), a=(0.01, 0.02, 0.03), yaw=0.5):
    return SetPositionTargetLocalNed(0, *p, *v, *a, yaw, 0.0, mask, 1, 1, frame)


@pytest.mark.parametrize("mask, fields", [
    (3576, "p"), (3520, "pv"), (3072, "pva"), (3527, "v"), (3079, "va"), (3135, "a"), (2552, "p"),
    (0b110000111000, "pa"),
])
def test_px4_accepts_whole_groups(mask, fields):
    ref, why = interpret_setpoint(sp(mask), AUTOPILOT_PX4)
    assert why == "ok"
    assert (ref.position is not None, ref.velocity is not None, ref.acceleration is not None) == (
        "p" in fields, "v" in fields, "a" in fields)
    if ref.position is not None:
        np.testing.assert_array_equal(ref.position, np.float32([1.0, 2.0, -3.0]).astype(float))


@pytest.mark.parametrize("mask, why", [
    (3520 | 0x8, "partly masked"),  # position + velocity with vx ignored
    (0b110000111110, "partly masked"),  # y, z ignored, x used
    (3072 | 0x200, "force"),
    (0xDFF, "no field"),
])
def test_px4_rejects_what_it_rejects(mask, why):
    ref, reason = interpret_setpoint(sp(mask), AUTOPILOT_PX4)
    assert ref is None and why in reason and reason.endswith("(rejected)")


def test_px4_rejects_a_position_in_a_relative_frame():
    # mavlink_receiver.cpp: LOCAL_OFFSET_NED and BODY_OFFSET_NED unsupported; BODY_NED's
    # position is ignored, so a position alone is "invalid" (tests/proxy/test_setpoint_forms.py)
    for frame in (7, 8, 9):
        ref, why = interpret_setpoint(sp(3576, frame=frame), AUTOPILOT_PX4)
        assert ref is None and why.endswith("(rejected)")


def test_non_finite_values_are_rejected():
    ref, why = interpret_setpoint(sp(3576, p=(NAN, 0, 0)), AUTOPILOT_PX4)
    assert ref is None and "non-finite" in why
    # NaN in an ignored field is fine (MAVSDK sends NaN there)
    ref, _ = interpret_setpoint(sp(3576, v=(NAN, NAN, NAN), a=(NAN, NAN, NAN)), AUTOPILOT_PX4)
    assert ref is not None and ref.velocity is None


def test_ardupilot_rules():
    ok = {3576: "p", 3520: "pv", 3072: "pva", 3527: "v", 3079: "va", 3135: "a"}
    for mask, fields in ok.items():
        ref, why = interpret_setpoint(sp(mask), AUTOPILOT_ARDUPILOT)
        assert why == "ok", (mask, why)
        assert (ref.position is not None, ref.velocity is not None, ref.acceleration is not None) == (
            "p" in fields, "v" in fields, "a" in fields)
    # a group with any bit set is absent (not rejected): pos with one velocity bit -> pos only
    ref, _ = interpret_setpoint(sp(3520 | 0x8), AUTOPILOT_ARDUPILOT)
    assert ref.velocity is None and ref.position is not None
    # pos + acc without velocity: GUIDED stops, the guard cannot model it
    ref, why = interpret_setpoint(sp(0b110000111000), AUTOPILOT_ARDUPILOT)
    assert ref is None and "GUIDED" in why


def test_yaw_taken_when_not_ignored():
    assert interpret_setpoint(sp(2552), AUTOPILOT_PX4)[0].yaw == pytest.approx(0.5)
    assert interpret_setpoint(sp(3576), AUTOPILOT_PX4)[0].yaw is None


def test_setpoint_modes():
    armed = 0x81
    assert following_setpoints(AUTOPILOT_PX4, 2, armed, 6 << 16)
    assert not following_setpoints(AUTOPILOT_PX4, 2, armed, (4 << 16) | (3 << 24))  # HOLD
    assert not following_setpoints(AUTOPILOT_PX4, 2, 0x01, 6 << 16)  # disarmed
    assert following_setpoints(AUTOPILOT_ARDUPILOT, 2, armed, 4)  # copter GUIDED
    assert not following_setpoints(AUTOPILOT_ARDUPILOT, 2, armed, 5)  # LOITER
    assert following_setpoints(AUTOPILOT_ARDUPILOT, 1, armed, 15)  # plane GUIDED
    assert following_setpoints(None, None, None, None)  # unknown: assume it does
    assert mode_name(AUTOPILOT_PX4, 2, 6 << 16) == "offboard"
    assert mode_name(AUTOPILOT_ARDUPILOT, 2, 4) == "guided"


def test_vehicle_clock_follows_a_fast_clock():
    c = VehicleClock()
    assert c.now(0.0) is None
    for k in range(200):  # 5x real time, samples every 4 ms wall
        c.update(0.02 * k, 0.004 * k)
    assert c.speed == pytest.approx(5.0, rel=1e-6)
    assert c.now(0.004 * 199 + 0.002) == pytest.approx(0.02 * 199 + 0.01)
    c.update(1.0, 1.0)  # a step back is ignored (the caller decides about reboots)
    assert c.t == pytest.approx(0.02 * 199)


def test_rate_meter():
    r = RateMeter(window=2.0)
    for k in range(30):
        r.add(0.02 * k)
    assert r.rate() is None  # less than half a window
    for k in range(30, 200):
        r.add(0.02 * k)
    assert r.rate() == pytest.approx(50.0)
    for k in range(200, 400, 5):  # drops to 10 Hz
        r.add(0.02 * k)
    assert r.rate() == pytest.approx(10.0, rel=0.05)


def test_attitude_extrapolation():
    a = AttitudeSample(1.0, (0.1, -0.2, 1.0), (1.0, 2.0, -1.0))
    np.testing.assert_allclose(a.at(1.01), (0.11, -0.18, 0.99, 1.0, 2.0, -1.0))
    np.testing.assert_allclose(a.at(0.99), (0.09, -0.22, 1.01, 1.0, 2.0, -1.0))
