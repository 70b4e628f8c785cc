"""A GCS's rate requests merged with the guard's needs (rates.py, telemetry.py): no sockets.

The merger is driven with byte strings, as the GCS link hands them to the forwarding
loop; the last tests put it between a GCS and the mock vehicle in memory, lockstep, on
both faces.
"""

from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from mavguard.protocol import split
from mavguard.protocol.signing import mavlink_timestamp, signature_valid
from mavguard.proxy.guard import VEHICLE
from mavguard.proxy.rates import RateLink, RateMerger, effective_rate, msgids
from mavguard.proxy.telemetry import TelemetryStage

from .helpers import Harness, attitude, heartbeat, lpn, pack

KEY = bytes(range(32))
LPN = M.MAVLINK_MSG_ID_LOCAL_POSITION_NED
ATT = M.MAVLINK_MSG_ID_ATTITUDE
ARDUPILOT = dict(custom_mode=4, autopilot=3)


class EventLog:
    """The alert stage's part the tests read: every event as a log line."""

    def attach(self, guard):
        self.guard = guard

    def event(self, ev):
        self.guard.log(ev)


def signed(data, key):
    """``data`` (one frame) as the vehicle would sign it."""
    from mavguard.protocol.signing import mavlink_timestamp, sign_frame

    return sign_frame(data, key, 0, mavlink_timestamp())


def make(ardupilot=False, rate=50.0, **opts):
    tel = TelemetryStage(rate)
    h = Harness([tel, EventLog()], **opts)
    h.telemetry = tel
    hb = heartbeat(**(ARDUPILOT if ardupilot else {}))
    h.from_vehicle(signed(hb, opts["signing_key"]) if opts.get("signing_key") else hb)
    h.outbox()
    return h, RateMerger(tel)


def gcs_mav(key=None):
    mav = M.MAVLink(None, 255, 190)
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.sign_outgoing = True
        mav.signing.link_id = 0
        mav.signing.timestamp = mavlink_timestamp()
    return mav


def interval(mid, iv, ts=1, tc=1, mav=None, cmd_int=False):
    mav = mav or gcs_mav()
    if cmd_int:
        msg = mav.command_int_encode(ts, tc, 0, 511, 0, 0, mid, iv, 0, 0, 0, 0, 0)
    else:
        msg = mav.command_long_encode(ts, tc, 511, 0, mid, iv, 0, 0, 0, 0, 0)
    return bytes(msg.pack(mav))


def stream(sid, hz, start=1, ts=1, tc=1, mav=None):
    mav = mav or gcs_mav()
    return bytes(mav.request_data_stream_encode(ts, tc, sid, hz, start).pack(mav))


def decode_all(data, key=None):
    mav = M.MAVLink(None)
    if key is not None:
        mav.signing.secret_key = key
    out = []
    for it in split(data):
        out.append(mav.parse_char(it.raw))
    return out


def summary(h):
    return h.guard.summary(h.guard.vehicles[1])


# -- PX4: SET_MESSAGE_INTERVAL -----------------------------------------------------------

@pytest.mark.parametrize("cmd_int", [False, True])
def test_a_lower_interval_is_forwarded_at_the_guards_rate(cmd_int):
    h, mg = make()
    src = interval(LPN, 500000, cmd_int=cmd_int)  # the GCS wants 2 Hz
    out = mg.admit(src)
    assert out != src
    (m,) = decode_all(out)
    assert (m.command, m.param1, m.param2) == (511, LPN, 20000.0)
    assert (m.get_srcSystem(), m.get_srcComponent(), m.get_seq()) == (255, 190, 0)  # the GCS's header
    assert (m.target_system, m.target_component) == (1, 1)
    doc = summary(h)
    assert (doc["gcs_rate_requests"], doc["gcs_rate_requests_rewritten"]) == (1, 1)
    h.guard.tick(h.clock())
    assert len(h.events("gcs_rate_merged")) == 1
    mg.admit(interval(LPN, -1, cmd_int=cmd_int))  # stop: rewritten too, logged no more
    mg.admit(interval(ATT, 0, cmd_int=cmd_int))  # the default: rewritten
    h.guard.tick(h.clock())
    assert summary(h)["gcs_rate_requests_rewritten"] == 3
    assert len(h.events("gcs_rate_merged")) == 1


def test_requests_that_do_not_lower_the_guards_streams_pass_as_they_are():
    h, mg = make()
    for data in (interval(LPN, 10000),  # 100 Hz: more than the guard needs
                 interval(LPN, 20000),  # the same
                 interval(M.MAVLINK_MSG_ID_VFR_HUD, 1000000),  # not a stream the guard needs
                 interval(LPN, 500000, tc=191),  # another component (the guard, as the GCS sees it)
                 interval(LPN, 500000, ts=7),  # a vehicle the guard has not heard
                 stream(M.MAV_DATA_STREAM_POSITION, 2),  # PX4 ignores REQUEST_DATA_STREAM
                 pack(M.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3), 255, 190)):
        assert mg.admit(data) is data
    assert summary(h)["gcs_rate_requests_rewritten"] == 0


def test_a_datagram_of_several_frames_is_rewritten_in_place():
    h, mg = make()
    hb = pack(M.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3), 255, 190)
    src = hb + interval(LPN, 500000) + hb
    out = mg.admit(src)
    a, b, c = decode_all(out)
    assert a.get_type() == c.get_type() == "HEARTBEAT" and b.param2 == 20000.0


def test_the_guard_asks_again_for_the_higher_of_its_need_and_the_gcs_request():
    h, mg = make()
    mg.admit(interval(LPN, 10000))  # the GCS: 100 Hz, forwarded
    for k in range(60):  # the vehicle sends 10 Hz: the guard asks again
        h.clock.t += 0.1
        h.from_vehicle(attitude(0.1 * k), lpn(0.1 * k))
        h.guard.tick(h.clock.t)
    cmds = [(m.param1, m.param2) for d, m in h.decoded_outbox() if d == VEHICLE and m.get_type() == "COMMAND_LONG"
            and m.command == 511]
    assert (LPN, 10000.0) in cmds and (ATT, 20000.0) in cmds  # never below what the GCS got
    assert (LPN, 20000.0) not in cmds
    # a reboot forgets what the GCS asked for: the guard's own rate again
    h.from_vehicle(lpn(0.05))
    h.from_vehicle(heartbeat())
    cmds = [(m.param1, m.param2) for d, m in h.decoded_outbox() if d == VEHICLE and m.get_type() == "COMMAND_LONG"
            and m.command == 511]
    assert cmds == [(LPN, 20000.0), (ATT, 20000.0)]


def test_the_vehicles_answer_to_a_gcs_request_is_not_the_guards():
    h, _ = make()
    ack = pack(M.MAVLink_command_ack_message(511, 4, 0, 0, 255, 190))  # FAILED, to the GCS
    h.from_vehicle(ack)
    assert not h.events("rate_refused")
    h.from_vehicle(pack(M.MAVLink_command_ack_message(511, 4, 0, 0, 255, 191)))  # to the guard
    assert h.events("rate_refused")


# -- ArduPilot: REQUEST_DATA_STREAM --------------------------------------------------------

def test_ardupilot_position_and_extra1_below_the_guards_rate_are_raised():
    h, mg = make(ardupilot=True)
    (m,) = decode_all(mg.admit(stream(M.MAV_DATA_STREAM_POSITION, 2)))
    assert (m.req_stream_id, m.req_message_rate, m.start_stop) == (6, 50, 1)
    (m,) = decode_all(mg.admit(stream(M.MAV_DATA_STREAM_EXTRA1, 0, start=0)))  # stop
    assert (m.req_stream_id, m.req_message_rate, m.start_stop) == (10, 50, 1)
    for data in (stream(M.MAV_DATA_STREAM_EXTRA2, 2), stream(M.MAV_DATA_STREAM_POSITION, 60),
                 stream(M.MAV_DATA_STREAM_POSITION, 2, start=2)):  # start_stop 2: ArduPilot ignores it
        assert mg.admit(data) is data
    assert summary(h)["gcs_rate_requests_rewritten"] == 2


def test_ardupilot_all_streams_is_followed_by_the_guards_groups():
    h, mg = make(ardupilot=True)
    src = stream(M.MAV_DATA_STREAM_ALL, 4)  # MAVProxy's periodic request
    out = mg.admit(src)
    assert out.startswith(src)  # forwarded as it is: the other groups at the GCS's 4 Hz
    msgs = decode_all(out)
    assert [(m.req_stream_id, m.req_message_rate, m.start_stop) for m in msgs] == [(0, 4, 1), (6, 50, 1),
                                                                                  (10, 50, 1)]
    assert all((m.get_srcSystem(), m.get_srcComponent()) == (255, 190) for m in msgs)
    h.guard.tick(h.clock())
    ev = h.events("gcs_rate_merged")
    assert len(ev) == 1 and "ALL at 4 Hz" in ev[0]["text"]


def test_ardupilot_reasks_never_below_a_faster_gcs_stream():
    h, mg = make(ardupilot=True)
    assert mg.admit(stream(M.MAV_DATA_STREAM_POSITION, 100)) is not None
    for k in range(60):
        h.clock.t += 0.1
        h.from_vehicle(attitude(0.1 * k), lpn(0.1 * k))
        h.guard.tick(h.clock.t)
    asked = {(m.req_stream_id, m.req_message_rate) for d, m in h.decoded_outbox()
             if d == VEHICLE and m.get_type() == "REQUEST_DATA_STREAM"}
    assert asked == {(6, 100), (10, 50)}


def test_ardupilot_set_message_interval_rules():
    assert effective_rate(3, 20000) == 50.0
    assert effective_rate(3, 19999) == pytest.approx(1000 / 19)  # integer milliseconds
    assert effective_rate(3, -1) == 0.0 and effective_rate(3, -2) == 1000.0  # -2: below 1 ms -> 1 ms
    assert effective_rate(3, 0) is None and effective_rate(12, 0) is None  # the default
    assert effective_rate(12, -2) == 0.0  # PX4: any negative stops
    h, mg = make(ardupilot=True)
    assert mg.admit(interval(LPN, -2)) is not None  # 1 kHz on ArduPilot: passes
    (m,) = decode_all(mg.admit(interval(LPN, -1)))
    assert m.param2 == 20000.0


# -- signing ---------------------------------------------------------------------------

def test_a_signed_request_is_re_signed_with_its_link_id_and_timestamp():
    h, mg = make(signing_key=KEY)
    mav = gcs_mav(KEY)
    src = interval(LPN, 500000, mav=mav)
    (orig,) = split(src)
    out = mg.admit(src)
    (new,) = split(out)
    assert new.signed and signature_valid(new, KEY)
    assert (new.link_id, new.timestamp) == (orig.link_id, orig.timestamp)
    (m,) = decode_all(out, KEY)
    assert m.param2 == 20000.0


def test_signed_all_streams_follow_ups_are_signed_by_the_guard():
    h, mg = make(ardupilot=True, signing_key=KEY)
    out = mg.admit(stream(M.MAV_DATA_STREAM_ALL, 4, mav=gcs_mav(KEY)))
    frames = split(out)
    assert len(frames) == 3 and all(f.signed and signature_valid(f, KEY) for f in frames)
    assert frames[1].timestamp < frames[2].timestamp


def test_a_signed_request_without_the_key_passes_and_is_reported():
    h, mg = make()
    src = interval(LPN, 500000, mav=gcs_mav(KEY))
    assert mg.admit(src) is src
    h.guard.tick(h.clock())
    assert summary(h)["gcs_rate_requests_refused"] == 1
    assert h.events("gcs_rate_not_merged")


def test_a_signed_request_that_does_not_verify_is_never_re_signed():
    h, mg = make(signing_key=KEY)
    src = interval(LPN, 500000, mav=gcs_mav(bytes(32)))
    assert mg.admit(src) is src
    assert summary(h)["gcs_rate_requests_refused"] == 1


# -- the hot path's helpers ---------------------------------------------------------------

def test_msgids_walks_headers_and_gives_up_on_anything_else():
    hb = pack(M.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3), 255, 190)
    v1 = pack(M.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3), 255, 190, v1=True)
    assert msgids(hb + interval(LPN, 1) + v1) == [0, 76, 0]
    assert msgids(b"\x00" + hb) is None and msgids(hb[:-1]) is None


class _Link:
    def __init__(self, items):
        self.items = list(items)
        self.url = "udpin:x"

    def recv_one(self):
        return self.items.pop(0) if self.items else None

    def counters(self):
        return {"rx": 1}


def test_rate_link_passes_what_the_merger_returns():
    h, mg = make()
    link = RateLink(_Link([interval(LPN, 500000)]), mg.admit)
    (m,) = decode_all(link.recv_one())
    assert m.param2 == 20000.0 and link.recv_one() is None
    assert link.url == "udpin:x" and link.counters() == {"rx": 1}


# -- lockstep with the mock vehicle: a GCS asking for 2 Hz every 5 s ------------------------

def lockstep(face, requests, seconds=16.0, every=5.0):
    """GCS -> merger -> mock vehicle -> guard (and GCS), in memory, at real time; the GCS
    sends ``requests`` (bytes) at 1 s and then every ``every`` s.  Returns the
    LOCAL_POSITION_NED times the GCS received and the guard's summary."""
    from sitl_mock.vehicle import STEP_US, Vehicle, VehicleConfig

    veh = Vehicle(VehicleConfig(autopilot=face, plant="paper"))
    tel = TelemetryStage(50.0)
    h = Harness([tel])
    mg = RateMerger(tel)
    mav = M.MAVLink(None)
    got = []
    seq_gaps = 0
    last_seq = None
    next_req, next_tick = 1.0, 0.0
    for _ in range(int(round(seconds * 1e6 / STEP_US))):
        veh.step()
        t = veh.t
        h.clock.t = 1000.0 + t
        for data in veh.take_outbox():
            h.from_vehicle(data)  # the guard reads it ...
            for it in split(data):  # ... and the GCS gets it, every frame
                m = mav.parse_char(it.raw)
                if (m.get_srcSystem(), m.get_srcComponent()) == (1, 1):
                    if last_seq is not None and m.get_seq() != (last_seq + 1) & 0xFF:
                        seq_gaps += 1
                    last_seq = m.get_seq()
                if m.get_type() == "LOCAL_POSITION_NED":
                    got.append(m.time_boot_ms)
        if t >= next_tick:
            h.guard.tick(h.clock.t)
            next_tick += 0.1
        if t >= next_req:
            next_req += every
            for r in requests:
                veh.receive(mg.admit(r))
        for direction, data in h.outbox():
            if direction == VEHICLE:
                veh.receive(data)
    return got, h.guard.summary(h.guard.vehicles[1]), seq_gaps


def rate_between(times_ms, t0, t1):
    n = sum(1 for t in times_ms if t0 * 1000 <= t < t1 * 1000)
    return n / (t1 - t0)


TWO_HZ = {"px4": [interval(LPN, 500000)],
          "ardupilot": [stream(M.MAV_DATA_STREAM_POSITION, 2), interval(LPN, 500000)]}


@pytest.mark.parametrize("face", ["px4", "ardupilot"])
def test_lockstep_a_gcs_asking_for_2hz_every_5s_leaves_the_guard_50hz(face):
    got, doc, gaps = lockstep(face, TWO_HZ[face])
    rate = rate_between(got, 2.0, 16.0)
    assert rate == pytest.approx(50.0, rel=0.05)
    assert doc["gcs_rate_requests_rewritten"] == len(TWO_HZ[face]) * 4
    assert gaps == 0


def test_lockstep_mavproxy_all_streams_at_4hz_leaves_the_guard_50hz():
    got, doc, _ = lockstep("ardupilot", [stream(M.MAV_DATA_STREAM_ALL, 4)], seconds=17.0, every=15.0)
    assert rate_between(got, 2.0, 17.0) == pytest.approx(50.0, rel=0.05)
    assert doc["gcs_rate_requests_rewritten"] == 2  # at 1 s and 16 s


def test_lockstep_without_the_merger_the_gcs_would_win():
    """The reason for all of it: forwarded unchanged, the 2 Hz request takes the stream."""
    from sitl_mock.vehicle import Vehicle, VehicleConfig

    veh = Vehicle(VehicleConfig(autopilot="px4", plant="paper"))
    assert not math.isnan(veh.t)
    veh.receive(interval(LPN, 20000))
    veh.receive(interval(LPN, 500000))
    assert veh.stream_interval_us(LPN) == 500000
