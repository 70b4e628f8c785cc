"""TCP and serial endpoints: transports alone (sockets, a pty pair) and flights through the
daemon -- pymavlink over tcpin (two clients), over a serial pty, MAVSDK over tcpin, and a
tcp vehicle link that is refused, connects after backoff, is lost and comes back.

Every process and socket a test opens is closed by it; waits are bounded polls.
"""

from __future__ import annotations

import asyncio
import os
import select
import socket
import time

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as M

from mavguard.protocol.frames import frames
from mavguard.proxy.links import is_local, open_link
from mavguard.proxy.serialport import SerialLink
from mavguard.proxy.tcp import TcpIn
from mavguard.proxy.transport import LinkError
from sitl_mock.testing import MavClient, wait_until

pytestmark = pytest.mark.slow

TARGET = (1.0, -0.5, -5.0)
ARMED = M.MAV_MODE_FLAG_SAFETY_ARMED


def heartbeat(sysid=1, seq=0):
    mav = M.MAVLink(None, sysid, 1)
    mav.seq = seq
    return M.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3).pack(mav)


def pump(t, n, timeout=3.0):
    got = []
    end = time.monotonic() + timeout
    while len(got) < n and time.monotonic() < end:
        select.select([t.fileno()], [], [], 0.05)
        while (d := t.recv_one()) is not None:
            got.append(d)
    return got


# -- transports ------------------------------------------------------------------------------

def test_tcpin_several_clients_and_tcp_reconnect_with_backoff():
    srv = open_link("tcpin:127.0.0.1:0")
    port = srv.local_address[1]
    a = open_link(f"tcp:127.0.0.1:{port}")
    b = open_link(f"tcp:127.0.0.1:{port}")
    try:
        assert isinstance(srv, TcpIn) and is_local(srv) and is_local(a)
        assert a.wait_connected(3) and b.wait_connected(3)
        hb = heartbeat()
        a.send(b"\x00garbage" + hb[:7])
        a.send(hb[7:] + hb)
        b.send(hb)
        got = pump(srv, 3)
        assert got == [hb] * 3 and srv.counters()["rx_garbage_bytes"] == 8
        wait_until(lambda: srv.counters()["connected"] == 2, 3)
        srv.send(hb)  # to every client
        assert pump(a, 1) == [hb] and pump(b, 1) == [hb]
        srv.close()
        # the server is gone: the clients see it, retry with backoff, come back when it does
        pump(a, 1, 0.5)
        wait_until(lambda: a.counters()["connected"] == 0, 3, what="the loss")
        srv = open_link(f"tcpin:127.0.0.1:{port}")
        assert a.wait_connected(8), a.counters()
        c = a.counters()
        assert c["connects"] == 2 and c["disconnects"] == 1
        a.send(hb)
        assert pump(srv, 1) == [hb]
    finally:
        for t in (a, b, srv):
            t.close()


def test_tcp_to_nobody_keeps_retrying_and_send_does_not_block():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # a port nobody listens on
    t = open_link(f"tcp:127.0.0.1:{port}")
    try:
        t0 = time.monotonic()
        t.send(heartbeat())
        assert time.monotonic() - t0 < 0.05
        wait_until(lambda: t.counters()["connect_failures"] >= 2, 3)
        assert t.counters()["tx_errors"] == 1 and "refused" in (t.counters()["last_error"] or "").lower()
    finally:
        t.close()


def test_serial_over_a_pty_pair_frames_both_ways():
    master, slave = os.openpty()
    path = os.ttyname(slave)
    t = open_link(f"serial:{path}:115200")
    try:
        assert isinstance(t, SerialLink) and is_local(t) and t.url == f"serial:{path}:115200"
        hb = heartbeat()
        os.write(master, b"\xfe\x05noise" + hb[:10])
        os.write(master, hb[10:] + hb)
        assert pump(t, 2) == [hb, hb]
        t.send(hb)
        deadline = time.monotonic() + 3
        got = b""
        while len(got) < len(hb) and time.monotonic() < deadline:
            if select.select([master], [], [], 0.05)[0]:
                got += os.read(master, 1024)
        assert got == hb
    finally:
        t.close()
        os.close(master)
        os.close(slave)


def test_serial_mistakes_are_link_errors():
    with pytest.raises(LinkError, match="cannot open serial:/dev/no-such-tty:57600"):
        open_link("serial:/dev/no-such-tty:57600")
    with pytest.raises(LinkError, match="expected serial:DEVICE:BAUD"):
        open_link("serial:57600")


# -- flights through the daemon ------------------------------------------------------------------

class PtyMav(mavutil.mavfile):
    """pymavlink on the master end of a pty (the guard opens the slave as a serial port)."""

    def __init__(self, fd):
        os.set_blocking(fd, False)
        super().__init__(fd, "pty", source_system=255, source_component=190)

    def recv(self, n=None):
        try:
            return os.read(self.fd, n or 4096)
        except (BlockingIOError, OSError):
            return b""

    def write(self, buf):
        os.write(self.fd, buf)

    def close(self):
        pass


class PtyClient(MavClient):
    def __init__(self, fd):  # MavClient's methods over a PtyMav
        self.mavutil = mavutil
        self.conn = PtyMav(fd)
        self.mav = self.conn.mav
        self.target_system, self.target_component = 1, 1
        self.heartbeat()


def fly(client, seconds=3.0, timeout=25.0):
    """Take OFFBOARD, arm, stream setpoints to TARGET for ``seconds`` once in OFFBOARD."""
    m = mavutil.mavlink
    hb = None
    next_sp = next_hb = next_cmd = 0.0
    sent = 0
    offboard_at = None
    end = time.monotonic() + timeout
    while True:
        now = time.monotonic()
        assert now < end, f"no OFFBOARD flight in {timeout} s (last heartbeat {hb})"
        if offboard_at is not None and now - offboard_at >= seconds:
            return hb
        if now >= next_hb:
            client.heartbeat()
            next_hb = now + 1.0
        if now >= next_sp:
            client.setpoint(position=TARGET)
            sent += 1
            next_sp = now + 0.05
        in_offboard = hb is not None and hb.base_mode & ARMED and (hb.custom_mode >> 16) & 0xFF == 6
        if in_offboard and offboard_at is None:
            offboard_at = now
        if sent > 5 and hb is not None and not in_offboard and now >= next_cmd:
            if not hb.base_mode & ARMED:
                client.mav.command_long_send(1, 1, m.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
            else:
                client.mav.command_long_send(1, 1, m.MAV_CMD_DO_SET_MODE, 0, 1, 6, 0, 0, 0, 0, 0)
            next_cmd = now + 0.3
        while (msg := client.conn.recv_match(blocking=False)) is not None:
            if msg.get_type() == "HEARTBEAT" and msg.get_srcSystem() == 1 and msg.autopilot != m.MAV_AUTOPILOT_INVALID:
                hb = msg
        time.sleep(0.005)


def _vehicle(sitl_vehicle, speed=4.0):
    return sitl_vehicle("px4", speed=speed, airborne=True, initial_position=(0.0, 0.0, -5.0), plant="paper")


def _near(pos, tol=0.3):
    return max(abs(a - b) for a, b in zip(pos, TARGET)) < tol


def test_pymavlink_flight_over_tcpin_with_a_second_client_listening(sitl_vehicle, mavguard_proxy):
    veh = _vehicle(sitl_vehicle)
    guard = mavguard_proxy(veh.client_url, gcs="tcpin:127.0.0.1:0", duration=60.0)
    assert guard.gcs_url.startswith("tcpin:127.0.0.1:")
    url = "tcp:" + guard.gcs_url.split(":", 1)[1]
    pilot, watcher = MavClient(url), MavClient(url)
    try:
        fly(pilot, 3.0)
        seen = watcher.collect("LOCAL_POSITION_NED", 0.5)
        assert seen and seen[-1].get_srcSystem() == 1  # the vehicle's telemetry goes to every client
    finally:
        pilot.close()
        watcher.close()
    g = guard.stop()
    v = veh.stop()
    print(f"\ntcpin: {g['frames']['frames_gcs_to_vehicle']} frames to the vehicle, "
          f"{g['frames']['frames_vehicle_to_gcs']} back; garbage {g['frames']['gcs_link']['rx_garbage_bytes']} B; "
          f"vehicle at {v['position']}")
    assert _near(v["position"]) and g["frames"]["gcs_link"]["connects"] == 2
    assert g["frames"]["gcs_link"]["rx_garbage_bytes"] == 0


def test_pymavlink_flight_over_a_serial_pty(sitl_vehicle, mavguard_proxy):
    master, slave = os.openpty()
    veh = _vehicle(sitl_vehicle)
    try:
        guard = mavguard_proxy(veh.client_url, gcs=f"serial:{os.ttyname(slave)}:921600", duration=60.0)
        client = PtyClient(master)
        fly(client, 3.0)
        g = guard.stop()
    finally:
        os.close(master)
        os.close(slave)
    v = veh.stop()
    print(f"\nserial pty: {g['frames']['frames_gcs_to_vehicle']} frames to the vehicle, "
          f"{g['frames']['frames_vehicle_to_gcs']} back; vehicle at {v['position']}")
    assert _near(v["position"]) and g["frames"]["frames_vehicle_to_gcs"] > 100


def test_vehicle_over_tcp_refused_then_connected_lost_and_back(mavguard_proxy):
    """A TCP vehicle (here: a test server) that is not up when the guard starts, sends its
    frames cut anywhere and mixed with garbage, drops the connection and accepts again."""
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    guard = mavguard_proxy(f"tcp:127.0.0.1:{port}", duration=60.0)
    gcs = open_link("udpout:" + guard.gcs_url.split(":", 1)[1])
    srv = socket.socket()
    try:
        srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        srv.bind(("127.0.0.1", port))
        srv.listen(1)
        srv.settimeout(10)
        gcs.send(heartbeat(255))  # the udpin end learns the GCS
        for round_ in range(2):
            conn, _ = srv.accept()
            stream = b"".join(b"\x13\x37" + heartbeat(1, seq=i) for i in range(20))
            for i in range(0, len(stream), 7):
                conn.sendall(stream[i:i + 7])
            got = []
            deadline = time.monotonic() + 5
            while len(got) < 20 and time.monotonic() < deadline:
                select.select([gcs.fileno()], [], [], 0.05)
                got += [f for d, _ in gcs.recv() for f in frames(d) if f.sysid == 1]
            assert [f.seq for f in got] == list(range(20)), round_
            gcs.send(heartbeat(255))  # and the other way, GCS -> the TCP vehicle
            conn.settimeout(0.2)
            back, deadline = b"", time.monotonic() + 3
            while not [f for f in frames(back) if f.sysid == 255] and time.monotonic() < deadline:
                try:
                    back += conn.recv(4096)
                except socket.timeout:
                    pass
            assert [f for f in frames(back) if f.sysid == 255], round_
            conn.close()  # the vehicle drops the link: the guard reconnects
    finally:
        srv.close()
        gcs.close()
    g = guard.stop()
    vl = g["frames"]["vehicle_link"]
    print(f"\ntcp vehicle: connects {vl['connects']}, disconnects {vl['disconnects']}, refused tries "
          f"{vl['connect_failures']}, garbage dropped {vl['rx_garbage_bytes']} B")
    assert vl["connects"] >= 2 and vl["connect_failures"] >= 1 and vl["rx_garbage_bytes"] >= 2 * 40


async def _mavsdk_offboard(url, seconds):
    from mavsdk.asyncio import Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import OffboardAsync, PositionNedYaw

    # a GCS identity that sends its HEARTBEAT from the start (by default MAVSDK waits for a
    # system first, and the mock, a udpin end, learns the guard only from what it forwards)
    config = Configuration.create_manual(245, 190, True)
    async with Mavsdk(config) as mavsdk:
        await mavsdk.add_any_connection(url)
        system = await asyncio.wait_for(mavsdk.first_autopilot(20.0), 30.0)
        assert system is not None, "MAVSDK did not discover the vehicle over tcp"
        offboard = OffboardAsync(system)
        sp = PositionNedYaw(*TARGET, 0.0)
        await offboard.set_position_ned(sp)
        await ActionAsync(system).arm()
        await offboard.start()
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            await offboard.set_position_ned(sp)
            await asyncio.sleep(0.05)
        return await offboard.is_active()


def test_mavsdk_offboard_over_tcpin(sitl_vehicle, mavguard_proxy):
    """MAVSDK 4's tcpout:// client connects to the guard's tcpin end."""
    try:
        import mavsdk  # noqa: F401
    except ImportError as exc:
        pytest.fail(f"mavsdk cannot be imported ({exc}); pip install 'mavsdk>=4.1' (the test extra)", pytrace=False)
    veh = _vehicle(sitl_vehicle)
    guard = mavguard_proxy(veh.client_url, gcs="tcpin:127.0.0.1:0", duration=90.0)
    active = asyncio.run(_mavsdk_offboard("tcpout://" + guard.gcs_url.split(":", 1)[1], 3.0))
    g = guard.stop()
    v = veh.stop()
    print(f"\nMAVSDK over tcpin: offboard active {active}, vehicle at {v['position']}, "
          f"{g['frames']['frames_gcs_to_vehicle']} frames to the vehicle")
    assert active and _near(v["position"], 0.5)
