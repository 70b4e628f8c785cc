"""The echo stage (proxy/echo.py): the vehicle's POSITION_TARGET_LOCAL_NED against what the guard sent.

Fast, no sockets: ``match`` on synthetic candidates; the stage through a ``Guard`` fed byte
strings; and the guard in lockstep with the sans-I/O mock vehicle on both faces
(``echo_support.Lockstep``), with and without a tamper between guard and vehicle.
"""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from mavguard.estimation.model import Reference
from mavguard.protocol.messages import PositionTargetLocalNed
from mavguard.proxy.autopilot import AUTOPILOT_ARDUPILOT, AUTOPILOT_PX4
from mavguard.proxy.echo import F32_EPS, Candidate, EchoStage, match
from mavguard.proxy.rates import RateMerger, parse_request
from mavguard.protocol.frames import split

from .echo_support import Events, Lockstep, shift_latitude, shift_position
from .helpers import Harness, heartbeat, lpn, pack, setpoint

PX4, AP = AUTOPILOT_PX4, AUTOPILOT_ARDUPILOT
ARDU_GUIDED = 4


def f32(x):
    return struct.unpack("<f", struct.pack("<f", x))[0]


def echo(t, p=None, v=None, a=None, mask=None, yaw=0.0):
    """A decoded POSITION_TARGET_LOCAL_NED; absent groups NaN with their bits (PX4's way)."""
    nan = (math.nan,) * 3
    m = 0
    if p is None:
        m |= 0x7
    if v is None:
        m |= 0x38
    if a is None:
        m |= 0x1C0
    mask = m | 0xC00 if mask is None else mask
    return PositionTargetLocalNed(int(round(t * 1000)), *(p or nan), *(v or nan), *(a or nan), yaw, 0.0, mask, 1)


def ref(p=None, v=None, a=None):
    return Reference(None if p is None else np.array(p, float), None if v is None else np.array(v, float),
                     None if a is None else np.array(a, float))


def hist(*items):
    return [Candidate(t, r) for t, r in items]


# -- match: PX4 ------------------------------------------------------------------------------

def test_px4_position_echo_matches_exactly_and_one_resolution_step_beyond_does_not():
    x = f32(12.345678)
    h = hist((0.90, ref((x, 2.0, -5.0))))
    assert match(echo(1.0, (x, 2.0, -5.0)), h, PX4, 0.1, 0.0).status == "match"
    # one float32 step of x is within the field's resolution (a rounding); 3 are not
    step = float(np.spacing(np.float32(x)))
    assert match(echo(1.0, (x + step / 2, 2.0, -5.0)), h, PX4, 0.1, 0.0).status == "match"
    vd = match(echo(1.0, (x + 3 * step, 2.0, -5.0)), h, PX4, 0.1, 0.0)
    assert vd.status == "mismatch" and vd.field == "position" and 0 < vd.excess < 4 * step


def test_px4_compares_only_what_it_echoes_as_given():
    """With a position, PX4's echoed velocity is its controller's (P term + feed-forward): not
    compared; without one, the velocity is its setpoint and is compared."""
    h = hist((0.9, ref((1.0, 0.0, -5.0), (0.5, 0.0, 0.0))))
    assert match(echo(1.0, (1.0, 0.0, -5.0), (3.1, 0.2, 0.0), (7.0, 1.0, 0.5)), h, PX4, 0.1, 0.0).status == "match"
    h = hist((0.9, ref(None, (0.5, 0.0, 0.0))))
    assert match(echo(1.0, None, (0.5, 0.0, 0.0), (1.0, 0.0, 0.0)), h, PX4, 0.1, 0.0).status == "match"
    vd = match(echo(1.0, None, (0.6, 0.0, 0.0), (1.0, 0.0, 0.0)), h, PX4, 0.1, 0.0)
    assert vd.status == "mismatch" and vd.field == "velocity"
    # the position controlled while the guard sent velocity only: the type_mask says so
    vd = match(echo(1.0, (0.0, 0.0, -5.0), (0.5, 0.0, 0.0)), h, PX4, 0.1, 0.0)
    assert vd.status == "mismatch" and vd.field == "type_mask" and vd.excess is None


def test_the_window_admits_the_previous_setpoint_and_no_older_one():
    """Latency: the echo may refer to a setpoint sent up to ``window`` before it; one older
    than the newest certainly-arrived setpoint is superseded."""
    h = hist((0.80, ref((1.0, 0, -5))), (0.95, ref((2.0, 0, -5))), (0.98, ref((3.0, 0, -5))))
    w = 0.1
    for x in (2.0, 3.0):  # 0.95 is the newest sent before 1.0 - 0.1 ... no: 0.80 is; both later ones fit
        assert match(echo(1.0, (x, 0, -5)), h, PX4, w, 0.0).status == "match"
    assert match(echo(1.0, (1.0, 0, -5)), h, PX4, w, 0.0).status == "match"  # 0.80: the newest sure one
    vd = match(echo(1.06, (1.0, 0, -5)), h, PX4, w, 0.0)  # 0.95 has surely arrived: 0.80 is superseded
    assert vd.status == "timing" and vd.matched_t == 0.80  # sent, but longer ago than the window: delayed
    assert match(echo(1.06, (1.5, 0, -5)), h, PX4, w, 0.0).status == "mismatch"  # never sent
    assert match(echo(1.06, (2.0, 0, -5)), h, PX4, w, 0.0).status == "match"
    # a setpoint the guard sends after the echo was made cannot be in force
    vd = match(echo(0.96, (3.0, 0, -5)), h, PX4, w, 0.0)
    assert vd.status == "timing" and vd.delay < 0  # ... unless the vehicle's clock runs behind the guard's


def test_not_judged_without_a_setpoint_before_the_window_or_with_an_unknown_target():
    h = hist((0.95, ref((2.0, 0, -5))))
    assert match(echo(1.0, (9.0, 0, -5)), h, PX4, 0.1, 0.0).reason == "no setpoint known before the window"
    h = hist((0.8, ref((2.0, 0, -5))), (0.95, None))  # ArduPilot's stop after an invalid setpoint
    vd = match(echo(1.0, (9.0, 0, -5)), h, AP, 0.1, 0.0025)
    assert vd.status == "skipped" and vd.reason == "a target the guard cannot know"
    assert match(echo(1.0, (2.0, 0, -5)), [], PX4, 0.1, 0.0).status == "skipped"


def test_global_setpoints_get_the_conversions_bound():
    h = [Candidate(0.9, ref((100.0, 50.0, -20.0)), is_global=True)]
    assert match(echo(1.0, (100.011, 49.989, -20.006)), h, PX4, 0.1, 0.0).status == "match"
    assert match(echo(1.0, (100.012, 50.0, -20.0)), h, PX4, 0.1, 0.0).status == "mismatch"
    assert match(echo(1.0, (100.0, 50.0, -20.007)), h, PX4, 0.1, 0.0).status == "mismatch"
    local = [Candidate(0.9, ref((100.0, 50.0, -20.0)))]
    assert match(echo(1.0, (100.004, 50.0, -20.0)), local, PX4, 0.1, 0.0).status == "mismatch"


# -- match: ArduPilot ----------------------------------------------------------------------------

def ap_round_trip(x):
    """GCS_Mavlink.cpp: x * 100.0f, then .tofloat() * 0.01f (float32)."""
    return f32(f32(f32(x) * 100.0) * f32(0.01))


def test_ardupilot_cm_round_trip_is_within_resolution_and_a_centimetre_of_tamper_is_not():
    x, y, z = 123.456, -0.789, -37.5
    h = hist((0.85, ref((f32(x), f32(y), f32(z)))))
    e = echo(1.0, (ap_round_trip(x), ap_round_trip(y), ap_round_trip(z)), mask=0x0DF8)
    assert match(e, h, AP, 0.1, 0.0025).status == "match"
    e = echo(1.0, (ap_round_trip(x + 0.01), ap_round_trip(y), ap_round_trip(z)), mask=0x0DF8)
    assert match(e, h, AP, 0.1, 0.0025).status == "mismatch"
    # the resolution is 3 roundings of the value: 1e-5 m at 123 m, none at 0
    assert 3 * F32_EPS * 123.456 < 3e-5


def test_ardupilot_moving_target_matches_at_one_time_in_force():
    """PosVelAccel: the echo is p0 + v0 tau + a0 tau^2 / 2 and v0 + a0 tau with one tau in the
    window; a position shifted by a few mm is not, although it lies in the window's hull."""
    p0, v0, a0 = (1.0, 2.0, -5.0), (2.0, -1.0, 0.0), (-0.5, 0.25, 0.0)
    h = hist((0.85, ref(p0, v0, a0)))
    tau = 0.105
    p = tuple(f32(p0[i] + v0[i] * tau + 0.5 * a0[i] * tau * tau) for i in range(3))
    v = tuple(f32(v0[i] + a0[i] * tau) for i in range(3))
    full = 0x0C00
    assert match(echo(0.85 + tau, p, v, a0, mask=full), h, AP, 0.1, 0.0025).status == "match"
    shifted = (p[0] + 0.003, p[1], p[2])  # 3 mm: inside v0 x window (0.2 m) but not at the tau v says
    vd = match(echo(0.85 + tau, shifted, v, a0, mask=full), h, AP, 0.1, 0.0025)
    assert vd.status == "mismatch" and vd.field == "position"
    # a velocity no tau explains
    vd = match(echo(0.85 + tau, p, (v[0] + 0.2, v[1], v[2]), a0, mask=full), h, AP, 0.1, 0.0025)
    assert vd.status == "mismatch"
    # the sub-mode the guard's setpoint gives (position only -> Pos) against a moving target
    vd = match(echo(0.85 + tau, p, v, a0, mask=full), hist((0.85, ref(p0))), AP, 0.1, 0.0025)
    assert vd.status == "mismatch" and vd.field == "type_mask"


# -- the stage through a Guard ------------------------------------------------------------------

def echo_frame(t, p, mask=0x0DF8 | 0, v=(0.0, 0.0, 0.0), a=(0.0, 0.0, 0.0)):
    return pack(M.MAVLink_position_target_local_ned_message(int(round(t * 1000)), 1, mask, *p, *v, *a, 0.0, 0.0))


def test_stage_asks_for_the_echo_and_reports_a_mismatch_as_its_own_reason():
    class Live:  # the live view's queue (liveview.LiveViewStage._put)
        def __init__(self):
            self.docs = []

        def _put(self, topic, doc, t_ns):
            self.docs.append((topic, doc, t_ns))

    live = Live()
    stage = EchoStage(rate=10.0, window=0.1, live=live)
    seen = Events()
    h = Harness([stage, seen])
    h.from_vehicle(heartbeat())
    (direction, msg), = h.decoded_outbox()
    assert msg.command == 511 and msg.param1 == 85 and msg.param2 == 100000
    t = 0.0
    for k in range(30):  # 50 Hz telemetry and setpoints, 20 ms of vehicle time each at speed 1
        t = 1.0 + 0.02 * k
        h.clock.t = 1000.0 + t
        h.from_vehicle(lpn(t))
        h.from_gcs(setpoint((0.75, 0.0, -1.0), mask=3576, t=t))
        if k % 5 == 4:
            x = 0.75 if k < 20 else 0.80  # the vehicle reports a setpoint 5 cm off from k = 20
            h.from_vehicle(echo_frame(t + 0.001, (x, 0.0, -1.0)))
    doc = {}
    stage.describe(h.guard.vehicles[1], doc)
    e = doc["echo"]
    assert e["mismatched"] == 2 and e["matched"] >= 2 and e["evidence"] is True
    assert abs(e["first_mismatch_t"] - 1.481) < 1e-9
    ev, = [e for e in seen.events if e["event"] == "echo_mismatch"]
    assert ev["severity"] == 2 and ev["reason"] == "echo" and ev["field"] == "position"
    assert abs(ev["excess"] - 0.05) < 1e-6
    assert [d["status"] for _, d, _ in live.docs][-3:] == ["match", "mismatch", "mismatch"]
    assert {topic for topic, _, _ in live.docs} == {"/guard/echo"} and live.docs[-1][1]["evidence"] is True
    assert abs(live.docs[-1][1]["t_vehicle"] - 1.581) < 1e-9
    texts = [m.text for _, m in h.decoded_outbox() if m.get_type() == "STATUSTEXT"]
    assert texts == []  # no alert stage in this guard: the event is the stage's output


def test_stage_skips_while_the_vehicle_does_not_follow_setpoints():
    stage = EchoStage()
    h = Harness([stage])
    h.from_vehicle(heartbeat(custom_mode=(4 << 16) | (3 << 24)))  # PX4 HOLD
    for k in range(20):
        t = 1.0 + 0.02 * k
        h.clock.t = 1000.0 + t
        h.from_vehicle(lpn(t))
        h.from_gcs(setpoint(mask=3576, t=t))
        h.from_vehicle(echo_frame(t, (9.0, 9.0, -9.0)))
    doc = {}
    stage.describe(h.guard.vehicles[1], doc)
    assert doc["echo"]["mismatched"] == 0 and doc["echo"]["skipped"] == {"not following setpoints": 20}


def test_a_gcs_interval_request_never_lowers_the_echo():
    stage = EchoStage(rate=10.0)
    h = Harness([stage])
    h.from_vehicle(heartbeat())
    merger = RateMerger(stage)
    gcs = M.MAVLink(None, 255, 190)
    slow = bytes(gcs.command_long_encode(1, 1, 511, 0, 85, 1_000_000, 0, 0, 0, 0, 0).pack(gcs))
    out = merger.admit(slow)
    req = parse_request(split(out)[0])
    assert req.message_id == 85 and req.interval_us == 100000
    fast = bytes(gcs.command_long_encode(1, 1, 511, 0, 85, 20_000, 0, 0, 0, 0, 0).pack(gcs))
    assert merger.admit(fast) is fast  # faster than the guard's: untouched
    other = bytes(gcs.command_long_encode(1, 1, 511, 0, 32, 1_000_000, 0, 0, 0, 0, 0).pack(gcs))
    assert merger.admit(other) is other  # not the echo's business (the telemetry stage's)


# -- in lockstep with the mock vehicle, both faces ----------------------------------------------

# the stock controllers' flights cost ~1 s each on a loaded machine: in the full suite only
# (the slow marker's other use: the longest in-process flights)
@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
@pytest.mark.parametrize("plant", [pytest.param(None, marks=pytest.mark.slow, id="stock"), "paper"])
def test_untampered_lockstep_flight_has_no_mismatch(autopilot, plant):
    ls = Lockstep(autopilot, plant, up_steps=3, down_steps=5)
    ls.run(3.0)
    s = ls.summary()
    assert s["mismatched"] == 0 and s["matched"] >= 25, s
    assert not ls.events("echo_mismatch")


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_tamper_is_flagged_by_the_first_echo_after_onset(autopilot):
    """Two echo periods is the acceptance; in lockstep the first echo after the onset is it."""
    onset = 1.5
    ls = Lockstep(autopilot, None, tamper=shift_position(0.02, onset))
    ls.run(3.0)
    s = ls.summary()
    first = s["first_mismatch_t"]
    assert first is not None and ls.first_tamper_t is not None
    assert ls.first_tamper_t <= first <= ls.first_tamper_t + 2 * 0.1
    assert s["mismatched"] >= 14 and s["matched"] >= 9  # every echo after the onset, none before
    ev, = ls.events("echo_mismatch")
    assert ev["echo_t"] == first


@pytest.mark.parametrize("autopilot", [pytest.param("px4", marks=pytest.mark.slow), "ardupilot"])
def test_global_setpoints_are_compared_in_the_frame_the_vehicle_converts_them_to(autopilot):
    """GLOBAL_RELATIVE_ALT_INT gotos streamed (what MAVProxy's guided sends): no mismatch
    untampered; a latitude moved by 2e-6 deg (22 cm: beyond the conversion's 1.15 cm, and beyond
    the 10 cm the circle runs in one window, which a smaller shift along the path can hide in,
    docs/echo.md) is one at every echo."""
    frame = M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
    ls = Lockstep(autopilot, None, mask=3576, global_frame=frame)
    ls.run(3.0)
    s = ls.summary()
    assert s["mismatched"] == 0 and s["matched"] >= 25, s
    ls = Lockstep(autopilot, None, mask=3576, global_frame=frame, tamper=shift_latitude(20, 1.5))
    ls.run(3.0)
    s = ls.summary()
    assert s["first_mismatch_t"] is not None and ls.first_tamper_t <= s["first_mismatch_t"]
    assert s["first_mismatch_t"] <= ls.first_tamper_t + 0.2 and s["mismatched"] >= 14


def test_stage_asks_again_while_following_without_echoes():
    stage = EchoStage(rate=10.0, retry_interval=2.0, settle=1.0)
    h = Harness([stage])
    h.from_vehicle(heartbeat())
    assert len(h.outbox()) == 1
    for k in range(40):  # 4 s of telemetry, no echo
        h.clock.t = 1000.0 + 0.1 * k
        h.from_vehicle(lpn(1.0 + 0.1 * k))
        h.guard.tick(h.clock.t)
    asks = [m for _, m in h.decoded_outbox() if m.get_type() == "COMMAND_LONG" and m.param1 == 85]
    assert len(asks) == 1  # 2 s after the first, not more often
    h.from_vehicle(heartbeat(custom_mode=(4 << 16) | (3 << 24)))  # HOLD: PX4 would still send; not ours to ask
    for k in range(40, 80):
        h.clock.t = 1000.0 + 0.1 * k
        h.guard.tick(h.clock.t)
    assert not h.outbox()


def test_the_daemon_registers_the_stage_and_its_rate_merge():
    from mavguard.evaluate.lockstep import daemon_args, daemon_guard

    args = daemon_args("monitor")
    guard, _, _, fwd = daemon_guard(args, log=lambda line: None)
    try:
        echo, = [s for s in guard.stages if isinstance(s, EchoStage)]
        assert echo.rate == 10.0 and echo.window == 0.1
    finally:
        fwd.close()
    args.echo_rate = 0.0
    guard, _, _, fwd = daemon_guard(args, log=lambda line: None)
    try:
        assert not [s for s in guard.stages if isinstance(s, EchoStage)]
    finally:
        fwd.close()


def test_px4_velocity_beyond_its_limits_is_flown_limited_and_matches():
    """_positionControl limits a velocity-only setpoint (constrainXY, the vertical clamp): with
    the vehicle's MPC_XY_VEL_MAX / MPC_Z_VEL_MAX_UP / _DN known, that echo is no evidence."""
    h = hist((0.9, ref(None, (9.0, 12.0, 2.0))))
    limited = (f32(9.0 / 15.0 * 12.0), f32(12.0 / 15.0 * 12.0), 1.5)
    e = echo(1.0, None, limited, (0.0, 0.0, 0.0))
    assert match(e, h, PX4, 0.1, 0.0).status == "mismatch"  # limits unknown
    assert match(e, h, PX4, 0.1, 0.0, vel_max=(12.0, 3.0, 1.5)).status == "match"
    e = echo(1.0, None, (limited[0] * 0.9, limited[1] * 0.9, 1.5), (0.0, 0.0, 0.0))
    assert match(e, h, PX4, 0.1, 0.0, vel_max=(12.0, 3.0, 1.5)).status == "mismatch"


def test_px4_stock_vehicle_velocity_setpoints_beyond_its_limits_no_mismatch():
    """In lockstep with the mock's PX4 controller (MPC_Z_VEL_MAX_DN 1.5 m/s), a 2.5 m/s descent."""
    ls = Lockstep("px4", None, mask=3527, trajectory=lambda t: ((0.0, 0.0, 0.0), (0.5, 0.0, 2.5), (0.0, 0.0, 0.0)))
    ls.echo.estimators = type("E", (), {"model": staticmethod(lambda sysid: ({"vel_max": (12.0, 3.0, 1.5)}, {}))})()
    ls.run(1.5)
    s = ls.summary()
    assert s["mismatched"] == 0 and s["matched"] >= 10, s


def test_a_stalled_uplink_is_a_timing_anomaly_not_a_change():
    """The vehicle gets no setpoint for 0.4 s (a stalled process or radio), then all of them: its
    echoes show setpoints the guard sent longer ago than the window: "timing", a warning; no mismatch."""
    ls = Lockstep("px4", "paper", stall=(1.5, 1.9))
    ls.run(3.0)
    s = ls.summary()
    assert s["mismatched"] == 0 and s["timing"] >= 2 and 0.1 < s["timing_delay_max_s"] < 0.5, s
    ev, = ls.events("echo_timing")
    assert ev["severity"] == 4 and not ls.events("echo_mismatch")


def test_a_stream_the_guard_stopped_sending_is_not_judged():
    """PX4 leaves OFFBOARD COM_OF_LOSS_T after the last setpoint and says so only in its next
    HEARTBEAT: echoes more than 0.5 s after the last setpoint sent are not judged.  An ArduPilot
    goto (a position alone) is held without a stream and stays judged."""
    h = hist((0.8, ref((1.0, 0, -5))))
    vd = match(echo(1.45, (7.0, 0, -5)), h, PX4, 0.1, 0.0)
    assert vd.status == "skipped" and vd.reason == "setpoints stopped"
    assert match(echo(1.25, (7.0, 0, -5)), h, PX4, 0.1, 0.0).status == "mismatch"
    e = echo(3.0, (ap_round_trip(1.0), 0.0, ap_round_trip(-5.0)), mask=0x0DF8)
    assert match(e, hist((0.8, ref((1.0, 0.0, -5.0)))), AP, 0.1, 0.0025).status == "match"


def test_the_status_line_says_the_echo_apart_from_the_flag():
    from mavguard.proxy.status import StatusStage

    class NoEstimators:
        def get(self, sysid):
            return None

    ls = Lockstep("px4", "paper", tamper=shift_position(0.05, 1.0))
    lines = []
    status = StatusStage(NoEstimators(), 1.0, write=lines.append)
    status.attach(ls.guard)
    ls.guard.connect(lambda: None, dict)
    ls.run(0.8)
    doc = status.emit()
    ls.run(0.6)
    status.emit()
    assert "| echo ok 6/6 |" in lines[0] and "| echo MISMATCH |" in lines[1]
    assert doc["vehicles"]["1"]["echo"]["matched"] == 6  # /guard/status carries the stage's entry


def test_a_mode_change_of_the_vehicles_own_withdraws_the_evidence_it_caused():
    """PX4 takes HOLD itself (an RC switch) while the GCS streams: its echoes are the hold point
    until the HEARTBEAT says so; that evidence is withdrawn then, and said so."""
    ls = Lockstep("px4", "paper")
    ls.run(1.55)
    v = ls.vehicle
    v.request_mode("hold")  # the vehicle's own decision, no command on the link
    ls.run(1.5)
    s = ls.summary()
    ev = ls.events("echo_mismatch")
    wd = ls.events("echo_withdrawn")
    assert len(ev) == 1 and len(wd) == 1 and s["withdrawn"] == 1 and s["evidence"] is False, s
    assert wd[0]["mode"] == "auto.loiter" and 1.55 <= wd[0]["since"] <= 1.7
    assert s["skipped"].get("not following setpoints", 0) >= 5  # judged no more once the HEARTBEAT said so
