"""A scripted ground station that flies the paper's circle by streaming setpoints.

``ScriptedGcs(url).fly(trajectory, t_end)`` does what an offboard GCS does:

* sends HEARTBEAT at 1 Hz (wall clock), as every GCS does;
* learns the vehicle clock from the telemetry (time_boot_ms of LOCAL_POSITION_NED,
  ATTITUDE, SYSTEM_TIME) and streams SET_POSITION_TARGET_LOCAL_NED at ``rate``
  (50 Hz) of *vehicle* time, at the vehicle-time multiples of 1/rate: position +
  velocity + acceleration (type_mask 3072: all three groups, yaw and yaw rate
  ignored), MAV_FRAME_LOCAL_NED, time_boot_ms = the setpoint's vehicle time.  So a
  vehicle running ``--speed K`` faster than real time gets the same flight;
* arms the vehicle and switches it to its setpoint mode (PX4 OFFBOARD, ArduPilot
  GUIDED) when it is not there yet, after the first setpoints (PX4 refuses OFFBOARD
  before it has any);
* records what it saw: every LOCAL_POSITION_NED sample, every setpoint it sent, the
  STATUSTEXTs (the guard's alerts among them), the mode changes.

``LeadIn`` is the trajectory it flies: the paper's circle p_d(t - t0) from vehicle
time ``t0`` on, entered smoothly.  The mock vehicle can start hovering but not moving,
so the GCS holds the point p_d(-ramp/2) until ``t0 - ramp``, then accelerates along
the circle with a smoothstep time warp s(t) (s' from 0 to 1, s'' continuous and zero
at both ends) that reaches s = 0, s' = 1 exactly at ``t0``.  From ``t0`` on the setpoints
are the paper's trajectory, exact, and the vehicle is on it with no transient.
"""

from __future__ import annotations

import math
import select
import time
from dataclasses import dataclass, field
from typing import Callable, Optional

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as _m

from mavguard.protocol import (
    Frame,
    Heartbeat,
    command_long,
    decode,
    encode_message,
    split,
)
from mavguard.protocol.errors import ProtocolError
from mavguard.protocol.messages import Attitude, LocalPositionNed, Statustext, SystemTime
from mavguard.protocol.setpoint import MASK_POSITION_VELOCITY_ACCELERATION, CoordinateFrame
from mavguard.protocol.signing import Signer
from mavguard.proxy.autopilot import (
    AUTOPILOT_ARDUPILOT,
    AUTOPILOT_INVALID,
    MAV_MODE_FLAG_SAFETY_ARMED,
    MAV_TYPE_GCS,
)
from mavguard.proxy.links import open_link

__all__ = ["LeadIn", "ScriptedGcs", "FlightLog", "GcsError", "tracking_metrics",
           "MASK_PVA"]

MASK_PVA = MASK_POSITION_VELOCITY_ACCELERATION  # p + v + a, yaw and yaw rate ignored (3072)
MAV_FRAME_LOCAL_NED = CoordinateFrame.LOCAL_NED
ARMED = MAV_MODE_FLAG_SAFETY_ARMED
_HEARTBEAT, _STATUSTEXT, _LPN = Heartbeat.MSG_ID, Statustext.MSG_ID, LocalPositionNed.MSG_ID
#: what the GCS reads: HEARTBEAT, STATUSTEXT, and the time_boot_ms of ATTITUDE, LOCAL_POSITION_NED, SYSTEM_TIME
_READS = frozenset((_HEARTBEAT, _STATUSTEXT, Attitude.MSG_ID, _LPN, SystemTime.MSG_ID))
CMD_ARM, CMD_DO_SET_MODE = 400, 176


class GcsError(RuntimeError):
    """The flight could not be flown (no vehicle, mode refused, ...)."""


class LeadIn:
    """The paper's trajectory from vehicle time ``t0``, entered smoothly (module docstring)."""

    def __init__(self, trajectory, t0: float, ramp: float = 2.0):
        if not t0 >= ramp > 0:
            raise ValueError("need t0 >= ramp > 0")
        self.trajectory = trajectory
        self.t0 = float(t0)
        self.ramp = float(ramp)

    @property
    def start_position(self) -> tuple:
        return tuple(self.trajectory.at(-self.ramp / 2)[0])

    def warp(self, t: float) -> tuple[float, float, float]:
        """(s, s', s'') at vehicle time t."""
        ta = self.t0 - self.ramp
        if t >= self.t0:
            return t - self.t0, 1.0, 0.0
        if t <= ta:
            return -self.ramp / 2, 0.0, 0.0
        x = (t - ta) / self.ramp
        return (-self.ramp / 2 + self.ramp * (x ** 3 - x ** 4 / 2), 3 * x * x - 2 * x ** 3,
                (6 * x - 6 * x * x) / self.ramp)

    def at(self, t: float):
        """(p, v, a) NED at vehicle time t."""
        s, sd, sdd = self.warp(t)
        P, V, A = self.trajectory.at(s)
        v = tuple(c * sd for c in V)
        a = tuple(A[i] * sd * sd + V[i] * sdd for i in range(3))
        return tuple(P), v, a

    def paper_time(self, t: float) -> float:
        return t - self.t0


@dataclass
class FlightLog:
    samples: list = field(default_factory=list)  # (t, (x, y, z), (vx, vy, vz), wall)
    setpoints: list = field(default_factory=list)  # (t, p, v, a)
    statustext: list = field(default_factory=list)  # (t_vehicle, severity, text, sysid, compid)
    modes: list = field(default_factory=list)  # (t_vehicle, armed, custom_mode)
    in_mode_at: Optional[float] = None  # vehicle time the setpoint mode was seen
    longest_gap: float = 0.0  # wall s between two setpoints sent (a stall of this process)
    autopilot: Optional[int] = None
    wall: float = 0.0
    speed: float = 1.0

    def as_dict(self) -> dict:
        return {"samples": len(self.samples), "setpoints": len(self.setpoints),
                "longest_setpoint_gap_s": round(self.longest_gap, 4),
                "statustext": [list(s) for s in self.statustext], "in_mode_at": self.in_mode_at,
                "autopilot": self.autopilot, "wall_s": self.wall, "speed": self.speed}


def tracking_metrics(samples, p_d: Callable, onset: float, end: float, marks=()) -> dict:
    """Section 6.4 on telemetry: Upsilon_p = mean |p - p_d|, Gamma_p = std (n - 1), from onset.

    ``marks``: more times (e.g. the AUD onset) at which to split the interval into phases.
    """
    sel = [(t, p) for t, p, *_ in samples if onset <= t <= end]
    if not sel:
        return {"mae_p": None, "std_p": None, "n": 0, "phases": []}
    t = np.array([s[0] for s in sel])
    err = np.array([math.dist(p, p_d(tt)) for tt, p in sel])
    out = {"mae_p": float(err.mean()), "std_p": float(err.std(ddof=1)) if err.size > 1 else 0.0,
           "max_p": float(err.max()), "n": int(err.size), "phases": []}
    edges = [onset] + [m for m in sorted(marks) if onset < m < end] + [end]
    for a, b in zip(edges[:-1], edges[1:]):
        m = (t >= a) & (t < b) if b < end else (t >= a) & (t <= b)
        if m.any():
            e = err[m]
            out["phases"].append({"from": a, "to": b, "mae_p": float(e.mean()),
                                  "std_p": float(e.std(ddof=1)) if e.size > 1 else 0.0})
    return out


class _Clock:
    """The vehicle clock from time_boot_ms, extrapolated at the measured rate."""

    def __init__(self, speed_hint: float):
        self.speed = speed_hint
        self.t: Optional[float] = None
        self.wall: Optional[float] = None
        self._first: Optional[tuple] = None

    def update(self, t: float, wall: float) -> None:
        if self.t is not None and t < self.t - 0.5:  # reboot
            self._first = None
        elif self.t is not None and t <= self.t:
            return
        self.t, self.wall = t, wall
        if self._first is None:
            self._first = (wall, t)
        elif wall - self._first[0] > 1.0:
            self.speed = max(1e-3, (t - self._first[1]) / (wall - self._first[0]))
            if wall - self._first[0] > 5.0:
                self._first = (wall - 2.5, t - 2.5 * self.speed)

    def now(self, wall: float) -> Optional[float]:
        return None if self.t is None else self.t + (wall - self.wall) * self.speed


class ScriptedGcs:
    """A pymavlink-free GCS over one UDP socket (``url``: ``udpout:HOST:PORT`` of the guard)."""

    def __init__(self, url: str, *, sysid: int = 255, compid: int = 190, target_system: int = 1,
                 target_component: int = 1, rate: float = 50.0, speed_hint: float = 1.0,
                 signing_key: Optional[bytes] = None):
        self.link = open_link(url)
        self.sysid, self.compid = sysid, compid
        self.target_system, self.target_component = target_system, target_component
        self.rate = float(rate)
        self.clock = _Clock(speed_hint)
        self.signer = Signer(signing_key, link_id=0) if signing_key else None
        self._seq = 0
        self.vehicle: Optional[Heartbeat] = None
        self.log = FlightLog()

    # -- sending ---------------------------------------------------------------------
    def _send(self, msg) -> None:
        self.link.send(encode_message(msg, sysid=self.sysid, compid=self.compid, seq=self._seq,
                                      signer=self.signer))
        self._seq = (self._seq + 1) & 0xFF

    def heartbeat(self) -> None:
        self._send(_m.MAVLink_heartbeat_message(MAV_TYPE_GCS, AUTOPILOT_INVALID, 0, 0, 4, 3))

    def setpoint(self, t: float, p, v, a) -> None:
        self._send(_m.MAVLink_set_position_target_local_ned_message(
            int(round(t * 1000)) & 0xFFFFFFFF, self.target_system, self.target_component,
            MAV_FRAME_LOCAL_NED, MASK_PVA, *p, *v, *a, 0.0, 0.0))

    def command(self, cmd: int, *params: float) -> None:
        self._send(command_long(self.target_system, self.target_component, cmd, params))

    # -- receiving -------------------------------------------------------------------
    def _receive(self, wall: float) -> None:
        for data, _ in self.link.recv(256):
            for item in split(data):
                if type(item) is not Frame or item.sysid != self.target_system:
                    continue
                mid = item.msgid
                if mid not in _READS:
                    continue
                try:
                    msg = decode(item)
                except ProtocolError:
                    continue
                if mid == _HEARTBEAT:
                    if msg.autopilot == AUTOPILOT_INVALID or msg.type == MAV_TYPE_GCS:
                        continue
                    prev = self.vehicle
                    self.vehicle = msg
                    self.log.autopilot = msg.autopilot
                    if prev is None or (prev.base_mode & ARMED, prev.custom_mode) != (
                            msg.base_mode & ARMED, msg.custom_mode):
                        self.log.modes.append((self.clock.now(wall), bool(msg.base_mode & ARMED),
                                               msg.custom_mode))
                    if self.log.in_mode_at is None and self.in_setpoint_mode():
                        self.log.in_mode_at = self.clock.now(wall)
                    continue
                if mid == _STATUSTEXT:
                    self.log.statustext.append((self.clock.now(wall), msg.severity, msg.text,
                                                item.sysid, item.compid))
                    continue
                t = msg.time_boot_ms / 1000.0
                self.clock.update(t, wall)
                if mid == _LPN:
                    self.log.samples.append((t, (msg.x, msg.y, msg.z), (msg.vx, msg.vy, msg.vz), wall))

    def in_setpoint_mode(self) -> bool:
        hb = self.vehicle
        if hb is None or not hb.base_mode & ARMED:
            return False
        if hb.autopilot == AUTOPILOT_ARDUPILOT:
            return hb.custom_mode == 4
        return (hb.custom_mode >> 16) & 0xFF == 6

    def _mode_command(self) -> None:
        hb = self.vehicle
        if not hb.base_mode & ARMED:
            self.command(CMD_ARM, 1.0)
        elif hb.autopilot == AUTOPILOT_ARDUPILOT:
            self.command(CMD_DO_SET_MODE, 1.0, 4.0)
        else:
            self.command(CMD_DO_SET_MODE, 1.0, 6.0, 0.0)

    # -- the flight -------------------------------------------------------------------
    def fly(self, trajectory: Callable, t_end: float, *, timeout: Optional[float] = None,
            take_mode: bool = True, stop: Optional[Callable[[], bool]] = None) -> FlightLog:
        """Stream ``trajectory(t) -> (p, v, a)`` until vehicle time ``t_end``; return the log.

        ``timeout`` (wall seconds) bounds the whole flight (default: generous for the
        measured speed); ``stop()`` ends it early (Ctrl-C in the demo).
        """
        w0 = time.monotonic()
        period = 1.0 / self.rate
        next_hb = w0
        next_cmd = None
        next_t: Optional[float] = None
        sent = 0
        last_send = None
        fd = self.link.fileno()
        while True:
            wall = time.monotonic()
            limit = timeout if timeout is not None else 20.0 + 2.0 * t_end / max(self.clock.speed, 0.05)
            if wall - w0 > limit:
                raise GcsError(f"flight not finished after {limit:.0f} s wall "
                               f"(vehicle time {self.clock.now(wall)}, vehicle {'seen' if self.vehicle else 'never seen'})")
            if stop is not None and stop():
                break
            if wall >= next_hb:
                self.heartbeat()
                next_hb = wall + 1.0
            tv = self.clock.now(wall)
            if tv is not None:
                if tv >= t_end:
                    break
                if next_t is None:
                    next_t = math.ceil(tv * self.rate) / self.rate
                if tv >= next_t:
                    if tv - next_t > 3 * period:  # fell behind (a stall): resume at now
                        next_t = math.floor(tv * self.rate) / self.rate
                    p, v, a = trajectory(next_t)
                    self.setpoint(next_t, p, v, a)
                    if last_send is not None and wall - last_send > self.log.longest_gap:
                        self.log.longest_gap = wall - last_send
                    last_send = wall
                    self.log.setpoints.append((next_t, p, v, a))
                    sent += 1
                    next_t += period
                if take_mode and self.vehicle is not None and sent >= 5 and not self.in_setpoint_mode():
                    if next_cmd is None or wall >= next_cmd:
                        self._mode_command()
                        next_cmd = wall + 0.3
            wall = time.monotonic()
            tv = self.clock.now(wall)
            if tv is None or next_t is None:
                wait = 0.05
            else:
                wait = max(0.0, min((next_t - tv) / self.clock.speed, next_hb - wall, 0.05))
            try:
                ready, _, _ = select.select([fd], [], [], wait)
            except InterruptedError:
                ready = []
            if ready:
                self._receive(time.monotonic())
        self.log.wall = time.monotonic() - w0
        self.log.speed = self.clock.speed
        return self.log

    def close(self) -> None:
        self.link.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
