"""Real clients fly the mock: MAVSDK-Python (PX4 face), a pymavlink script (ArduPilot face,
GUIDED) and MAVProxy as a forwarder in between.

These are slow end-to-end tests; they run in CI.  A client package that is missing
is a FAILURE with the install recipe, never a skip: see docs/sitl_mock.md.
"""

import asyncio
import importlib.util
import math
import os
import signal
import subprocess
import sys
import time

import pytest

pytestmark = pytest.mark.slow

ALT = 2.5  # PX4's MIS_TAKEOFF_ALT; the square is flown at the takeoff altitude
SQUARE = [(3.0, 0.0), (3.0, 3.0), (0.0, 3.0), (0.0, 0.0)]
REACHED = 0.15  # m, from the vehicle's own telemetry


def need(module: str, recipe: str):
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        pytest.fail(f"{module} cannot be imported ({exc}); install it: {recipe}", pytrace=False)


import importlib  # noqa: E402


# --------------------------------------------------------------------------------------
# MAVSDK-Python against the PX4 face
# --------------------------------------------------------------------------------------

async def mavsdk_square(url: str, speed: float) -> dict:
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import OffboardAsync, PositionNedYaw
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    wall_limit = 20.0 + 60.0 / speed  # per phase, generous for a loaded machine
    out = {"corners": [], "phases": {}}
    t0 = time.monotonic()

    async def until(gen, pred, what):
        async def inner():
            async for item in gen:
                if pred(item):
                    return item
        try:
            return await asyncio.wait_for(inner(), wall_limit)
        except asyncio.TimeoutError:
            raise AssertionError(f"MAVSDK: timed out waiting for {what}") from None

    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as mavsdk:
        await mavsdk.add_any_connection(url)
        system = await mavsdk.first_autopilot(10.0)
        assert system is not None, "MAVSDK did not discover the PX4 face"
        out["phases"]["discovered"] = time.monotonic() - t0
        tel, action, offboard = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)
        await tel.set_rate_position_velocity_ned(10.0)  # SET_MESSAGE_INTERVAL (PX4 sends it at 1 Hz)
        await until(tel.subscribe_health(), lambda h: h.is_local_position_ok and h.is_home_position_ok,
                    "health")
        await action.arm()
        await action.takeoff()
        await until(tel.subscribe_position_velocity_ned(), lambda pv: pv.position.down_m < -(ALT - 0.1),
                    "takeoff altitude")
        out["phases"]["airborne"] = time.monotonic() - t0
        await offboard.set_position_ned(PositionNedYaw(0.0, 0.0, -ALT, 0.0))
        await offboard.start()
        for n, e in SQUARE:
            await offboard.set_position_ned(PositionNedYaw(n, e, -ALT, 0.0))
            pv = await until(tel.subscribe_position_velocity_ned(),
                             lambda pv: math.hypot(pv.position.north_m - n, pv.position.east_m - e) < REACHED
                             and abs(pv.position.down_m + ALT) < REACHED, f"corner {(n, e)}")
            out["corners"].append((pv.position.north_m, pv.position.east_m, pv.position.down_m))
            # MAVSDK stops streaming if the heartbeat does not show OFFBOARD: it must still be on
            assert await offboard.is_active()
        from mavsdk.plugins.telemetry import FlightMode

        out["flight_mode"] = FlightMode(int(await tel.flight_mode())).name
        await offboard.stop()
        await action.land()
        await until(tel.subscribe_armed(), lambda armed: not armed, "disarm after landing")
        out["phases"]["landed"] = time.monotonic() - t0
    return out


@pytest.mark.parametrize("speed", [1.0, 5.0])
def test_mavsdk_flies_a_square_in_offboard(sitl_vehicle, speed):
    need("mavsdk", "pip install 'mavsdk>=4.1' (or pip install -e '.[test]')")
    veh = sitl_vehicle("px4", speed=speed, plant="paper")
    t0 = time.monotonic()
    result = asyncio.run(mavsdk_square(veh.mavsdk_url, speed))
    wall = time.monotonic() - t0
    final = veh.stop()
    print(f"\nMAVSDK square at speed {speed}: {wall:.1f} s wall, phases "
          f"{ {k: round(v, 1) for k, v in result['phases'].items()} }, mode during square "
          f"{result['flight_mode']}, corners {[tuple(round(c, 3) for c in p) for p in result['corners']]}")
    assert len(result["corners"]) == 4
    assert "OFFBOARD" in result["flight_mode"].upper()
    c = final["counters"]
    assert c["setpoints"] > 0 and c["setpoints_rejected"] == 0 and c["commands_unsupported"] >= 0
    assert final["armed"] is False and final["position"][2] == 0.0


# --------------------------------------------------------------------------------------
# pymavlink against the ArduPilot face (GUIDED)
# --------------------------------------------------------------------------------------

def pymavlink_guided_flight(conn, speed: float, wall_limit: float) -> dict:
    """What a pymavlink user writes: wait for the heartbeat, GUIDED, arm, takeoff, square, land."""
    from pymavlink import mavutil

    m = mavutil.mavlink
    out = {"corners": []}

    def wait(pred, what, types):
        deadline = time.monotonic() + wall_limit
        while time.monotonic() < deadline:
            msg = conn.recv_match(type=types, blocking=True, timeout=0.2)
            if msg is not None and pred(msg):
                return msg
        raise AssertionError(f"pymavlink: timed out waiting for {what}")

    conn.wait_heartbeat(timeout=10)
    assert conn.target_system == 1
    conn.mav.request_data_stream_send(conn.target_system, conn.target_component,
                                      m.MAV_DATA_STREAM_POSITION, 10, 1)
    conn.set_mode("GUIDED")
    wait(lambda hb: hb.custom_mode == 4, "GUIDED in HEARTBEAT", "HEARTBEAT")
    conn.arducopter_arm()
    conn.motors_armed_wait()
    conn.mav.command_long_send(conn.target_system, conn.target_component, m.MAV_CMD_NAV_TAKEOFF, 0,
                               0, 0, 0, math.nan, 0, 0, ALT)
    ack = wait(lambda a: a.command == m.MAV_CMD_NAV_TAKEOFF, "takeoff ACK", "COMMAND_ACK")
    assert ack.result == m.MAV_RESULT_ACCEPTED
    wait(lambda p: p.z < -(ALT - 0.1), "takeoff altitude", "LOCAL_POSITION_NED")
    pos_only = 0b110111111000  # position only (ArduPilot GUIDED: a destination)
    for n, e in SQUARE:
        deadline = time.monotonic() + wall_limit
        while True:
            assert time.monotonic() < deadline, f"corner {(n, e)} not reached"
            conn.mav.set_position_target_local_ned_send(0, conn.target_system, conn.target_component,
                                                        m.MAV_FRAME_LOCAL_NED, pos_only, n, e, -ALT,
                                                        0, 0, 0, 0, 0, 0, 0, 0)
            p = conn.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=0.1)
            if p is not None and math.hypot(p.x - n, p.y - e) < REACHED and abs(p.z + ALT) < REACHED:
                out["corners"].append((p.x, p.y, p.z))
                break
    conn.set_mode("LAND")
    conn.motors_disarmed_wait()
    return out


@pytest.mark.parametrize("speed", [1.0, 5.0])
def test_pymavlink_script_flies_guided_on_the_ardupilot_face(sitl_vehicle, speed):
    from pymavlink import mavutil

    veh = sitl_vehicle("ardupilot", speed=speed, plant="paper")
    conn = mavutil.mavlink_connection(veh.client_url, source_system=255, source_component=190)
    conn.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    t0 = time.monotonic()
    try:
        result = pymavlink_guided_flight(conn, speed, wall_limit=20.0 + 60.0 / speed)
    finally:
        conn.close()
    wall = time.monotonic() - t0
    final = veh.stop()
    print(f"\npymavlink GUIDED square at speed {speed}: {wall:.1f} s wall, corners "
          f"{[tuple(round(c, 3) for c in p) for p in result['corners']]}")
    assert len(result["corners"]) == 4
    assert final["armed"] is False and final["counters"]["setpoints_rejected"] == 0


# --------------------------------------------------------------------------------------
# MAVProxy forwarding between a client and the mock
# --------------------------------------------------------------------------------------

MAVPROXY_RECIPE = ("pip install --no-deps 'mavproxy==1.8.75' && pip install pyserial "
                   "(the headless forwarder; see docs/sitl_mock.md)")


def test_mavproxy_forwards_without_breaking_the_vehicle(sitl_vehicle, tmp_path):
    from pymavlink import mavutil

    if importlib.util.find_spec("MAVProxy") is None:
        pytest.fail(f"MAVProxy is not installed; {MAVPROXY_RECIPE}", pytrace=False)
    need("serial", MAVPROXY_RECIPE)
    speed = 5.0
    veh = sitl_vehicle("ardupilot", speed=speed, plant="paper")
    # the client listens on a free port; MAVProxy sends to it
    client = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255, source_component=190)
    cport = client.port.getsockname()[1]
    proc = subprocess.Popen(
        [sys.executable, "-m", "MAVProxy.mavproxy", f"--master={veh.client_url}",
         f"--out=udpout:127.0.0.1:{cport}", "--daemon", "--non-interactive", "--default-modules=",
         "--no-state"],
        cwd=tmp_path, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        start_new_session=True,
        env=dict(os.environ, HOME=str(tmp_path)))  # its ~/.mavproxy state and start-up scripts: the test's
    t0 = time.monotonic()
    try:
        hb = client.wait_heartbeat(timeout=30)
        assert hb is not None, "no HEARTBEAT through MAVProxy"
        client.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        # MAVProxy asked for streams itself (REQUEST_DATA_STREAM, its streamrate 4 Hz)
        client.mav.param_request_read_send(1, 1, b"SR0_EXTRA1", -1)
        deadline = time.monotonic() + 10
        value = None
        while value is None and time.monotonic() < deadline:
            msg = client.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.5)
            if msg is not None and msg.param_id == "SR0_EXTRA1":
                value = msg.param_value
        result = pymavlink_guided_flight(client, speed, wall_limit=30.0)
        wall = time.monotonic() - t0
        assert proc.poll() is None, "MAVProxy exited"
    finally:
        client.close()
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGTERM)
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(timeout=10)
        mavproxy_out = proc.stdout.read().decode(errors="replace") if proc.stdout else ""
    final = veh.stop()
    c = final["counters"]
    print(f"\nMAVProxy in the path: GUIDED square in {wall:.1f} s wall at speed {speed}; SR0_EXTRA1 set by "
          f"MAVProxy = {value}; vehicle counters frames={c['frames']} errors="
          f"{sum(c[k] for k in ('bad_prefix', 'bad_crc', 'malformed', 'truncated'))}")
    assert len(result["corners"]) == 4, mavproxy_out[-2000:]
    assert value == 4.0  # MAVProxy's REQUEST_DATA_STREAM reached the vehicle
    assert c["bad_crc"] == c["malformed"] == c["truncated"] == 0
