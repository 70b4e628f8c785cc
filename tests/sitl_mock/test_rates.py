"""The mock's stream rates as the firmware treats rate requests (in memory, no sockets).

PX4: mavlink_receiver.cpp MavlinkReceiver::set_message_interval; REQUEST_DATA_STREAM ignored.
ArduPilot: GCS_Common.cpp GCS_MAVLINK::handle_request_data_stream, set_message_interval,
get_interval_for_stream.  Both: the last request for a message wins.
"""

from __future__ import annotations

from pymavlink.dialects.v20 import ardupilotmega as M

from sitl_mock.vehicle import STEP_US
from tests.sitl_mock.test_sitl_vehicle import Ground, ardu, lpn_times, px4

LPN = M.MAVLINK_MSG_ID_LOCAL_POSITION_NED
ATT = M.MAVLINK_MSG_ID_ATTITUDE


def att_times(msgs):
    return [m.time_boot_ms for m in msgs if m.get_type() == "ATTITUDE"]


def test_px4_ignores_request_data_stream():
    g = Ground(px4())
    assert g.command(511, LPN, 20000) == M.MAV_RESULT_ACCEPTED
    g.send(g.mav.request_data_stream_encode(1, 1, M.MAV_DATA_STREAM_ALL, 2, 1))
    g.send(g.mav.request_data_stream_encode(1, 1, M.MAV_DATA_STREAM_POSITION, 0, 0))
    g.inbox.clear()
    assert len(lpn_times(g.run(2.0))) == 100


def test_px4_set_message_interval_last_request_wins():
    g = Ground(px4())
    assert g.command(511, LPN, 20000) == M.MAV_RESULT_ACCEPTED
    assert g.command(511, LPN, 500000) == M.MAV_RESULT_ACCEPTED  # a GCS asking for 2 Hz
    g.inbox.clear()
    assert len(lpn_times(g.run(2.0))) == 4
    assert g.command(511, M.MAVLINK_MSG_ID_HEARTBEAT, 100000) == M.MAV_RESULT_FAILED
    assert g.command(511, LPN, -2) == M.MAV_RESULT_ACCEPTED  # any negative interval stops
    g.inbox.clear()
    assert lpn_times(g.run(1.0)) == []


def test_ardupilot_request_data_stream_replaces_message_intervals_of_its_group():
    g = Ground(ardu())
    assert g.command(511, LPN, 20000) == M.MAV_RESULT_ACCEPTED
    g.inbox.clear()
    assert len(lpn_times(g.run(1.0))) == 50
    # a GCS's POSITION at 2 Hz re-initialises LOCAL_POSITION_NED's interval: 2 Hz
    g.send(g.mav.request_data_stream_encode(1, 1, M.MAV_DATA_STREAM_POSITION, 2, 1))
    g.inbox.clear()
    assert len(lpn_times(g.run(2.0))) == 4
    # ... and a SET_MESSAGE_INTERVAL after it replaces the group's rate for that message
    assert g.command(511, LPN, 20000) == M.MAV_RESULT_ACCEPTED
    g.inbox.clear()
    assert len(lpn_times(g.run(1.0))) == 50
    # MAV_DATA_STREAM_ALL at 4 Hz (MAVProxy's periodic request) re-initialises every group
    g.send(g.mav.request_data_stream_encode(1, 1, M.MAV_DATA_STREAM_ALL, 4, 1))
    g.inbox.clear()
    out = g.run(2.0)
    assert len(lpn_times(out)) == 8 and len(att_times(out)) == 8
    assert g.v.params.get("SR0_PARAMS") == 0  # ALL leaves PARAMS alone
    # start_stop other than 0 / 1: ignored
    g.send(g.mav.request_data_stream_encode(1, 1, M.MAV_DATA_STREAM_POSITION, 50, 2))
    assert g.v.params.get("SR0_POSITION") == 4


def test_ardupilot_stream_interval_is_integer_milliseconds():
    g = Ground(ardu())
    g.send(g.mav.request_data_stream_encode(1, 1, M.MAV_DATA_STREAM_POSITION, 3, 1))
    assert g.v.stream_interval_us(LPN) == 333000  # 1000 / 3 ms
    g.send(g.mav.request_data_stream_encode(1, 1, M.MAV_DATA_STREAM_POSITION, 50, 1))
    assert g.v.stream_interval_us(LPN) == 20000


def test_ardupilot_set_message_interval_rules():
    g = Ground(ardu())
    assert g.command(511, LPN, 33333) == M.MAV_RESULT_ACCEPTED
    assert g.v.stream_interval_us(LPN) == 33000  # interval_us / 1000 ms
    assert g.command(511, LPN, 500) == M.MAV_RESULT_ACCEPTED
    assert g.v.stream_interval_us(LPN) == STEP_US  # below 1 ms: 1 ms, which the mock's 2 ms step caps
    assert g.command(511, LPN, -1) == M.MAV_RESULT_ACCEPTED
    assert g.v.stream_interval_us(LPN) == -1  # stopped
    assert g.command(511, LPN, 0) == M.MAV_RESULT_ACCEPTED  # the default: SR0_POSITION (2 Hz)
    assert g.v.stream_interval_us(LPN) == 500000
    assert g.command(511, 12345, 1000) == M.MAV_RESULT_FAILED
