"""Every setpoint form a GCS sends, against the mock's interpretation and the guard's.

For each face (PX4, ArduPilot), message (SET_POSITION_TARGET_LOCAL_NED,
SET_POSITION_TARGET_GLOBAL_INT), coordinate frame and type_mask in the table, one
setpoint goes to an in-memory mock vehicle (sitl_mock, its own copy of the autopilots'
rules and Location math) and to the guard (fed the same vehicle's telemetry:
HEARTBEAT, GPS_GLOBAL_ORIGIN, HOME_POSITION, ATTITUDE, LOCAL_POSITION_NED):

* the mock accepts it -> the guard's reference is the mock's target (position to 1 cm,
  velocity and acceleration to float32), with the same groups present;
* the mock rejects it and keeps its setpoint (PX4) -> the guard's reason ends in
  "(rejected)" (it keeps its reference too); the mock stops (ArduPilot) -> the guard's
  reference is unknown; terrain altitudes -> unknown to the guard (it does not model them).

Then each accepted form is rewritten by the guard with a correction, in the GCS's form,
and the mock's reading of the rewritten frame must be the corrected local target.
No sockets, no processes.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from mavguard.protocol.frames import split
from mavguard.proxy import compensate
from mavguard.proxy.events import Setpoint
from mavguard.proxy.geodesy import LOCATION_SCALING_FACTOR, ardupilot_latlon, ardupilot_ne
from sitl_mock.location import ardupilot_offset, ardupilot_vector_from_origin_ne
from sitl_mock.vehicle import Vehicle, VehicleConfig

from .helpers import Harness

POS, VEL, ACC, FORCE, YAW, YAW_RATE = 0x007, 0x038, 0x1C0, 0x200, 0x400, 0x800
MASKS = {
    "pos": VEL | ACC | YAW_RATE,
    "pos+yaw": VEL | ACC | YAW_RATE & ~YAW,
    "vel": POS | ACC | YAW | YAW_RATE,
    "vel+yawrate": POS | ACC | YAW,
    "acc": POS | VEL | YAW | YAW_RATE,
    "pos+vel": ACC | YAW | YAW_RATE,
    "pos+vel+acc": YAW | YAW_RATE,
    "vel+acc": POS | YAW | YAW_RATE,
    "pos+acc": VEL | YAW | YAW_RATE,
    "none": POS | VEL | ACC | YAW | YAW_RATE,
    "force": POS | VEL | FORCE | YAW | YAW_RATE,
    "x only": 0x006 | VEL | ACC | YAW | YAW_RATE,
}
LOCAL_FRAMES = (1, 7, 8, 9, 12)
GLOBAL_FRAMES = (0, 3, 5, 6, 10, 11, 1)
POSE = dict(initial_position=(3.0, -2.0, -5.0), initial_yaw=0.7)
TARGET_NED = (12.5, -7.25, -9.0)  # where the global setpoints point (m from the origin)
VALUES = dict(pos=(1.5, -0.5, -0.75), vel=(0.4, -0.3, 0.2), acc=(0.25, 0.1, -0.15), yaw=0.3, yaw_rate=0.1)


def _vehicle(autopilot):
    mode = "offboard" if autopilot == "px4" else "guided"
    return Vehicle(VehicleConfig(autopilot=autopilot, plant="paper", airborne=True, initial_mode=mode, **POSE))


def _pack(msg, sysid=255, compid=190):
    return bytes(msg.pack(M.MAVLink(None, sysid, compid)))


def _global_target(v):
    """lat_int, lon_int and the AMSL / relative altitudes of TARGET_NED, by the mock's origin."""
    o_lat, o_lon, o_alt_mm = v.origin_latlon()
    lat, lon = ardupilot_offset(o_lat, o_lon, TARGET_NED[0], TARGET_NED[1])
    amsl = o_alt_mm / 1000.0 - TARGET_NED[2]
    return lat, lon, amsl, amsl - v.config.home_alt


def _setpoint(v, kind, frame, mask):
    vx = VALUES
    if kind == "local":
        return M.MAVLink_set_position_target_local_ned_message(
            0, 1, 1, frame, mask, *vx["pos"], *vx["vel"], *vx["acc"], vx["yaw"], vx["yaw_rate"])
    lat, lon, amsl, rel = _global_target(v)
    alt = rel if frame in (3, 6) else amsl
    return M.MAVLink_set_position_target_global_int_message(
        0, 1, 1, frame, mask, lat, lon, alt, *vx["vel"], *vx["acc"], vx["yaw"], vx["yaw_rate"])


def _guard_for(v, autopilot):
    """A guard that has seen what the daemon would have: heartbeat, origin, home, pose."""
    h = Harness([])
    for _ in range(3):
        v.step()
    ap = 12 if autopilot == "px4" else 3
    custom = (6 << 16) if autopilot == "px4" else 4
    h.from_vehicle(_pack(M.MAVLink_heartbeat_message(2, ap, 0x81, custom, 4, 3), 1, 1))
    v.take_outbox()
    v.receive(_pack(M.MAVLink_command_long_message(1, 1, 512, 0, 49, 0, 0, 0, 0, 0, 0)))
    v.receive(_pack(M.MAVLink_command_long_message(1, 1, 512, 0, 242, 0, 0, 0, 0, 0, 0)))
    enc = v.encoder
    tel = [enc.pack(v._build(M.MAVLINK_MSG_ID_ATTITUDE)), enc.pack(v._build(M.MAVLINK_MSG_ID_LOCAL_POSITION_NED))]
    for data in v.take_outbox() + tel:
        h.from_vehicle(data)
    return h


def _mock_reads(v, data):
    """(outcome, Setpoint) of the mock for one datagram: accepted / stop / keep."""
    before = v.external
    rej, ign = v.counters["setpoints_rejected"], v.counters["setpoints_ignored"]
    v.receive(data)
    if v.counters["setpoints_rejected"] > rej or v.counters["setpoints_ignored"] > ign:
        return ("keep" if v.external is before else "stop"), v.external
    return "accepted", v.external


CASES = [(ap, "local", f, m) for ap in ("px4", "ardupilot") for f in LOCAL_FRAMES for m in MASKS] + \
        [(ap, "global", f, m) for ap in ("px4", "ardupilot") for f in GLOBAL_FRAMES for m in MASKS]


@pytest.mark.parametrize("autopilot,kind,frame,mask_name", CASES)
def test_every_form_is_read_as_the_autopilot_reads_it(autopilot, kind, frame, mask_name):
    v = _vehicle(autopilot)
    h = _guard_for(v, autopilot)
    mask = MASKS[mask_name]
    data = _pack(_setpoint(v, kind, frame, mask))
    outcome, target = _mock_reads(v, data)
    h.from_gcs(data)
    g = h.guard.vehicles[1]
    ref, why = g.ref, g.ref_problem
    if outcome == "accepted":
        assert ref is not None and why is None, (outcome, why)
        for name, tol in (("position", 0.01), ("velocity", 1e-5), ("acceleration", 1e-5)):
            mine, theirs = getattr(ref, name), getattr(target, name)
            assert (mine is None) == (theirs is None), (name, mine, theirs)
            if mine is not None:
                np.testing.assert_allclose(mine, theirs, atol=tol, err_msg=name)
    elif outcome == "keep" and "terrain" not in why:
        assert why.endswith("(rejected)"), why
    else:  # ArduPilot stops; terrain: the guard does not know the terrain height
        assert ref is None and not why.endswith("(rejected)"), why


def _accepted_cases():
    return [c for c in CASES if c[2] not in (10, 11, 12)]


@pytest.mark.parametrize("autopilot,kind,frame,mask_name", _accepted_cases())
def test_a_correction_is_written_back_in_the_gcs_form(autopilot, kind, frame, mask_name):
    v = _vehicle(autopilot)
    h = _guard_for(v, autopilot)
    data = _pack(_setpoint(v, kind, frame, MASKS[mask_name]))
    outcome, target = _mock_reads(v, data)
    if outcome != "accepted":
        return
    h.from_gcs(data)
    ev = h.guard.vehicles[1]
    msg_sp = split(data)[0]
    s = Setpoint(msg_sp)
    it = s.interpreted(12 if autopilot == "px4" else 3, h.guard.context(ev, h.clock()))
    ref = it.ref
    dp, dv = np.array((0.7, -0.4, 0.2)), np.array((0.1, 0.2, -0.05))
    fwd = ref.shifted(dp=dp) if ref.position is not None else ref.shifted(dv=dv) if ref.velocity is not None \
        else ref.shifted(da=dv)
    new = compensate._rewrite(msg_sp, it.placement, ref, fwd, None)
    f = split(new)[0]
    assert f.msgid == msg_sp.msgid and f.crc_ok()
    assert M.MAVLink(None).parse_char(new).coordinate_frame == frame
    outcome2, target2 = _mock_reads(v, new)
    assert outcome2 == "accepted"
    for name in ("position", "velocity", "acceleration"):
        want, got = getattr(fwd, name), getattr(target2, name)
        assert (want is None) == (got is None), name
        if want is not None:
            np.testing.assert_allclose(got, want, atol=0.012 if name == "position" else 1e-5, err_msg=name)


def test_ardupilot_location_math_guard_and_mock_agree_to_a_centimetre_over_kilometres():
    """The guard's conversion (geodesy) and the mock's (sitl_mock.location, from Location.cpp),
    written apart, over +-5 km about a mid-latitude origin."""
    o_lat, o_lon = 473977420, 85455940
    rng = np.random.default_rng(7)
    for n, e in rng.uniform(-5000, 5000, size=(200, 2)):
        lat, lon = ardupilot_offset(o_lat, o_lon, n, e)
        assert ardupilot_ne(o_lat, o_lon, lat, lon) == pytest.approx(
            ardupilot_vector_from_origin_ne(o_lat, o_lon, lat, lon), abs=2e-3)
        lat2, lon2 = ardupilot_latlon(o_lat, o_lon, n, e)
        n2, e2 = ardupilot_ne(o_lat, o_lon, lat2, lon2)
        half = 0.5 * LOCATION_SCALING_FACTOR + 1e-3
        assert abs(n2 - n) <= half and abs(e2 - e) <= half


def test_a_naive_tangent_plane_is_off_by_decimetres_at_kilometres():
    """Why the guard repeats Location.cpp instead of a flat earth at the origin's latitude
    with WGS84's radius: the figures docs/proxy.md quotes."""
    o_lat, o_lon = 473977420, 85455940
    worst = {}
    for d in (1000.0, 3000.0, 5000.0):
        err = 0.0
        for b in np.linspace(0, 2 * math.pi, 73):
            lat, lon = ardupilot_offset(o_lat, o_lon, d * math.cos(b), d * math.sin(b))
            n, e = ardupilot_vector_from_origin_ne(o_lat, o_lon, lat, lon)
            r = 6378137.0
            nn = math.radians((lat - o_lat) * 1e-7) * r
            ee = math.radians((lon - o_lon) * 1e-7) * r * math.cos(math.radians(o_lat * 1e-7))
            err = max(err, math.hypot(nn - n, ee - e))
        worst[d] = err
    assert 0.04 < worst[1000.0] < 0.1 and 1.0 < worst[5000.0] < 2.5, worst


@pytest.mark.parametrize("frame", [7, 9])  # LOCAL_OFFSET_NED, BODY_OFFSET_NED
def test_a_refresh_in_an_offset_frame_lands_on_the_correction_after_the_vehicle_moved(frame):
    """ArduPilot reads an offset or body-offset position against its pose when the message
    arrives.  The guard's refresh (its own copy of the GCS's setpoint, corrected, sent
    between the GCS's setpoints) must therefore be written against the pose then, not the
    pose the GCS's message was read with: otherwise each refresh moves the target by
    the distance the vehicle flew since, and a one-shot offset goto runs away."""
    from mavguard.proxy.compensate import CompensateStage
    from mavguard.proxy.detect import Estimators

    v = _vehicle("ardupilot")
    h = _guard_for(v, "ardupilot")
    data = _pack(_setpoint(v, "local", frame, MASKS["pos"]))
    outcome, target = _mock_reads(v, data)
    assert outcome == "accepted"
    h.from_gcs(data)
    gv = h.guard.vehicles[1]
    sp = Setpoint(split(data)[0])
    it = sp.interpreted(3, h.guard.context(gv, h.clock()))
    ref = it.ref
    start = np.array(v.plant.state.position, float)
    for _ in range(1000):  # 2 s: the vehicle flies towards the GCS's target
        v.step()
    moved = np.array(v.plant.state.position, float) - start
    assert np.linalg.norm(moved) > 0.5
    enc = v.encoder
    v.take_outbox()
    h.clock.t += 2.0
    h.from_vehicle(enc.pack(v._build(M.MAVLINK_MSG_ID_ATTITUDE)), enc.pack(v._build(M.MAVLINK_MSG_ID_LOCAL_POSITION_NED)))
    h.outbox()
    comp = CompensateStage(Estimators(lambda m: None, "compensate"), True)
    comp.attach(h.guard)
    fwd = ref.shifted(dp=np.array((0.7, -0.4, 0.2)))
    comp._refresh_in_form(gv, sp.message(), it.placement, ref, fwd)
    sent = [d for _, d in h.outbox() if split(d)[0].msgid == 84]
    assert len(sent) == 1 and comp.refreshes == 1
    outcome2, target2 = _mock_reads(v, sent[0])
    assert outcome2 == "accepted"
    # where the vehicle now flies: the corrected target, to the pose's age in the guard
    # (the telemetry it just got) and float32 on the wire
    np.testing.assert_allclose(target2.position, fwd.position, atol=0.02)
