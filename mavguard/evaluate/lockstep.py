"""One flight in process: a scripted GCS, the daemon's guard and the mock vehicle, in lockstep.

    GcsScript --bytes--> hot path (split, CompensateStage.transform, join) --bytes--> [attacker] --> Vehicle
        ^                 Guard.process(GcsDatagram) and its stages                                     |
        +--- bytes <-- Guard.process(VehicleDatagram) <-- bytes <-- [attacker] <-- Vehicle.step() ------+

Everything on the wire is real MAVLink 2 bytes with valid CRCs: the GCS builds its
frames with ``mavguard.protocol``, the vehicle (``sitl_mock.vehicle.Vehicle``) with its
own encoder.  The guard is the daemon's: ``Guard`` with the stages assembled as
``proxy.daemon.build`` assembles them (``daemon_guard`` calls it), from the daemon's own option
defaults (``mavguard proxy --mode compensate``) and the shipped configuration and gains.
What the forwarding loop does per datagram (``proxy/loop.py``: split, ask the compensate
stage for a rewrite of each setpoint, send, hand the typed event to the guard; telemetry:
send first, then the event, for every datagram with an id the guard reads,
``GUARD_INTEREST``: the telemetry, the geodetic anchors and the vehicle's echo, which the
mock sends at the rate the echo stage asks for) is done here, on one simulated clock
instead of the sockets.  The flags counted are the ones the guard reports
(``mismatch.reported_flag``: without the attack part of a model mismatch).

One clock: the vehicle's.  The vehicle steps 2 ms at a time; after each step its
datagrams go through the guard to the GCS, the guard's outbox (rate requests, correction
refreshes, STATUSTEXTs) is delivered, then the GCS sends what is due at that time.  The
guard runs on the events' clock (``Guard(clock=None)``, as a replay does) with "wall" =
vehicle time, so a flight is deterministic: the same flight gives the same bytes.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import dataclass
from typing import Callable, Optional

from pymavlink.dialects.v20 import ardupilotmega as _m

from mavguard.protocol import Frame, command_long, decode, encode_message, join, split
from mavguard.protocol.errors import ProtocolError
from mavguard.protocol.messages import (Attitude, CommandAck, Heartbeat, LocalPositionNed,
                                        Statustext)
from mavguard.protocol.setpoint import (ACCELERATION_IGNORE, POSITION_IGNORE, VELOCITY_IGNORE, YAW_RATE_IGNORE,
                                        CoordinateFrame)
from mavguard.proxy.autopilot import AUTOPILOT_INVALID, MAV_MODE_FLAG_SAFETY_ARMED, MAV_TYPE_GCS
from mavguard.proxy.events import MSG_SETPOINT, GcsDatagram, Setpoint, VehicleDatagram
from mavguard.proxy.guard import GUARD_INTEREST, VEHICLE
from mavguard.proxy.mismatch import reported_flag

from .flights import Flight, anchors_on_telemetry, end_point, setpoint_at

__all__ = ["GcsScript", "FlightResult", "fly", "daemon_guard", "daemon_args", "plant_for", "PLANT_NAMES"]

_HB, _ACK, _LPN, _ATT, _TXT = (Heartbeat.MSG_ID, CommandAck.MSG_ID, LocalPositionNed.MSG_ID, Attitude.MSG_ID,
                               Statustext.MSG_ID)
_GCS_READS = frozenset((_HB, _ACK, _LPN, _ATT, _TXT))
CMD_LAND, CMD_TAKEOFF, CMD_ARM, CMD_SET_MODE = 21, 22, 400, 176
ACCEPTED = 0
ARMED = MAV_MODE_FLAG_SAFETY_ARMED
PX4_OFFBOARD, PX4_HOLD = 6, (4, 3)
AP_GUIDED, AP_LAND = 4, 9
HOME_ALT = 488.0  # the mock's home AMSL (VehicleConfig.home_alt): PX4's takeoff altitude is AMSL

#: --vehicle -> the plant names make_plant may know, in order of preference
PLANT_NAMES = {"paper": ("paper", "rigid-body"), "px4": ("px4",), "arducopter": ("arducopter",)}

_GROUP_IGNORE = {"p": VELOCITY_IGNORE | ACCELERATION_IGNORE, "v": POSITION_IGNORE | ACCELERATION_IGNORE,
                 "a": POSITION_IGNORE | VELOCITY_IGNORE, "pva": 0}


def plant_for(vehicle: str) -> str:
    """The mock's plant for ``--vehicle``; ValueError if the mock has none yet."""
    from sitl_mock.dynamics import make_plant

    for name in PLANT_NAMES[vehicle]:
        try:
            make_plant(name)
        except ValueError:
            continue
        return name
    raise ValueError(f"the mock vehicle has no {vehicle!r} plant yet (sitl_mock.dynamics.make_plant "
                     f"does not accept {' or '.join(repr(n) for n in PLANT_NAMES[vehicle])})")


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


# --------------------------------------------------------------------------------------
# the ground station
# --------------------------------------------------------------------------------------

class GcsScript:
    """A sans-I/O ground station flying one ``Flight``: ``receive(bytes, t)``, ``poll(t) -> [bytes]``.

    It does what an offboard GCS does with the mock (and with PX4 / ArduCopter): PX4: arm,
    NAV_TAKEOFF (AMSL altitude), wait for HOLD at the altitude, stream the hover setpoint
    and switch to OFFBOARD; ArduPilot: GUIDED, arm, NAV_TAKEOFF (relative altitude), wait
    for the altitude.  Then it streams the segments at ``flight.rate`` (vehicle time), and
    lands with NAV_LAND.  Commands are retried until acknowledged.  If the vehicle drops
    out of OFFBOARD (PX4's setpoint-loss failsafe after a pause), it streams on and asks
    for OFFBOARD again, as a GCS does.  It knows the vehicle only from its telemetry.
    """

    def __init__(self, flight: Flight, sysid: int = 255, compid: int = 190, target: int = 1):
        self.f = flight
        self.px4 = flight.autopilot == "px4"
        self.sysid, self.compid, self.target = sysid, compid, target
        self._seq = 0
        self.phase = "wait"  # wait, arm, mode, takeoff, climb, prestream, enter, fly, land, done
        self.hb = None  # the vehicle's last HEARTBEAT
        self.p = None  # last reported position
        self.yaw = 0.0  # last reported yaw
        self.acks: dict = {}  # command -> last result
        self._cmd: Optional[tuple] = None  # (command, params, next retry time)
        self.next_hb = 0.0
        self.next_sp: Optional[float] = None
        self.period = 1.0 / flight.rate
        self.seg_i = -1
        self.seg_t0 = 0.0
        self.anchor = None
        self.yaw_target = 0.0
        self.seg_starts: list = []  # (index, kind, start t)
        self.t_fly: Optional[float] = None
        self.t_land: Optional[float] = None
        self.t_done: Optional[float] = None
        self.t_takeoff: Optional[float] = None
        self.prestream_until = 0.0
        self.reenter: list = []  # vehicle times the GCS asked for the setpoint mode again
        self.statustext: list = []  # (t, sysid, compid, severity, text)
        self.ref_p = None  # the position the GCS asks for now (None: not a position setpoint)
        self.ref_v = None
        self.sent = 0
        self.sent_by_group: dict = {}
        self.hb_t = -1.0  # vehicle time of the last HEARTBEAT
        self.mode_t = 0.0  # vehicle time the setpoint mode was last acknowledged
        self._next_reenter = 0.0
        self._last_sent: Optional[float] = None
        self._resumed: Optional[float] = None  # when the stream last resumed after a pause

    # -- bytes ----------------------------------------------------------------------------
    def _frame(self, msg) -> bytes:
        data = encode_message(msg, sysid=self.sysid, compid=self.compid, seq=self._seq)
        self._seq = (self._seq + 1) & 0xFF
        return data

    def receive(self, data: bytes, t: float) -> None:
        for it in split(data):
            if type(it) is not Frame or it.msgid not in _GCS_READS or it.sysid != self.target:
                continue
            try:
                msg = decode(it)
            except ProtocolError:
                continue
            mid = it.msgid
            if mid == _LPN:
                self.p = (msg.x, msg.y, msg.z)
            elif mid == _ATT:
                self.yaw = msg.yaw
            elif mid == _HB:
                if msg.autopilot != AUTOPILOT_INVALID and msg.type != MAV_TYPE_GCS:
                    self.hb = msg
                    self.hb_t = t
            elif mid == _ACK:
                self.acks[msg.command] = msg.result
                if msg.command == CMD_SET_MODE and msg.result == ACCEPTED:
                    self.mode_t = t
                if self._cmd is not None and self._cmd[0] == msg.command:
                    self._cmd = None
            elif mid == _TXT:
                text = msg.text.decode("utf-8", "replace") if isinstance(msg.text, bytes) else str(msg.text)
                self.statustext.append((round(t, 4), it.sysid, it.compid, msg.severity, text.rstrip("\0")))

    # -- state ------------------------------------------------------------------------------
    @property
    def armed(self) -> bool:
        return self.hb is not None and bool(self.hb.base_mode & ARMED)

    def _mode_is(self, what: str) -> bool:
        hb = self.hb
        if hb is None:
            return False
        if self.px4:
            main, sub = (hb.custom_mode >> 16) & 0xFF, (hb.custom_mode >> 24) & 0xFF
            return {"setpoint": main == PX4_OFFBOARD, "hold": (main, sub) == PX4_HOLD}.get(what, False)
        return {"setpoint": hb.custom_mode == AP_GUIDED, "hold": False}.get(what, False)

    def _command(self, out: list, t: float, cmd: int, *params: float) -> None:
        """Send ``cmd`` (and again every second until its COMMAND_ACK comes)."""
        self.acks.pop(cmd, None)
        self._cmd = (cmd, params, t + 1.0)
        out.append(self._frame(command_long(self.target, 1, cmd, params)))

    def _retry(self, out: list, t: float) -> None:
        c = self._cmd
        if c is not None and t >= c[2]:
            self._cmd = (c[0], c[1], t + 1.0)
            out.append(self._frame(command_long(self.target, 1, c[0], c[1])))

    def _acked(self, cmd: int) -> Optional[bool]:
        r = self.acks.get(cmd)
        return None if r is None else r == ACCEPTED

    # -- the script ---------------------------------------------------------------------------
    def poll(self, t: float) -> list:
        """The datagrams the GCS sends at vehicle time ``t`` (one frame each)."""
        out: list = []
        f = self.f
        if self.phase == "done":
            return out
        streaming = self.phase in ("prestream", "enter", "fly")
        sending = not (self.phase == "fly" and self._current_setpoint(t)[0] is None)
        if t >= self.next_hb:
            self.next_hb = t + 1.0
            if sending:  # a hiccup of the GCS stops everything it sends
                out.append(self._frame(_m.MAVLink_heartbeat_message(MAV_TYPE_GCS, AUTOPILOT_INVALID, 0, 0, 4, 3)))
        if self.hb is None:
            return out
        self._retry(out, t)
        ph = self.phase
        if ph == "wait":
            if self.px4:
                self._command(out, t, CMD_ARM, 1.0)
                self.phase = "arm"
            else:
                self._command(out, t, CMD_SET_MODE, 1.0, float(AP_GUIDED))
                self.phase = "mode"
        elif ph == "mode" and self._acked(CMD_SET_MODE):
            self._command(out, t, CMD_ARM, 1.0)
            self.phase = "arm"
        elif ph == "arm" and self._acked(CMD_ARM):
            alt = HOME_ALT + f.altitude if self.px4 else f.altitude
            self._command(out, t, CMD_TAKEOFF, 0, 0, 0, float("nan"), float("nan"), float("nan"), alt)
            self.phase = "takeoff"
            self.t_takeoff = t
        elif ph == "takeoff" and self._acked(CMD_TAKEOFF):
            self.phase = "climb"
        elif ph == "climb":
            if self.p is not None and abs(self.p[2] + f.altitude) < 0.15 and (not self.px4 or self._mode_is("hold")):
                self.anchor = self.p
                self.yaw_target = self.yaw
                if self.px4:
                    self.phase = "prestream"
                    self.prestream_until = t + 0.5
                else:
                    self._start_flying(t)
        elif ph == "prestream" and t >= self.prestream_until:
            self._command(out, t, CMD_SET_MODE, 1.0, float(PX4_OFFBOARD), 0.0)
            self.phase = "enter"
        elif ph == "enter" and self._acked(CMD_SET_MODE):
            self._start_flying(t)
        elif ph == "fly":
            self._advance(t)
            # a HEARTBEAT newer than the mode change that says the vehicle left OFFBOARD
            if self.phase == "fly" and self.px4 and self._cmd is None and not self._mode_is("setpoint") \
                    and self._sending(t) and self.hb_t > self.mode_t and t >= self._next_reenter \
                    and self._last_sent is not None and t - self._last_sent < 0.1 and t - self._resumed >= 0.2:
                self._next_reenter = t + 0.3
                self.reenter.append(round(t, 4))
                self._command(out, t, CMD_SET_MODE, 1.0, float(PX4_OFFBOARD), 0.0)
            if self.phase == "land":
                self._command(out, t, CMD_LAND, 0, 0, 0, float("nan"), float("nan"), float("nan"), float("nan"))
                streaming = False
        elif ph == "land":
            self.ref_p = self.ref_v = None
            if self._acked(CMD_LAND) is not None and not self.armed:
                self.phase = "done"
                self.t_done = t
        if streaming and self.phase in ("prestream", "enter", "fly"):
            self._stream(out, t)
        return out

    def _start_flying(self, t: float) -> None:
        self.phase = "fly"
        self.t_fly = t
        self.seg_i = 0
        self.seg_t0 = t
        self.seg_starts.append((0, self.f.segments[0].kind, round(t, 4)))
        self.mode_t = t

    def _advance(self, t: float) -> None:
        segs = self.f.segments
        while self.seg_i < len(segs) and t - self.seg_t0 >= segs[self.seg_i].duration:
            seg = segs[self.seg_i]
            if anchors_on_telemetry(seg):
                self.anchor = self.p
            else:
                self.anchor = end_point(seg, self.anchor)
            if seg.kind == "yaw":
                self.yaw_target = _wrap(self.yaw_target + seg.yaw)
            self.seg_t0 += seg.duration
            self.seg_i += 1
            if self.seg_i < len(segs):
                self.seg_starts.append((self.seg_i, segs[self.seg_i].kind, round(self.seg_t0, 4)))
        if self.seg_i >= len(segs):
            self.phase = "land"
            self.t_land = t

    def _current_setpoint(self, t: float) -> tuple:
        if self.phase != "fly" or self.seg_i < 0 or self.seg_i >= len(self.f.segments):
            return ("p", self.anchor, None, None)
        return setpoint_at(self.f.segments[self.seg_i], self.anchor, t - self.seg_t0)

    def _sending(self, t: float) -> bool:
        return self._current_setpoint(t)[0] is not None

    def _stream(self, out: list, t: float) -> None:
        if self.next_sp is None:
            self.next_sp = (math.floor(t / self.period) + 1) * self.period + self.f.phase
        if t < self.next_sp - 1e-9:
            return
        while self.next_sp <= t + 1e-9:
            self.next_sp += self.period
        groups, p, v, a = self._current_setpoint(t)
        self.ref_p, self.ref_v = p, v
        if groups is None:
            return
        yaw = self.yaw_target
        if self.phase == "fly" and self.f.segments[self.seg_i].kind == "yaw":
            yaw = _wrap(yaw + self.f.segments[self.seg_i].yaw)
        mask = _GROUP_IGNORE[groups] | YAW_RATE_IGNORE
        z = (0.0, 0.0, 0.0)
        msg = _m.MAVLink_set_position_target_local_ned_message(
            int(round(t * 1000)) & 0xFFFFFFFF, self.target, 1, CoordinateFrame.LOCAL_NED, mask,
            *(p or z), *(v or z), *(a or z), yaw, 0.0)
        out.append(self._frame(msg))
        if self._last_sent is None or t - self._last_sent > 0.5:
            self._resumed = t
        self._last_sent = t
        self.sent += 1
        self.sent_by_group[groups] = self.sent_by_group.get(groups, 0) + 1

    def kind_at(self, t: float) -> tuple:
        """(kind, segment index or None, seconds into it) of vehicle time ``t``."""
        if self.t_fly is None or t < self.t_fly:
            return "takeoff", None, round(t - (self.t_takeoff or 0.0), 4)
        if self.t_land is not None and t >= self.t_land:
            return "land", None, round(t - self.t_land, 4)
        idx, kind, t0 = 0, self.f.segments[0].kind, self.t_fly
        for i, k, s in self.seg_starts:
            if s <= t:
                idx, kind, t0 = i, k, s
            else:
                break
        return kind, idx, round(t - t0, 4)


# --------------------------------------------------------------------------------------
# the guard, as the daemon builds it
# --------------------------------------------------------------------------------------

def daemon_args(mode: str = "compensate", config: Optional[str] = None, gains: Optional[str] = None):
    """``mavguard proxy``'s parsed options with its defaults (the links are never opened)."""
    from mavguard.proxy.daemon import add_parser

    p = argparse.ArgumentParser()
    add_parser(p.add_subparsers())
    # no status line (the only use of --status-interval): the flight's figures are its summary
    argv = ["proxy", "--gcs", "udpin:127.0.0.1:0", "--vehicle", "udpout:127.0.0.1:1", "--mode", mode,
            "--status-interval", "0"]
    if config:
        argv += ["--config", config]
    if gains:
        argv += ["--gains", gains]
    return p.parse_args(argv)


class _NoLink:
    """Stands in for a UDP transport in ``daemon.build``: the lockstep loop moves the bytes."""

    def __init__(self, url: str):
        self.url = url

    def counters(self) -> dict:
        return {}

    def close(self) -> None:
        pass


def daemon_guard(args, log: Callable[[str], None], extra_stages: Callable[[list], list] = lambda stages: []):
    """(guard, compensate stage, alert stage, forwarder) made by ``proxy.daemon.build(args)``
    itself -- its stages, options, configuration and gains -- with two substitutions: the
    links are ``_NoLink`` (no socket is opened; the lockstep loop carries the bytes) and the
    ``Guard`` runs on the events' clock (``clock=None``).  ``extra_stages(stages)`` gives
    passive stages to append after the daemon's.  Close the forwarder after the flight
    (its wake-up pipe)."""
    from mavguard.proxy import daemon

    fwd, guard, record, alert, info = daemon.build(args, log=log, links=_NoLink, clock=None,
                                                   extra_stages=extra_stages)
    return guard, fwd.compensate, alert, fwd


class _Observer:
    """A passive stage after the daemon's: the flags as the engine gave them, and the events."""

    def __init__(self, estimators, warmup: float):
        self.estimators = estimators
        self.warmup = warmup
        self.attack = False
        self.aud = False
        self.edges: list = []  # (t, "attack" | "aud", flag, compensated, |F_hat|, r, |e_p|)
        self.flag_time = {"attack": 0.0, "aud": 0.0}  # vehicle s under each flag
        self.verdict_time = 0.0  # vehicle s with a verdict (estimating, past the warm-up)
        self._t: Optional[float] = None
        self.samples = 0
        self.events: list = []

    def estimate(self, v, out, smp) -> None:
        self.samples += 1
        est = self.estimators.get(v.sysid)
        started = None if est is None else est.started_t
        if started is not None and out.t - started < self.warmup:
            return  # the detector's warm-up: no verdict (the alert stage's rule)
        flag = reported_flag(self.estimators, v.sysid, out.flag)  # as the guard reports it
        att, aud = flag in (1, 3), flag in (2, 3)
        dt = 0.0 if self._t is None else min(max(out.t - self._t, 0.0), 0.5)
        self._t = out.t
        self.verdict_time += dt
        for name, now, before in (("attack", att, self.attack), ("aud", aud, self.aud)):
            if now:
                self.flag_time[name] += dt
            if now and not before:
                self.edges.append((out.t, name, int(flag), bool(out.compensated),
                                   float(math.sqrt(sum(float(c) ** 2 for c in out.F_hat))), float(out.r),
                                   float(math.sqrt(sum(float(c) ** 2 for c in out.e_p)))))
        self.attack, self.aud = att, aud

    def event(self, ev: dict) -> None:
        self.events.append(ev)
        if ev.get("event") == "estimator_running":  # a (re)start: the next verdict is a new one
            self.attack = self.aud = False


# --------------------------------------------------------------------------------------
# one flight
# --------------------------------------------------------------------------------------

@dataclass
class FlightResult:
    flight: dict
    result: dict  # deterministic: the same flight gives the same dict
    wall_s: float = 0.0  # not deterministic: how long it took here

    def as_dict(self) -> dict:
        return {**self.flight, **self.result, "wall_s": round(self.wall_s, 3)}


def fly(flight: Flight, *, mode: str = "compensate", config: Optional[str] = None, gains: Optional[str] = None,
        attack=None, plant: Optional[str] = None, max_extra: float = 60.0, keep: Optional[dict] = None,
        onset_at: Optional[tuple] = None, stages: Optional[list] = None,
        trace: Optional[list] = None) -> FlightResult:
    """Fly ``flight`` through the guard in lockstep; its counters.

    ``attack``: a ``sitl_mock.attacks.Attack`` (or ``sitl_mock.attack_kinds`` one) applied
    by the mock's in-path attacker (``sitl_mock.attack_kinds.InPathAttacker``, which is
    ``sitl_mock.attacker.Attacker`` for the additive attacks) between the guard and the
    vehicle (None: a legitimate flight).  ``onset_at``: (segment index, fraction, length
    s): the attack starts ``fraction`` of the way into that segment, when the GCS gets
    there, and lasts ``length`` s (its ``onset`` and ``until`` are set then; before, the
    attack is off).  ``plant``: the mock's plant (default: ``plant_for(flight.vehicle)``).
    ``stages``: more passive stages to append after the daemon's (a recorder).
    ``trace``: a list that receives (t, x, y, z, |e_p| or nan) of the vehicle's true
    position every 20 ms of the setpoint phase.  ``keep``: a dict that receives the raw
    records (for tests and diagnosis).
    """
    from sitl_mock.attack_kinds import InPathAttacker as Attacker
    from sitl_mock.vehicle import Vehicle, VehicleConfig

    w0 = time.perf_counter()
    plant = plant or plant_for(flight.vehicle)
    rejected: dict = {}  # why the vehicle refused setpoints (its setpoint log)

    def sp_log(rec: dict) -> None:
        if not rec["accepted"]:
            why = f"{rec.get('reason', '?')} (from {rec['sysid']}/{rec['compid']})"
            rejected[why] = rejected.get(why, 0) + 1

    vcfg = VehicleConfig(autopilot=flight.autopilot, plant=plant, sigma_p=flight.sigma_p, sigma_v=flight.sigma_v,
                         seed=flight.seed, setpoint_log=sp_log)
    vehicle = Vehicle(vcfg)
    relay = None
    if attack is not None:
        relay = Attacker(attack, wall=lambda: vehicle.t)
        if onset_at is not None:
            attack.onset, attack.until = math.inf, None
    gcs = GcsScript(flight)
    log_lines: list = []
    obs: list = []

    extra = list(stages or ())

    def observer(daemon_stages):
        est = next(st.estimators for st in daemon_stages if type(st).__name__ == "DetectStage")
        warmup = next(st.warmup for st in daemon_stages if type(st).__name__ == "AlertStage")
        obs.append(_Observer(est, warmup))
        for st in extra:
            if hasattr(st, "bind"):
                st.bind(est, warmup)
        return obs + extra

    guard, compensate, alert, fwd = daemon_guard(daemon_args(mode, config, gains), log_lines.append, observer)
    obs = obs[0]
    counts = {"gcs_setpoints": 0, "rewritten": 0, "guard_setpoints": 0, "guard_frames_to_vehicle": 0,
              "guard_frames_to_gcs": 0, "vehicle_datagrams": 0, "gcs_datagrams": 0}
    rewrites_by_kind: dict = {}
    guard.connect(lambda: None, lambda: dict(counts))
    transform = compensate.transform if compensate.enabled else None
    track: dict = {}  # kind -> [n, sum |e_p|, max |e_p|]
    first_rewrite = []

    def to_vehicle(data: bytes) -> None:
        if relay is not None:
            data = relay.from_upstream(data)
        vehicle.receive(data)

    def flush(now: float) -> None:
        box = guard.outbox
        while box:
            direction, data = box.popleft()
            if direction == VEHICLE:
                counts["guard_frames_to_vehicle"] += 1
                if len(data) > 9 and data[0] == 0xFD and int.from_bytes(data[7:10], "little") == MSG_SETPOINT:
                    counts["guard_setpoints"] += 1
                to_vehicle(data)
            else:
                counts["guard_frames_to_gcs"] += 1
                gcs.receive(data, now)

    armed_at = onset_at is not None and relay is not None  # the onset is set when the GCS gets there
    end_us = int((flight.duration + max_extra) * 1e6)
    next_tick = 0.0
    reason = "timeout"
    while vehicle.t_us < end_us:
        vehicle.step()
        now = vehicle.t_us * 1e-6
        t_ns = vehicle.t_us * 1000
        for data in vehicle.take_outbox():
            if relay is not None:
                data = relay.from_downstream(data)
            counts["vehicle_datagrams"] += 1
            gcs.receive(data, now)  # the loop sends first
            items = split(data)
            if any(type(it) is Frame and it.msgid in GUARD_INTEREST for it in items):
                guard.process([VehicleDatagram(now, t_ns, items)])
                flush(now)
        # the vehicle's truth against what the GCS asks for, at each telemetry sample time
        if trace is not None and vehicle.t_us % 20000 == 0 and gcs.phase == "fly":
            p = vehicle.true_state.position
            trace.append((round(now, 6), p[0], p[1], p[2],
                          math.dist(p, gcs.ref_p) if gcs.ref_p is not None else math.nan))
        if vehicle.t_us % 20000 == 0 and gcs.phase == "fly" and gcs.ref_p is not None:
            kind = gcs.kind_at(now)[0]
            p = vehicle.true_state.position
            e = math.dist(p, gcs.ref_p)
            tr = track.setdefault(kind, [0, 0.0, 0.0])
            tr[0] += 1
            tr[1] += e
            tr[2] = max(tr[2], e)
        sent = gcs.poll(now)
        if armed_at and gcs.seg_i >= onset_at[0]:
            armed_at = False
            if gcs.seg_i == onset_at[0] and gcs.phase == "fly":
                seg = flight.segments[onset_at[0]]
                attack.onset = gcs.seg_t0 + onset_at[1] * seg.duration
                attack.until = attack.onset + onset_at[2]
            # else the GCS went past it (it landed early): the attack stays off
        for data in sent:
            counts["gcs_datagrams"] += 1
            items = split(data)
            sps = []
            for it in items:
                if type(it) is Frame and it.msgid == MSG_SETPOINT:
                    sp = Setpoint(it)
                    if transform is not None:
                        sp.new = transform(sp, now)
                    sps.append(sp)
            repl = {sp.frame: sp.new for sp in sps if sp.new is not None}
            out = join(items, repl) if repl else data
            counts["gcs_setpoints"] += len(sps)
            if out != data:
                n = sum(1 for sp in sps if sp.new is not None and sp.new != data[sp.frame.offset:sp.frame.end])
                counts["rewritten"] += n
                k = gcs.kind_at(now)[0]
                rewrites_by_kind[k] = rewrites_by_kind.get(k, 0) + n
                if not first_rewrite:
                    first_rewrite.append(gcs.kind_at(now))
            to_vehicle(out)
            if sps:
                guard.process([GcsDatagram(now, t_ns, items, sps)])
            flush(now)
        guard.idle(now)
        if now >= next_tick:
            next_tick = now + 0.1
            guard.tick(now)
        flush(now)
        if gcs.phase == "done":
            reason = "landed"
            break
    guard.done()
    flush(vehicle.t)
    fwd.close()
    wall = time.perf_counter() - w0
    res = _summarise(flight, gcs, guard, obs, log_lines, counts, rewrites_by_kind, track, vehicle, reason,
                     first_rewrite, relay, rejected)
    if keep is not None:
        keep.update(gcs=gcs, guard=guard, observer=obs, log=log_lines, vehicle=vehicle, relay=relay)
    return FlightResult(flight.as_dict(), res, wall)


def _summarise(flight, gcs, guard, obs, log_lines, counts, rewrites_by_kind, track, vehicle, reason,
               first_rewrite, relay, rejected) -> dict:
    guard_txt = [(t, sev, text) for t, sysid, compid, sev, text in gcs.statustext if compid == guard.opts.compid]
    alarms = []
    for t, name, flag, comp, f_norm, r, ep in obs.edges:
        kind, idx, tau = gcs.kind_at(t)
        seg = flight.segments[idx] if idx is not None else None
        texts = [x[2] for x in guard_txt if t - 1e-6 <= x[0] <= t + 0.05]
        alarms.append({"t": round(t, 4), "type": name, "flag": flag, "compensated": comp, "kind": kind,
                       "segment": idx, "into_s": tau, "F_hat_norm": round(f_norm, 4), "r": round(r, 6),
                       "e_p_norm": round(ep, 4),
                       "after_gap": bool(seg is not None and seg.gap is not None and seg.gap[0] <= tau),
                       "text": texts[0] if texts else None})
    ev_counts: dict = {}
    for ev in obs.events:
        ev_counts[ev["event"]] = ev_counts.get(ev["event"], 0) + 1
    notable = [{"t": None if ev.get("t_vehicle") is None else round(ev["t_vehicle"], 4), "event": ev["event"],
                "text": ev.get("text")} for ev in obs.events
               if ev["event"] not in ("estimator_running", "estimator_paused", "rate_request")]
    stage_errors = [json.loads(x) for x in log_lines if '"stage_error"' in x]
    by_kind: dict = {}
    for a in alarms:
        d = by_kind.setdefault(a["kind"], {"attack": 0, "aud": 0})
        d[a["type"]] += 1
    vc = vehicle.counters
    docs = [guard.summary(v) for v in guard.vehicles.values()]
    echo = docs[0].get("echo") if docs else None
    mm = docs[0].get("model_mismatch") if docs else None
    mm_t = [ev.get("t_vehicle") for ev in obs.events if ev["event"] == "model_mismatch"]
    return {
        "end": reason,
        "sim_s": round(vehicle.t, 3),
        "fly_s": round((gcs.t_land or vehicle.t) - (gcs.t_fly or vehicle.t), 3),
        "t_fly": None if gcs.t_fly is None else round(gcs.t_fly, 4),
        "flight_s": round((gcs.t_done or vehicle.t) - (gcs.t_takeoff or 0.0), 3),
        "samples_estimated": obs.samples,
        "false_attack_flags": sum(1 for a in alarms if a["type"] == "attack"),
        "false_aud_flags": sum(1 for a in alarms if a["type"] == "aud"),
        "attack_flag_s": round(obs.flag_time["attack"], 3),
        "aud_flag_s": round(obs.flag_time["aud"], 3),
        "verdict_s": round(obs.verdict_time, 3),
        "alarms": alarms,
        "by_kind": by_kind,
        "gcs_setpoints": counts["gcs_setpoints"],
        "rewritten_setpoints": counts["rewritten"],
        "rewritten_by_kind": dict(sorted(rewrites_by_kind.items())),
        "first_rewrite": None if not first_rewrite else list(first_rewrite[0]),
        "guard_setpoints": counts["guard_setpoints"],
        "guard_frames_to_vehicle": counts["guard_frames_to_vehicle"],
        "guard_statustext": [list(x) for x in guard_txt],
        "events": dict(sorted(ev_counts.items())),
        "notable_events": notable[:50],
        "stage_errors": guard.counters["stage_errors"],
        # an estimator that raises pauses and flags nothing: a run with them measures nothing
        "estimator_errors": sum(1 for x in log_lines if '"estimator_error"' in x),
        "stage_error_lines": stage_errors[:5],
        "fail_open_events": guard.counters["fail_open_events"],
        "tracking": {k: {"n": n, "mean_m": round(s / n, 4), "max_m": round(mx, 4)}
                     for k, (n, s, mx) in sorted(track.items())},
        "reentries": gcs.reenter,
        "mock": {"setpoints": vc.get("setpoints", 0), "setpoints_rejected": vc.get("setpoints_rejected", 0),
                 "rejected_why": dict(sorted(rejected.items())),
                 "setpoints_ignored": vc.get("setpoints_ignored", 0), "diverged": vc.get("diverged", 0),
                 "mode_last": vehicle.mode, "armed_last": vehicle.armed},
        "segments_flown": len(gcs.seg_starts),
        # the vehicle's echo (proxy/echo.py) and the model-mismatch verdict on it (proxy/mismatch.py)
        "echo": None if echo is None else {k: echo[k] for k in ("echoes", "matched", "mismatched", "timing",
                                                                 "withdrawn", "first_mismatch_t")},
        "model_mismatch_t": None if not mm_t or mm_t[0] is None else round(mm_t[0], 4),
        "model_mismatch": mm,
        "attacker": None if relay is None else relay.counters["setpoints_tampered"],
        **({} if relay is None else {"attack": _attack_record(relay.attack)}),
    }


def _attack_record(attack) -> dict:
    """The attack as flown: its kind and parameters, its onset and end (vehicle s)."""
    d = dict(attack.describe())
    for k in ("onset", "until"):
        v = getattr(attack, k, None)
        d[k] = None if v is None or not math.isfinite(v) else round(float(v), 6)
    return d
