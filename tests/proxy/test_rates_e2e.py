"""The guard's telemetry against a GCS's rate requests, through the real stack.

mock vehicle (PX4 and ArduPilot faces, real time) <- mavguard proxy <- a pymavlink GCS
that asks for the position stream at 2 Hz every 5 s, or MAVProxy with its periodic
REQUEST_DATA_STREAM (ALL at 4 Hz, every 15 s).  The guard's LOCAL_POSITION_NED must stay
at its 50 Hz (+-5 %) and the GCS must still get every frame the vehicle sends.
"""

from __future__ import annotations

import time

import pytest
from pymavlink import mavutil

from mavguard.testing import start_mavproxy
from sitl_mock.testing import wait_until

M = mavutil.mavlink
RATE = 50.0
pytestmark = pytest.mark.slow


class GcsLog:
    """What a pymavlink GCS received: LOCAL_POSITION_NED times, the vehicle's seq gaps."""

    def __init__(self, conn):
        self.conn = conn
        self.lpn: list = []  # (wall, time_boot_ms)
        self.frames = 0
        self.seq_gaps = 0
        self._last_seq = None
        self._hb = 0.0

    def pump(self, until: float, heartbeat: bool = True) -> None:
        while time.monotonic() < until:
            now = time.monotonic()
            if heartbeat and now - self._hb >= 1.0:
                self._hb = now
                self.conn.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            m = self.conn.recv_match(blocking=True, timeout=0.05)
            if m is None or m.get_type() == "BAD_DATA":
                continue
            if (m.get_srcSystem(), m.get_srcComponent()) == (1, 1):
                self.frames += 1
                s = m.get_seq()
                if self._last_seq is not None and s != (self._last_seq + 1) & 0xFF:
                    self.seq_gaps += 1
                self._last_seq = s
                if m.get_type() == "LOCAL_POSITION_NED":
                    self.lpn.append((now, m.time_boot_ms))

    def rate(self, since_wall: float) -> float:
        """LOCAL_POSITION_NED per vehicle second from ``since_wall`` on."""
        ts = [t for w, t in self.lpn if w >= since_wall]
        return (len(ts) - 1) / ((ts[-1] - ts[0]) / 1000.0) if len(ts) > 2 else 0.0

    def recent_rate(self, window: float = 1.0) -> float:
        return self.rate(time.monotonic() - window)


def ask_2hz(conn) -> None:
    """The position at 2 Hz, both ways a GCS asks (PX4 ignores REQUEST_DATA_STREAM)."""
    conn.mav.command_long_send(1, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                               M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 500000, 0, 0, 0, 0, 0)
    conn.mav.request_data_stream_send(1, 1, M.MAV_DATA_STREAM_POSITION, 2, 1)


def wait_for_guard_rate(log: GcsLog, timeout: float = 20.0) -> None:
    def ok():
        log.pump(time.monotonic() + 0.2)
        return log.recent_rate() > 0.9 * RATE
    wait_until(ok, timeout, interval=0.0, what="the guard's 50 Hz")


@pytest.mark.parametrize("face", ["px4", "ardupilot"])
def test_a_gcs_asking_for_2hz_every_5s_leaves_the_guard_at_its_rate(face, sitl_vehicle, mavguard_proxy):
    veh = sitl_vehicle(face, speed=1.0, plant="paper")
    guard = mavguard_proxy(veh.client_url, duration=120)
    conn = mavutil.mavlink_connection(guard.client_url, source_system=255, source_component=190)
    try:
        log = GcsLog(conn)
        wait_for_guard_rate(log)
        start = time.monotonic()
        for k in range(3):  # at 0, 5 and 10 s; measured until 14 s
            ask_2hz(conn)
            log.pump(start + 5.0 * (k + 1) if k < 2 else start + 14.0)
        rate = log.rate(start)
    finally:
        conn.close()
    summary = guard.stop()
    v = summary["vehicles"]["1"]
    print(f"\n{face}: the GCS received LOCAL_POSITION_NED at {rate:.2f} Hz over 14 s with 2 Hz requests every "
          f"5 s; guard telemetry {v['telemetry_rate_hz']} Hz; GCS requests {v['gcs_rate_requests']}, "
          f"rewritten {v['gcs_rate_requests_rewritten']}; vehicle frames {log.frames}, seq gaps {log.seq_gaps}")
    assert rate == pytest.approx(RATE, rel=0.05)
    assert v["telemetry_rate_hz"] == pytest.approx(RATE, rel=0.05)
    assert v["gcs_rate_requests_rewritten"] >= (6 if face == "ardupilot" else 3)
    assert log.seq_gaps == 0  # every frame the vehicle sent reached the GCS


@pytest.mark.parametrize("face", ["px4", "ardupilot"])
def test_mavproxys_periodic_requests_leave_the_guard_at_its_rate(face, sitl_vehicle, mavguard_proxy, tmp_path):
    veh = sitl_vehicle(face, speed=1.0, plant="paper")
    guard = mavguard_proxy(veh.client_url, duration=120)
    conn = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255, source_component=190)
    port = conn.port.getsockname()[1]
    mp = start_mavproxy(guard.client_url, out=f"udpout:127.0.0.1:{port}", work_dir=tmp_path / "mavproxy")
    try:
        t_mp = time.monotonic()
        log = GcsLog(conn)
        wait_for_guard_rate(log, timeout=30.0)
        start = time.monotonic()
        # MAVProxy asks every 15 s (its msg_period) once it has seen the vehicle: two requests
        # on ArduPilot; PX4 ignores them (the guard forwards them as they are), one is enough
        log.pump(max(start + 12.0, t_mp + (32.0 if face == "ardupilot" else 17.0)))
        rate, span = log.rate(start), time.monotonic() - start
        assert mp.proc.poll() is None, mp.output()[-2000:]
    finally:
        conn.close()
        mp.stop()
    summary = guard.stop()
    v = summary["vehicles"]["1"]
    print(f"\n{face} with MAVProxy: LOCAL_POSITION_NED at {rate:.2f} Hz over {span:.0f} s; guard telemetry "
          f"{v['telemetry_rate_hz']} Hz; GCS requests {v['gcs_rate_requests']}, rewritten "
          f"{v['gcs_rate_requests_rewritten']}")
    assert rate == pytest.approx(RATE, rel=0.05)
    assert v["telemetry_rate_hz"] == pytest.approx(RATE, rel=0.05)
    if face == "ardupilot":  # PX4 ignores REQUEST_DATA_STREAM: nothing to merge
        assert v["gcs_rate_requests_rewritten"] >= 2
