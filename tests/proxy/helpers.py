"""Frames and a stage harness for the proxy's tests (no sockets: mitmproxy's taddons idea)."""

from __future__ import annotations

import time

from pymavlink.dialects.v20 import ardupilotmega as M

from mavguard.proxy.events import gcs_datagram, vehicle_datagram
from mavguard.proxy.guard import Guard, GuardOptions

PX4_OFFBOARD = (6 << 16)
PX4_HOLD = (4 << 16) | (3 << 24)
ARMED_CUSTOM = 0x80 | 0x01


def pack(msg, sysid=1, compid=1, seq=0, v1=False) -> bytes:
    mav = M.MAVLink(None, sysid, compid)
    mav.seq = seq
    if v1:
        mav.WIRE_PROTOCOL_VERSION = "1.0"
        return bytes(msg.pack(mav, force_mavlink1=True))
    return bytes(msg.pack(mav))


def heartbeat(custom_mode=PX4_OFFBOARD, autopilot=12, base_mode=ARMED_CUSTOM, sysid=1, compid=1, mav_type=2):
    return pack(M.MAVLink_heartbeat_message(mav_type, autopilot, base_mode, custom_mode, 4, 3), sysid, compid)


def lpn(t, p=(0.75, 0.0, -1.0), v=(0.0, 0.0, 0.0), sysid=1, compid=1, seq=0):
    return pack(M.MAVLink_local_position_ned_message(int(round(t * 1000)), *p, *v), sysid, compid, seq)


def attitude(t, att=(0.0, 0.0, 0.0), rates=(0.0, 0.0, 0.0), sysid=1, compid=1):
    return pack(M.MAVLink_attitude_message(int(round(t * 1000)), *att, *rates), sysid, compid)


def setpoint(p=(0.75, 0.0, -1.0), v=(0.0, 0.0, 0.0), a=(0.0, 0.0, 0.0), mask=3072, frame=1, target=1,
             seq=0, t=0.0):
    return pack(M.MAVLink_set_position_target_local_ned_message(
        int(t * 1000), target, 1, frame, mask, *p, *v, *a, 0.0, 0.0), 255, 190, seq)


class Clock:
    def __init__(self, t=1000.0):
        self.t = t

    def __call__(self):
        return self.t


class Harness:
    """A ``Guard`` with stages, fed events as the forwarding loop would, no sockets."""

    def __init__(self, stages, clock=None, recording=False, **opts):
        self.clock = clock or Clock()
        self.lines = []
        self.guard = Guard(GuardOptions(**opts), stages, recording=recording, log=self.lines.append,
                           clock=self.clock)

    def from_vehicle(self, *frames, wall=None):
        wall = self.clock() if wall is None else wall
        for f in frames:
            self.guard.process([vehicle_datagram(f, wall, time.time_ns())])

    def from_gcs(self, frame, replaced=None, wall=None):
        wall = self.clock() if wall is None else wall
        dg = gcs_datagram(frame, wall, time.time_ns(), None if replaced is None else {0: replaced})
        self.guard.process([dg])
        return dg.items

    def outbox(self):
        out = list(self.guard.outbox)
        self.guard.outbox.clear()
        return out

    def decoded_outbox(self):
        mav = M.MAVLink(None)
        res = []
        for direction, data in self.outbox():
            res.append((direction, mav.parse_char(data)))
        return res

    def events(self, kind=None):
        import json
        evs = [json.loads(line) for line in self.lines]
        return [e for e in evs if kind is None or e.get("event") == kind]
