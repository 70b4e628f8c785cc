"""The in-path attacker: a UDP relay that tampers with the desired trajectory.

It sits where the paper's attacker sits, on the link between the trusted ground side
(mavguard / the GCS, "upstream") and the vehicle ("downstream").  Every datagram is
relayed both ways byte for byte, except SET_POSITION_TARGET_LOCAL_NED frames going
to the vehicle in MAV_FRAME_LOCAL_NED, which are rewritten (Eq. 6 / 8 of Pan et al.:
p_a = p_d + delta):

* each position axis the type_mask marks present gets delta; velocity axes get
  delta' and acceleration axes delta'' where present (a consistent attacker, as Eq. 7
  and 10 assume); an absent field stays absent (adding it would change the
  autopilot's control mode and give the attack away); acceleration fields flagged as
  force (bit 10) are left alone;
* the frame is re-packed with a valid CRC, the sender's sysid, compid and sequence
  number and the same MAVLink version; other frames in the same datagram are kept
  byte for byte;
* signed frames: with a key (``signing_key``) the tampered frame is re-signed with the
  original link id and timestamp; without one (the default) it keeps the sender's
  signature block, which no longer verifies, so a vehicle that checks signatures
  drops it.  That is what signing is for.

SET_POSITION_TARGET_GLOBAL_INT (what MAVProxy's ``guided``, QGroundControl's "go to
location" and DroneKit's ``simple_goto`` send) in GLOBAL(_INT) or
GLOBAL_RELATIVE_ALT(_INT) gets the same delta on the ground: lat_int / lon_int move by
delta's north / east metres (ArduPilot's ``Location::offset``, libraries/AP_Common/
Location.cpp), alt by -delta_down, rounded to the wire's 1e-7 degree; velocity and
acceleration (NED) as above.

Setpoints in other frames (LOCAL_OFFSET_NED, BODY_NED, BODY_OFFSET_NED, terrain) are
relayed unchanged and counted (``setpoints_other_frame``): the attack is defined on the
desired trajectory in the local or global frame.

Time: the attack schedule is on the vehicle clock.  The attacker learns it from the
time_boot_ms of the telemetry it relays upstream (ATTITUDE, LOCAL_POSITION_NED,
GLOBAL_POSITION_INT, SYSTEM_TIME, POSITION_TARGET_LOCAL_NED, ATTITUDE_QUATERNION) and
extrapolates between samples at the rate it measures between them.  Until it has seen
one, the vehicle time is unknown and nothing is tampered with.

``Attacker`` is sans-I/O (``from_upstream(bytes)`` / ``from_downstream(bytes)`` return
the bytes to forward); ``serve_attacker`` is the relay loop.
"""

from __future__ import annotations

import json
import select
import struct
import sys
import time
from collections import deque
from typing import Callable, Optional

from pymavlink.dialects.v20 import ardupilotmega as M

from .attacks import Attack, NoAttack
from .codec import Decoder
from .location import ardupilot_offset
from .mavconst import AXIS_BITS, FORCE_BIT, FRAME_LOCAL_NED, MSG_SETPOINT

MSG_SETPOINT_GLOBAL = M.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT
SETPOINT_IDS = frozenset((MSG_SETPOINT, MSG_SETPOINT_GLOBAL))
GLOBAL_FRAMES = frozenset((M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_INT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                           M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT))

TIME_BOOT_MS_MSGS = frozenset((
    M.MAVLINK_MSG_ID_ATTITUDE, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    M.MAVLINK_MSG_ID_SYSTEM_TIME, M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED,
    M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
))
AXES = (("x", "y", "z"), ("vx", "vy", "vz"), ("afx", "afy", "afz"))


def split_frames(data: bytes) -> list[tuple[int, int, Optional[int]]]:
    """Cut a datagram into (start, end, msgid) pieces by MAVLink header lengths.

    Pieces that are not a complete frame (garbage, a truncated tail) come back with
    msgid None.  Nothing is validated here; it only finds where frames may be.
    """
    out = []
    i, n = 0, len(data)
    garbage_start = None
    while i < n:
        b = data[i]
        if b == M.PROTOCOL_MARKER_V2 and i + 10 <= n:
            ln = data[i + 1] + 12 + (13 if data[i + 2] & M.MAVLINK_IFLAG_SIGNED else 0)
            mid = data[i + 7] | (data[i + 8] << 8) | (data[i + 9] << 16)
        elif b == M.PROTOCOL_MARKER_V1 and i + 6 <= n:
            ln = data[i + 1] + 8
            mid = data[i + 5]
        else:
            if garbage_start is None:
                garbage_start = i
            i += 1
            continue
        if i + ln > n:
            if garbage_start is None:
                garbage_start = i
            break
        if garbage_start is not None:
            out.append((garbage_start, i, None))
            garbage_start = None
        out.append((i, i + ln, mid))
        i += ln
    if garbage_start is not None:
        out.append((garbage_start, n, None))
    return out


class VehicleClock:
    """The vehicle's time, learnt from time_boot_ms samples and extrapolated on the wall clock."""

    WINDOW = 3.0  # wall seconds of samples kept for the rate estimate
    MIN_SPAN = 0.3  # wall seconds of samples needed before the rate is measured

    def __init__(self, speed_hint: float = 1.0):
        self.rate = float(speed_hint)
        self.samples: deque[tuple[float, float]] = deque()
        self.resets = 0

    def observe(self, t_vehicle: float, wall: float) -> None:
        s = self.samples
        if s and t_vehicle < s[-1][1] - 1.0:  # the vehicle rebooted
            s.clear()
            self.resets += 1
        if s and t_vehicle < s[-1][1]:
            return  # an older message overtaking a newer one: keep the newest
        s.append((wall, t_vehicle))
        while len(s) > 2 and wall - s[0][0] > self.WINDOW:
            s.popleft()
        w0, t0 = s[0]
        if wall - w0 >= self.MIN_SPAN and t_vehicle > t0:
            self.rate = min(1000.0, max(0.001, (t_vehicle - t0) / (wall - w0)))

    @property
    def known(self) -> bool:
        return bool(self.samples)

    def now(self, wall: float) -> Optional[float]:
        if not self.samples:
            return None
        w, t = self.samples[-1]
        return t + (wall - w) * self.rate


COUNTERS = ("up_datagrams", "down_datagrams", "up_dropped", "down_dropped", "setpoints_seen",
            "setpoints_tampered", "setpoints_before_onset", "setpoints_no_clock",
            "setpoints_other_frame", "setpoints_bad", "setpoints_unsignable", "time_samples")


class Attacker:
    """Sans-I/O relay core: bytes from one side in, bytes for the other side out."""

    def __init__(self, attack: Optional[Attack] = None, signing_key: Optional[bytes] = None,
                 speed_hint: float = 1.0, log: Optional[Callable[[dict], None]] = None,
                 wall: Callable[[], float] = time.monotonic):
        self.attack = attack or NoAttack()
        self.key = signing_key
        self.clock = VehicleClock(speed_hint)
        self.log = log
        self.wall = wall
        self.counters = dict.fromkeys(COUNTERS, 0)
        # decoding without a key: signatures are neither checked nor required
        self._setpoint_decoder = Decoder()
        self._telemetry_decoder = Decoder()

    # towards the vehicle ----------------------------------------------------------------
    def from_upstream(self, data: bytes) -> bytes:
        self.counters["up_datagrams"] += 1
        pieces = split_frames(data)
        if not any(mid in SETPOINT_IDS for _, _, mid in pieces):
            return data
        out = bytearray()
        changed = False
        for start, end, mid in pieces:
            frame = data[start:end]
            if mid in SETPOINT_IDS:
                new = self._tamper(frame)
                if new is not None:
                    out += new
                    changed = True
                    continue
            out += frame
        return bytes(out) if changed else data

    def _tamper(self, frame: bytes) -> Optional[bytes]:
        c = self.counters
        msgs = self._setpoint_decoder.decode(frame)
        if len(msgs) != 1 or msgs[0].get_msgId() not in SETPOINT_IDS:
            c["setpoints_bad"] += 1  # bad CRC or malformed: relayed as it came
            return None
        m = msgs[0]
        c["setpoints_seen"] += 1
        is_global = m.get_msgId() == MSG_SETPOINT_GLOBAL
        if m.coordinate_frame not in (GLOBAL_FRAMES if is_global else (FRAME_LOCAL_NED,)):
            c["setpoints_other_frame"] += 1
            return None
        wall = self.wall()
        t = self.clock.now(wall)
        if t is None:
            c["setpoints_no_clock"] += 1
            return None
        d, dd, ddd = self.attack.at(t)
        if d == dd == ddd == (0.0, 0.0, 0.0):
            c["setpoints_before_onset"] += 1
            return None
        mask = m.type_mask
        original, tampered = {}, {}
        for g, delta in enumerate((d, dd, ddd)):
            if g == 2 and mask & FORCE_BIT:
                continue
            if g == 0 and is_global:
                if not mask & AXIS_BITS[0][0] and not mask & AXIS_BITS[0][1]:
                    original.update(lat_int=m.lat_int, lon_int=m.lon_int)
                    m.lat_int, m.lon_int = ardupilot_offset(m.lat_int, m.lon_int, delta[0], delta[1])
                if not mask & AXIS_BITS[0][2]:
                    original["alt"] = m.alt
                    m.alt = m.alt - delta[2]  # up is -down
                continue
            for i, name in enumerate(AXES[g]):
                if not mask & AXIS_BITS[g][i]:  # this axis is present
                    v = getattr(m, name)
                    original[name] = v
                    setattr(m, name, v + delta[i])
        raw = bytes(frame)
        v1 = raw[0] == M.PROTOCOL_MARKER_V1
        signed = (not v1) and bool(raw[2] & M.MAVLINK_IFLAG_SIGNED)
        new = self._repack(m, raw, v1, signed)
        if new is None:
            c["setpoints_bad"] += 1
            return None
        check = Decoder().decode(new)  # no key: the signature is not checked, the CRC is
        if len(check) != 1:
            c["setpoints_bad"] += 1
            return None
        for name in original:
            tampered[name] = float(getattr(check[0], name))
        if signed and self.key is None:
            c["setpoints_unsignable"] += 1
        c["setpoints_tampered"] += 1
        if self.log is not None:
            self.log({"event": "tamper", "t": round(t, 6), "wall": round(wall, 6),
                      "sysid": m.get_srcSystem(), "compid": m.get_srcComponent(), "seq": m.get_seq(),
                      "time_boot_ms": m.time_boot_ms, "frame": m.coordinate_frame, "type_mask": mask,
                      "original": original, "tampered": tampered, "delta": list(d),
                      "delta_dot": list(dd), "delta_ddot": list(ddd),
                      "signed": signed, "resigned": signed and self.key is not None})
        return new

    def _repack(self, m, raw: bytes, v1: bool, signed: bool) -> Optional[bytes]:
        h = m.get_header()
        mav = M.MAVLink(None, srcSystem=h.srcSystem, srcComponent=h.srcComponent)
        mav.seq = h.seq
        if signed and self.key is not None:
            link_id = raw[-13]
            ts = int.from_bytes(raw[-12:-6], "little")
            mav.signing.secret_key = self.key
            mav.signing.sign_outgoing = True
            mav.signing.link_id = link_id
            mav.signing.timestamp = ts
        try:
            buf = bytearray(m.pack(mav, force_mavlink1=v1))
        except (struct.error, ValueError, OverflowError):
            return None
        if signed and self.key is None:
            # keep the sender's signature block: flag it in the header, fix the CRC
            buf[2] |= M.MAVLINK_IFLAG_SIGNED
            body = buf[:-2]
            crc = M.x25crc(body[1:])
            crc.accumulate(struct.pack("B", m.crc_extra))
            buf = body + struct.pack("<H", crc.crc) + raw[-13:]
        return bytes(buf)

    # towards the ground side --------------------------------------------------------------
    def from_downstream(self, data: bytes) -> bytes:
        self.counters["down_datagrams"] += 1
        pieces = split_frames(data)
        for start, end, mid in pieces:
            if mid in TIME_BOOT_MS_MSGS:
                for m in self._telemetry_decoder.decode(data[start:end]):
                    tb = getattr(m, "time_boot_ms", None)
                    if tb is not None:
                        self.clock.observe(tb / 1000.0, self.wall())
                        self.counters["time_samples"] += 1
        return data

    def summary(self) -> dict:
        c = dict(self.counters)
        for k, v in self._setpoint_decoder.counters.items():
            c["setpoint_decode_" + k] = v
        c["clock_rate"] = round(self.clock.rate, 4)
        c["clock_resets"] = self.clock.resets
        now = self.clock.now(self.wall())
        return {"vehicle_time": None if now is None else round(now, 3), "counters": c}


def serve_attacker(attacker: Attacker, up, down, duration: Optional[float], stop,
                   status_interval: Optional[float] = None) -> str:
    """Relay between ``up`` and ``down`` until ``duration`` wall seconds, or ``stop``."""
    start = time.monotonic()
    end = None if duration is None else start + duration
    next_status = start + status_interval if status_interval else None
    fds = {up.fileno(): up, down.fileno(): down}
    while not stop:
        now = time.monotonic()
        if end is not None and now >= end:
            stop.set("duration")
            break
        timeout = 0.2 if end is None else max(0.0, min(0.2, end - now))
        try:
            ready, _, _ = select.select(list(fds), [], [], timeout)
        except InterruptedError:
            continue
        for fd in ready:
            link = fds[fd]
            for data, addr in link.recv():
                link.learn(addr)
                if link is up:
                    out = attacker.from_upstream(data)
                    if down.peers:
                        down.send(out)
                    else:
                        attacker.counters["up_dropped"] += 1
                else:
                    out = attacker.from_downstream(data)
                    if up.peers:
                        up.send(out)
                    else:
                        attacker.counters["down_dropped"] += 1
        if next_status is not None and now >= next_status:
            next_status = now + status_interval
            print(json.dumps({"event": "status", **attacker.summary()}), file=sys.stderr, flush=True)
    return stop.reason or "stopped"
