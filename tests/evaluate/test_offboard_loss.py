"""A PX4 flight whose GCS stops streaming for longer than COM_OF_LOSS_T, in process.

PX4 leaves OFFBOARD then (commander's mode fallback, COM_OBL_RC_ACT) and flies a setpoint
of its own that the guard does not see, its velocity integrator with it; the GCS streams
again and PX4 flies OFFBOARD again.  The guard starts its model again from the vehicle's own
report (POSITION_TARGET_LOCAL_NED, docs/theory.md 15.7) and raises nothing.  Seeded and
deterministic: the lockstep loop, no socket, no process.
"""

from __future__ import annotations

import pytest

from mavguard.evaluate.flights import Flight, Segment
from mavguard.evaluate.lockstep import fly

COM_OF_LOSS_T = 1.0  # PX4's default (the mock serves it)


def _paused_flight() -> Flight:
    # a line flown at 6.5 m/s and stopped, a pause well past COM_OF_LOSS_T (PX4 holds and
    # brakes on its own setpoint), then a velocity jump and an acceleration burst
    return Flight(index=0, seed=47515, vehicle="px4", autopilot="px4", duration=32.0, rate=41.0, phase=0.005,
                  altitude=3.35, segments=[
                      Segment("enter", 1.5),
                      Segment("trajectory", 8.0, vector=(0.691, -0.716, 0.103), ramp=2.23, cruise=2.06, shape="line",
                              speed=6.46),
                      Segment("pause", 1.75),
                      Segment("velocity", 2.4, vector=(2.76, -4.67, -1.5), ramp=0.0, cruise=1.05),
                      Segment("accel", 2.76, vector=(-3.53, -1.84, 0.1), burst=0.68),
                      Segment("hover", 2.0)])


@pytest.mark.slow  # about 3 s of wall time: the full suite runs it
def test_a_pause_past_com_of_loss_t_raises_no_flag():
    f = _paused_flight()
    assert f.segments[2].duration > COM_OF_LOSS_T
    keep: dict = {}
    r = fly(f, keep=keep).result
    # the vehicle did leave OFFBOARD (else this tests nothing) and flew it again
    texts = [x[4] for x in keep["gcs"].statustext]
    assert any("no offboard signal" in t for t in texts), texts
    assert r["mock"]["mode_last"] in ("hold", "land", "offboard") and r["end"] == "landed"
    assert r["false_attack_flags"] == 0 and r["false_aud_flags"] == 0, r["alarms"]
    assert r["rewritten_setpoints"] == 0
    assert r["estimator_errors"] == 0 and r["stage_errors"] == 0
    # it estimated again after the pause, from the vehicle's report
    assert r["events"].get("estimator_unsynced", 0) == 0, r["events"]
