"""The link policy through the real daemon: a rogue on the GCS port, absurd setpoints from
the trusted GCS, strangers on the vehicle link.  Checked against what the mock vehicle
received (its --setpoint-log) and reports (HEARTBEAT, LOCAL_POSITION_NED, PARAM_VALUE).

    python -m pytest tests/proxy/test_security.py -q -s      (prints the figures)
"""

from __future__ import annotations

import json
import math
import socket
import threading
import time

import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from sitl_mock.testing import MavClient, wait_until

from .test_forwarding import Peer

pytestmark = pytest.mark.slow

HOLD = (0.0, 0.0, -5.0)
PX4_OFFBOARD = 6
ARMED = 0x80


class Rogue:
    """A second process on the GCS side: its own socket, spoofing the GCS's sysid 255."""

    def __init__(self, to):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.addr = "127.0.0.1:%d" % self.sock.getsockname()[1]
        self.to = to
        self.mav = M.MAVLink(None, 255, 190)
        self.sent = 0

    def send(self, msg):
        self.sock.sendto(bytes(msg.pack(self.mav)), self.to)
        self.sent += 1

    def close(self):
        self.sock.close()


def _setpoint(mav, p, v=(0.0, 0.0, 0.0), mask=0xDC0):  # position + velocity
    return M.MAVLink_set_position_target_local_ned_message(0, 1, 1, M.MAV_FRAME_LOCAL_NED, mask, *p, *v,
                                                           0.0, 0.0, 0.0, 0.0, 0.0)


def _events(guard, kind):
    out = []
    for line in guard.stderr_text().splitlines():
        try:
            ev = json.loads(line)
        except ValueError:
            continue
        if ev.get("event") == kind:
            out.append(ev)
    return out


class Stream:
    """The trusted GCS's setpoint stream at 20 Hz, from its own (the trusted) socket, in a
    thread, so that the vehicle never misses COM_OF_LOSS_T while the test waits; ``inject``
    queues setpoints to send once, in place of the next regular one."""

    def __init__(self, client: MavClient, hz: float = 20.0):
        self.client = client
        self.period = 1.0 / hz
        self.good = 0
        self.inject: list = []
        self._run = True
        self._t = threading.Thread(target=self._loop, daemon=True)
        self._t.start()

    def _loop(self):
        nxt = time.monotonic()
        while self._run:
            if self.inject:
                self.client.mav.send(self.inject.pop(0))
            else:
                self.client.mav.send(_setpoint(self.client.mav, HOLD))
                self.good += 1
            nxt += self.period
            self._sleep_until(nxt)

    def _sleep_until(self, t):
        while self._run and time.monotonic() < t:
            time.sleep(min(0.005, max(0.0, t - time.monotonic())))

    def stop(self):
        self._run = False
        self._t.join(timeout=2)


def test_rogue_peer_and_absurd_setpoints_never_reach_the_vehicle(sitl_vehicle, mavguard_proxy, tmp_path):
    log = tmp_path / "setpoints.jsonl"
    veh = sitl_vehicle("px4", speed=1.0, airborne=True, initial_position=HOLD, setpoint_log=log)
    guard = mavguard_proxy(f"udpout:127.0.0.1:{veh.port}", status_interval=0.5)
    gcs = MavClient(guard.client_url)  # the first GCS peer: trusted
    rogue = Rogue(("127.0.0.1", guard.port))
    stream = None
    try:
        assert gcs.recv("HEARTBEAT", timeout=10) is not None
        stream = Stream(gcs)
        wait_until(lambda: stream.good >= 10, 5, what="the setpoint stream")
        assert gcs.command(176, 1.0, PX4_OFFBOARD, 0.0, timeout=3.0) == 0  # the trusted GCS takes OFFBOARD
        hb = gcs.recv("HEARTBEAT", timeout=5, condition=lambda m: (m.custom_mode >> 16) & 0xFF == PX4_OFFBOARD)
        assert hb is not None and hb.base_mode & ARMED

        # the rogue: setpoints 70 m away, a forced disarm, DO_SET_MODE (HOLD), PARAM_SET
        far = (70.0, 0.0, -5.0)
        for msg in [_setpoint(rogue.mav, far) for _ in range(10)] + [
                M.MAVLink_command_long_message(1, 1, 400, 0, 0.0, 21196.0, 0, 0, 0, 0, 0),
                M.MAVLink_command_long_message(1, 1, 176, 0, 1.0, 4.0, 3.0, 0, 0, 0, 0),
                M.MAVLink_param_set_message(1, 1, b"MPC_XY_P", 9.0, M.MAV_PARAM_TYPE_REAL32)]:
            rogue.send(msg)
            gcs.recv("HEARTBEAT", timeout=0.05)  # ~20 Hz, on the telemetry's pace
        # absurd setpoints from the trusted GCS itself, between good ones
        stream.inject += [_setpoint(gcs.mav, (math.nan, 0.0, -5.0)), _setpoint(gcs.mav, HOLD, (math.inf, 0.0, 0.0)),
                          _setpoint(gcs.mav, (1e9, 0.0, -5.0)), _setpoint(gcs.mav, (0.0, 0.0, 500.0))]
        wait_until(lambda: not stream.inject, 5, what="the absurd setpoints to go out")
        good_then = stream.good
        wait_until(lambda: stream.good >= good_then + 20, 5, what="a second of good setpoints")

        # still armed, still OFFBOARD, still at the hold point, the parameter untouched
        hb = gcs.recv("HEARTBEAT", timeout=3)
        assert hb.base_mode & ARMED and (hb.custom_mode >> 16) & 0xFF == PX4_OFFBOARD
        pos = gcs.recv("LOCAL_POSITION_NED", timeout=3)
        assert math.dist((pos.x, pos.y, pos.z), HOLD) < 0.5
        gcs.mav.param_request_read_send(1, 1, b"MPC_XY_P", -1)
        pv = gcs.recv("PARAM_VALUE", timeout=3, condition=lambda m: m.param_id == "MPC_XY_P")
        assert pv is not None and pv.param_value != pytest.approx(9.0)
        stream.stop()
        wait_until(lambda: len(log.read_text().splitlines()) >= stream.good, 5, what="the vehicle's log")
    finally:
        if stream is not None:
            stream.stop()
        rogue.close()
        gcs.close()
    summary = guard.stop()
    vfinal = veh.stop()

    recs = [json.loads(line) for line in log.read_text().splitlines()]
    assert recs and all(r["sysid"] == 255 for r in recs)
    bad = [r for r in recs if not all(math.isfinite(r[k]) for k in ("x", "y", "z", "vx", "vy", "vz"))
           or abs(r["x"]) > 1.0 or r["z"] > 0 or abs(r["vx"]) > 1.0]
    assert bad == []  # none of the 10 rogue setpoints, none of the 4 absurd ones
    assert len(recs) == stream.good  # every good one arrived, and nothing else
    assert vfinal["counters"]["setpoints_rejected"] == 0

    link = summary["link"]
    assert link["dropped"]["untrusted_peer"] == {rogue.addr: rogue.sent}
    assert sum(link["dropped"]["envelope"].values()) == 4
    drops = {e["message"]: e for e in _events(guard, "link_drop")
             if e["peer"] == rogue.addr and "safety_critical" in e}  # the first of each kind (not the summaries)
    assert set(drops) >= {"SET_POSITION_TARGET_LOCAL_NED", "COMMAND_LONG MAV_CMD_COMPONENT_ARM_DISARM",
                          "COMMAND_LONG MAV_CMD_DO_SET_MODE", "PARAM_SET"}
    assert all(e["severity"] == 2 and rogue.addr in e["text"] for e in drops.values())
    assert "forced" in drops["COMMAND_LONG MAV_CMD_COMPONENT_ARM_DISARM"]["text"]
    rejected = sorted(e["field"] for e in _events(guard, "setpoint_rejected"))
    assert rejected == ["vx", "x", "x,y", "z"]
    print(f"\nrogue {rogue.sent} frames, all dropped; 4 absurd setpoints dropped; {len(recs)} good setpoints "
          f"reached the vehicle; link summary {json.dumps(link['dropped'])}")


def test_strangers_on_the_vehicle_link_are_dropped_udpout_and_udpin(mavguard_proxy):
    """udpout: the guard's vehicle socket receives from anyone who sends to it (links.UdpOut
    drops them); udpin: the first sender is the vehicle, others are dropped and get nothing."""
    mav = M.MAVLink(None, 1, 1)
    hb = bytes(M.MAVLink_heartbeat_message(2, 12, 0x80 | 1, 6 << 16, 4, 3).pack(mav))
    fake = bytes(M.MAVLink_heartbeat_message(2, 12, 0, 4 << 16, 4, 3).pack(mav))
    # the GCS speaks as a GCS (sysid 255): with the vehicle's own heartbeat bytes it claimed
    # the vehicle's sysid, and whether the guard then routed the vehicle's frames to it
    # depended on which it heard first
    ghb = bytes(M.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(M.MAVLink(None, 255, 190)))
    for scheme in ("udpout", "udpin"):
        vehicle, gcs, rogue = Peer(), Peer(), Peer()
        try:
            if scheme == "udpout":
                guard = mavguard_proxy(f"udpout:127.0.0.1:{vehicle.port}", extra_args=["--no-rate-requests"])
                gcs.sock.sendto(ghb, ("127.0.0.1", guard.port))
                wait_until(lambda: vehicle.addr is not None, 5, what="the guard's vehicle socket")
                guard_vehicle_side = vehicle.addr
            else:
                guard = mavguard_proxy("udpin:127.0.0.1:0", extra_args=["--no-rate-requests"])
                guard_vehicle_side = ("127.0.0.1", guard.vehicle_port)
                vehicle.sock.sendto(hb, guard_vehicle_side)  # the vehicle speaks first
                # the guard answers a new autopilot with its parameter reads: it knows the vehicle
                wait_until(lambda: vehicle.got, 5, what="the guard to answer the vehicle")
                gcs.sock.sendto(ghb, ("127.0.0.1", guard.port))
            for _ in range(5):
                rogue.sock.sendto(fake, guard_vehicle_side)
            vehicle.sock.sendto(hb, guard_vehicle_side)
            gcs.sock.sendto(ghb, ("127.0.0.1", guard.port))
            # a vehicle heartbeats at 1 Hz: the guard forwards one as soon as it knows the GCS
            # (the loop may read the vehicle's datagram before the GCS's first one)

            def arrived():
                if gcs.got.count(hb) >= 1 and len(vehicle.got) >= 2:
                    return True
                vehicle.sock.sendto(hb, guard_vehicle_side)
                return False
            wait_until(arrived, 15, interval=0.2, what="the real frames")
            summary = guard.stop()
        finally:
            vehicle.close()
            gcs.close()
            rogue.close()
        assert fake not in gcs.got, scheme
        assert rogue.got == [], scheme  # the guard never sends to a stranger
        dropped = summary["link"]["dropped"]
        key = "vehicle_foreign" if scheme == "udpout" else "untrusted_vehicle_peer"
        assert sum(dropped[key].values()) == 5, (scheme, dropped)
