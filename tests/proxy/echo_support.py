"""A guard with the echo stage in front of the sans-I/O mock vehicle, in memory and in lockstep.

No sockets: every frame is real (pymavlink-packed, valid CRCs), handed between a scripted
GCS, ``Guard.process`` and ``sitl_mock.vehicle.Vehicle.receive`` by this loop, with an
uplink and a downlink delay in vehicle steps, and an optional tamper between the guard
and the vehicle (what the in-path attacker does, on the decoded setpoint).
"""

from __future__ import annotations

import math
from collections import deque
from typing import Callable, Optional

from pymavlink.dialects.v20 import ardupilotmega as M

from mavguard.proxy.echo import EchoStage
from mavguard.proxy.events import gcs_datagram, vehicle_datagram
from mavguard.proxy.guard import VEHICLE, Guard, GuardOptions
from mavguard.proxy.telemetry import TelemetryStage
from sitl_mock.location import ardupilot_offset
from sitl_mock.vehicle import STEP_US, Vehicle, VehicleConfig

MASK_PVA = 3072  # position + velocity + acceleration, yaw ignored (the scripted GCS's)


class Clock:
    def __init__(self):
        self.t = 1000.0

    def __call__(self):
        return self.t


def circle(t: float, r: float = 2.0, w: float = 0.5):
    """A circle at 5 m altitude: position, velocity, acceleration."""
    c, s = math.cos(w * t), math.sin(w * t)
    return ((r * c, r * s, -5.0), (-r * w * s, r * w * c, 0.0), (-r * w * w * c, -r * w * w * s, 0.0))


class Events:
    """A stage that keeps the guard's events (what the alert stage would send and log)."""

    def __init__(self):
        self.events: list = []

    def event(self, ev: dict) -> None:
        self.events.append(ev)


class Lockstep:
    """GCS -> guard -> (tamper) -> vehicle, vehicle -> guard, one vehicle step at a time."""

    def __init__(self, autopilot: str = "px4", plant: Optional[str] = None, *, up_steps: int = 2,
                 down_steps: int = 2, rate: float = 10.0, window: float = 0.1,
                 tamper: Optional[Callable] = None, mask: int = MASK_PVA, trajectory=circle,
                 global_frame: Optional[int] = None, stall: Optional[tuple] = None):
        mode = "offboard" if autopilot == "px4" else "guided"
        self.vehicle = Vehicle(VehicleConfig(autopilot=autopilot, plant=plant, airborne=True,
                                             initial_position=(2.0, 0.0, -5.0), initial_mode=mode))
        self.clock = Clock()
        self.lines: list = []
        self.echo = EchoStage(rate, window)
        self.collected = Events()
        stages = [self.echo, self.collected]
        self.global_frame = global_frame
        if global_frame is not None:  # the anchors (GPS_GLOBAL_ORIGIN, HOME_POSITION) come on request
            stages.append(TelemetryStage(50.0))
        self.guard = Guard(GuardOptions(), stages, log=self.lines.append, clock=self.clock)
        self.up: deque = deque()  # (due step, bytes) to the vehicle
        self.down: deque = deque()  # (due step, bytes) to the guard
        self.up_steps, self.down_steps = up_steps, down_steps
        self.stall = stall  # (from, to) vehicle s: the uplink holds every frame until ``to``
        self.tamper = tamper
        self.mask = mask
        self.trajectory = trajectory
        self.gcs = M.MAVLink(None, 255, 190)
        self.step_no = 0
        self.tampered = 0
        self.first_tamper_t: Optional[float] = None
        # the estimator's telemetry at 50 Hz, as the telemetry stage asks for it (not in this guard)
        for mid in (M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, M.MAVLINK_MSG_ID_ATTITUDE):
            self.vehicle.receive(bytes(self.gcs.command_long_encode(1, 1, 511, 0, mid, 20000, 0, 0, 0, 0, 0)
                                       .pack(self.gcs)))

    @property
    def t(self) -> float:
        return self.vehicle.t

    def _gcs_setpoint(self) -> bytes:
        p, v, a = self.trajectory(self.t)
        if self.global_frame is not None:
            # the local point as lat / lon about the vehicle's origin (ArduPilot's Location::offset),
            # altitude above home (GLOBAL_RELATIVE_ALT_INT) or AMSL (GLOBAL_INT)
            o_lat, o_lon, o_alt_mm = self.vehicle.origin_latlon()
            lat, lon = ardupilot_offset(o_lat, o_lon, p[0], p[1])
            home = self.vehicle.config.home_alt
            alt = -p[2] if self.global_frame == M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT else home - p[2]
            msg = self.gcs.set_position_target_global_int_encode(int(self.t * 1000), 1, 1, self.global_frame,
                                                                 self.mask, lat, lon, alt, *v, *a, 0.0, 0.0)
            return bytes(msg.pack(self.gcs))
        msg = self.gcs.set_position_target_local_ned_encode(int(self.t * 1000), 1, 1, 1, self.mask, *p, *v, *a,
                                                            0.0, 0.0)
        return bytes(msg.pack(self.gcs))

    def _to_vehicle(self, data: bytes) -> None:
        if self.tamper is not None:
            out = self.tamper(self, data)
            if out != data:
                self.tampered += 1
                if self.first_tamper_t is None:
                    self.first_tamper_t = self.t
            data = out
        due = self.step_no + self.up_steps
        if self.stall is not None and self.stall[0] <= self.t < self.stall[1]:
            due = max(due, int(round(self.stall[1] / (STEP_US * 1e-6))))
        self.up.append((due, data))

    def run(self, seconds: float) -> None:
        steps = int(round(seconds / (STEP_US * 1e-6)))
        for _ in range(steps):
            self.step_no += 1
            self.clock.t = 1000.0 + self.t  # the guard's clock: real time, speed 1
            if self.step_no % 10 == 0:  # the GCS at 50 Hz
                data = self._gcs_setpoint()
                self.guard.process([gcs_datagram(data, self.clock.t, 0)])
                self._to_vehicle(data)
            while self.guard.outbox:
                direction, data = self.guard.outbox.popleft()
                if direction == VEHICLE:
                    self._to_vehicle(data)
            while self.up and self.up[0][0] <= self.step_no:
                self.vehicle.receive(self.up.popleft()[1])
            self.vehicle.step()
            for data in self.vehicle.take_outbox():
                self.down.append((self.step_no + self.down_steps, data))
            while self.down and self.down[0][0] <= self.step_no:
                data = self.down.popleft()[1]
                self.guard.process([vehicle_datagram(data, self.clock.t, 0)])
            if self.step_no % 50 == 0:
                self.guard.tick(self.clock.t)

    def summary(self) -> dict:
        return self.guard.summary(self.guard.vehicles[1])["echo"]

    def events(self, kind: str) -> list:
        return [e for e in self.collected.events if e["event"] == kind]


def _shift(msgid: int, field: str, delta, onset: float):
    """A tamper: ``field`` of every ``msgid`` setpoint moved by ``delta`` from ``onset``
    (vehicle s), re-packed with a valid CRC, as the in-path attacker does."""
    mav = M.MAVLink(None)

    def tamper(ls: Lockstep, data: bytes) -> bytes:
        if ls.t < onset:
            return data
        msg = mav.parse_char(data)
        if msg is None or msg.get_msgId() != msgid:
            return data
        setattr(msg, field, getattr(msg, field) + delta)
        out = M.MAVLink(None, msg.get_srcSystem(), msg.get_srcComponent())
        out.seq = msg.get_seq()
        return bytes(msg.pack(out))

    return tamper


def shift_position(delta: float, onset: float):
    """SET_POSITION_TARGET_LOCAL_NED's x moved by ``delta`` m from ``onset``."""
    return _shift(M.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED, "x", delta, onset)


def shift_latitude(units: int, onset: float):
    """SET_POSITION_TARGET_GLOBAL_INT's lat_int moved by ``units`` x 1e-7 deg from ``onset``."""
    return _shift(M.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT, "lat_int", units, onset)
