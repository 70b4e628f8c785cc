"""An ArduCopter legitimate flight in ``mavguard evaluate`` takes off, flies, and lands.

The scripted ground station does what MAVProxy does with ArduPilot (GUIDED, arm,
NAV_TAKEOFF with the altitude above home, wait for the altitude, then
SET_POSITION_TARGET_LOCAL_NED in MAV_FRAME_LOCAL_NED); the mock's stock ArduCopter
controller must climb on NAV_TAKEOFF as ArduCopter's _AutoTakeoff does.  Before that,
the vehicle sat armed on the ground until DISARM_DELAY and the flight measured nothing.
"""

from __future__ import annotations

import math

from mavguard.evaluate.flights import Flight, Segment
from mavguard.evaluate.lockstep import fly


def _short_arducopter_flight() -> Flight:
    # takeoff to 3 m, hold, a 2 m position step, hold; then NAV_LAND
    return Flight(index=0, seed=11, vehicle="arducopter", autopilot="ardupilot", duration=18.0, rate=20.0,
                  phase=0.003, altitude=3.0,
                  segments=[Segment("enter", 1.5), Segment("step", 4.0, vector=(2.0, 0.0, 0.0)),
                            Segment("hover", 1.0)])


def test_arducopter_legit_flight_takes_off_flies_a_maneuver_and_lands():
    keep: dict = {}
    # monitor: the guard forwards the GCS's setpoints unchanged, so this checks the GCS and
    # the mock (the compensation's behaviour on this vehicle is the suites' to measure)
    res = fly(_short_arducopter_flight(), mode="monitor", max_extra=20.0, keep=keep).result
    gcs, vehicle = keep["gcs"], keep["vehicle"]
    assert res["end"] == "landed" and gcs.phase == "done"
    assert gcs.t_takeoff is not None and gcs.t_fly is not None and gcs.t_land is not None
    # every maneuver was flown, with setpoints the vehicle took (none refused, none ignored)
    assert [k for _, k, _ in gcs.seg_starts] == ["enter", "step", "hover"]
    assert gcs.sent_by_group.get("p", 0) > 0
    assert res["mock"]["setpoints"] == res["gcs_setpoints"] > 100
    assert res["mock"]["setpoints_rejected"] == 0 and res["mock"]["setpoints_ignored"] == 0
    # it took off (the climb to 3 m in a few seconds), flew the step, and came down
    assert gcs.t_fly - gcs.t_takeoff < 8.0
    assert res["tracking"]["hover"]["max_m"] < 0.3  # the step's end reached and held
    assert math.dist(vehicle.true_state.position[:2], gcs.anchor[:2]) < 0.3
    assert vehicle.on_ground and not vehicle.armed and res["mock"]["mode_last"] == "land"


def test_compensation_is_withheld_on_the_unmodelled_arducopter_controller():
    """The guard does not model ArduCopter GUIDED's controller (config.UNMODELLED): in
    compensate mode it detects and alerts but never rewrites, and says so once."""
    import pytest

    from mavguard.config import ConfigError, GuardConfig
    from mavguard.paths import shipped

    cfg = GuardConfig.load(str(shipped("guard.toml")))
    assert cfg.compensation_withheld() is None  # the paper's structure until the vehicle speaks
    assert "ardupilot" in cfg.with_vehicle({"structure": "ardupilot"}).compensation_withheld()
    assert cfg.with_vehicle({"structure": "px4"}).compensation_withheld() is None
    opt_in = cfg.updated("compensation", unmodelled="compensate")
    assert opt_in.with_vehicle({"structure": "ardupilot"}).compensation_withheld() is None
    with pytest.raises(ConfigError, match="unmodelled"):
        cfg.updated("compensation", unmodelled="maybe")
    res = fly(_short_arducopter_flight(), mode="compensate", max_extra=20.0).result
    assert res["end"] == "landed"
    assert res["rewritten_setpoints"] == 0 and res["guard_setpoints"] == 0
    assert res["events"].get("compensation_withheld") == 1
