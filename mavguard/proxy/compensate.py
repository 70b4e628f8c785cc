"""Compensate: the one stage on the hot path.  It rewrites a GCS setpoint before it is sent.

Called by the forwarding loop for every SET_POSITION_TARGET_LOCAL_NED from the GCS,
before the datagram goes to the vehicle.  It costs a dictionary look-up unless the
vehicle's estimator is compensating; then it interprets the setpoint (as the
vehicle will), asks the engine for the corrected one (``Engine.forward``: it uses
the correction of the last telemetry sample, it never waits for a new one) and
re-packs the frame (``protocol.replace_setpoint``: same sysid / compid / seq, new
CRC, every other byte kept).

Every setpoint form the guard reads (``autopilot.interpret``) is rewritten in the form
the GCS used (``autopilot.Placement``): a SET_POSITION_TARGET_GLOBAL_INT as GLOBAL_INT
with lat_int / lon_int / alt moved, an offset or body frame setpoint in its frame
relative to the pose it was read with, so the vehicle's own conversion lands on the
corrected local point.

What the vehicle receives while compensating:

* ``delivery = "accel"`` (default): position + velocity + acceleration, the
  acceleration carrying the GCS's feed-forward plus u_c.  A GCS that sent position
  only gets velocity 0 (its meaning when absent, for PX4 and ArduPilot) and the
  acceleration u_c; a GCS that sent velocity (+acceleration) without position gets
  velocity + acceleration.  PX4 offboard and ArduPilot GUIDED both accept these.
* ``delivery = "offset"``: the position moved by u_c / kp (Eq. 5: the same
  acceleration demand at the vehicle's position gain), for autopilots that ignore
  acceleration feed-forward; velocity and acceleration as the GCS sent them.
* A global setpoint with a position always gets the offset (lat / lon / alt shifted,
  the GCS's type_mask kept): ArduPilot drops the acceleration of a GLOBAL_INT position
  (``set_pos_vel_NEU_m``) and a goto (position alone, ``set_destination``) would change
  sub-mode if given a velocity.

Fail-open (forwarded unchanged, the detect stage and the alerts are told): the
stages are stalled or the queue overflowed; the frame is signed and the guard has no
``--signing-key`` (a rewritten frame would fail the vehicle's signature check); the
signature does not verify (never re-sign a forgery); the engine raised.
"""

from __future__ import annotations

from collections import deque

from pymavlink.dialects.v20 import ardupilotmega as _dialect

from mavguard.protocol.errors import ProtocolError, RemoteProtocolError, SigningKeyRequired
from mavguard.protocol.frames import parse_frame
from mavguard.estimation.model import Reference
from mavguard.protocol.setpoint import (ACCELERATION_IGNORE, FORCE_SET, POSITION_IGNORE, VELOCITY_IGNORE,
                                        replace_setpoint)

from .autopilot import LOCAL_PLACEMENT, interpret
from .detect import Estimators
from .events import decode_setpoint
from .guard import VEHICLE

__all__ = ["CompensateStage"]


class CompensateStage:
    def __init__(self, estimators: Estimators, enabled: bool, signing_key=None, refresh: bool = True):
        self.estimators = estimators
        self.enabled = enabled
        self.key = signing_key
        self.refresh = refresh
        self.guard = None
        self.errors = 0
        self.refreshes = 0
        self._withheld: dict = {}  # sysid -> refreshes not sent: the GCS's stream had stopped
        self._last: dict = {}  # sysid -> (the GCS's last Setpoint, its reference)
        self._stream: dict = {}  # sysid -> (vehicle time of the GCS's last setpoint, its last intervals)
        self._rewritten: dict = {}  # sysid -> setpoints rewritten
        self._refused: dict = {}  # sysid -> rewrites refused (signed, no key / bad signature)

    def attach(self, guard) -> None:
        self.guard = guard

    def describe(self, v, doc: dict) -> None:
        doc["rewritten"] = self._rewritten.get(v.sysid, 0)
        doc["rewrite_refused"] = self._refused.get(v.sysid, 0)
        doc["refresh_withheld"] = self._withheld.get(v.sysid, 0)

    def _refuse(self, v, reason: str) -> None:
        self._refused[v.sysid] = self._refused.get(v.sysid, 0) + 1
        self.guard.fail_open(v, reason)

    def transform(self, sp, now: float):
        """Bytes to send instead of the GCS setpoint ``sp`` (``events.Setpoint``), or None to
        send it as it is.  Decodes and interprets it (once: the guard reuses both) only
        while the vehicle is compensating."""
        if not self.enabled:
            return None
        g = self.guard
        msg = sp.message()
        if msg is None:
            return None
        v = g.target(msg.target_system)
        if v is None:
            return None
        est = self.estimators.get(v.sysid)
        if est is None or not est.compensating:
            return None
        if g.stalled(now):
            g.fail_open(v, "estimator stalled or queue overflowed")
            return None
        frame = sp.frame
        try:
            it = sp.interpreted(v.autopilot, g.context(v, now))
            ref = it.ref
            if ref is None:
                return None
            fwd = est.engine.forward(ref, v.clock.now(now))
            if fwd is ref:
                return None
            if frame.signed and self.key is None:
                self._refuse(v, "setpoints are signed and the guard has no --signing-key")
                return None
            new = _rewrite(frame, it.placement, ref, _in_form(it.placement, ref, fwd, est.engine), self.key)
        except SigningKeyRequired:
            self._refuse(v, "setpoints are signed and the guard has no --signing-key")
            return None
        except RemoteProtocolError:
            self._refuse(v, "a setpoint's signature does not verify with the guard's key")
            return None
        except Exception as exc:  # noqa: BLE001 - never let a rewrite stop the frame
            self.errors += 1
            g.fail_open(v, f"rewrite failed: {type(exc).__name__}")
            return None
        self._rewritten[v.sysid] = self._rewritten.get(v.sysid, 0) + 1
        return new

    # -- the correction, delivered when it is computed ----------------------------------
    # the GCS's stream: the refresh stands in for it between its setpoints, never after it
    # stopped (docs/proxy.md, "The refresh"); its largest recent interval bounds the wait
    STREAM_INTERVALS = 16

    def reference(self, v, sp, ref, wall: float) -> None:
        self._last[v.sysid] = (sp, ref)
        if ref is None or v.ref_t is None:
            return
        prev = self._stream.get(v.sysid)
        if prev is None or v.ref_t < prev[0]:  # the first, or the vehicle's clock went back
            self._stream[v.sysid] = (v.ref_t, deque(maxlen=self.STREAM_INTERVALS))
            return
        prev[1].append(v.ref_t - prev[0])
        self._stream[v.sysid] = (v.ref_t, prev[1])

    def stream_alive(self, v, smp) -> bool:
        """Is the GCS's setpoint stream alive at sample ``smp``?  Its last setpoint is no
        older than the longest of its last ``STREAM_INTERVALS`` intervals (vehicle time):
        the next one is not yet overdue.  A target the vehicle holds without a stream (an
        ArduPilot goto: ``smp.ref_t`` is the sample's own time) is always alive."""
        if smp.ref_t is not None and smp.ref_t == smp.t:
            return True
        st = self._stream.get(v.sysid)
        if st is None or not st[1] or smp.ref_t is None:
            return False  # no stream seen yet: nothing to stand in for
        return smp.t - smp.ref_t <= max(st[1])

    def estimate(self, v, out, smp) -> None:
        """Send the GCS's last setpoint again, corrected with the u_c just computed.

        Without this the correction of sample k reaches the vehicle only with the GCS's
        next setpoint, 0 to one GCS period later, at a phase nobody controls, while the
        estimator's model has it in force from sample k on.  The refresh comes from the
        guard's own identity (like its rate requests), carries the GCS's setpoint
        (time_boot_ms, targets, frame, yaw) with the corrected fields, and is signed
        with the guard's key when it has one.
        """
        if not (self.enabled and self.refresh):
            return
        est = self.estimators.get(v.sysid)
        if est is None or not est.compensating:
            return
        last = self._last.get(v.sysid)
        if last is None or last[1] is None or (last[0].signed and self.key is None):
            return
        if not self.stream_alive(v, smp):
            # the GCS stopped: a refresh now would keep the vehicle's setpoint-loss
            # failsafe (PX4 COM_OF_LOSS_T, ArduPilot GUID_TIMEOUT) from seeing it
            self._withheld[v.sysid] = self._withheld.get(v.sysid, 0) + 1
            return
        gsp, ref = last
        sp = gsp.message()
        fwd = est.engine.forward(ref, out.t)
        if fwd is ref:
            return
        it = gsp.interpreted(v.autopilot)
        if it.placement is not None and it.placement is not LOCAL_PLACEMENT:
            self._refresh_in_form(v, sp, it.placement, ref, _in_form(it.placement, ref, fwd, est.engine))
            return
        mask = sp.type_mask
        p = v_ = a = None
        if fwd.position is not None:
            p, mask = fwd.position, mask & ~POSITION_IGNORE
        if fwd.velocity is not None:
            v_, mask = fwd.velocity, mask & ~VELOCITY_IGNORE
        if fwd.acceleration is not None:
            a, mask = fwd.acceleration, mask & ~(ACCELERATION_IGNORE | FORCE_SET)
        pick = lambda new, old: old if new is None else tuple(float(c) for c in new)  # noqa: E731
        xyz = pick(p, (sp.x, sp.y, sp.z))
        vel = pick(v_, (sp.vx, sp.vy, sp.vz))
        acc = pick(a, (sp.afx, sp.afy, sp.afz))
        msg = _dialect.MAVLink_set_position_target_local_ned_message(
            sp.time_boot_ms, sp.target_system, sp.target_component, sp.coordinate_frame, mask,
            *xyz, *vel, *acc, sp.yaw, sp.yaw_rate)
        self._send_refresh(v, msg)

    def _send_refresh(self, v, msg) -> None:
        """Send a refresh; once sent, the engine is told what the frame carries (float32,
        read in the guard's context then), as a replay reads it back, at the time the
        recording stamps."""
        def report(wall: float, data: bytes) -> None:
            try:
                sent = decode_setpoint(parse_frame(data))
            except ProtocolError:
                return
            self.guard.guard_setpoint(v, sent, wall)

        if self.guard.send(VEHICLE, msg, sent=report) is not None:
            self.refreshes += 1

    def _refresh_in_form(self, v, sp, placement, ref, fwd) -> None:
        """The refresh of a global, offset or body frame setpoint: the GCS's message with the
        corrected fields in its own frame.  A global frame keeps the origin it was read
        with.  An offset or body frame is relative to the vehicle's pose when the vehicle
        receives it (ArduPilot adds its current position and rotates by its current yaw,
        GCS_Mavlink.cpp; PX4 rotates BODY_NED by its current attitude), so the refresh is
        written against the pose now, not the pose the GCS's message was read with:
        against that one, every refresh would move the target by the distance the vehicle
        flew since, and a one-shot offset goto would run away with the vehicle.  The
        engine is told what the frame carries, read back in the guard's context when it
        is sent (``Guard.guard_setpoint``), as a replay of the recording reads it."""
        if not placement.is_global and (placement.offset is not None or placement.Rp is not None
                                        or placement.Rva is not None):
            now = interpret(sp, v.autopilot, self.guard.context(v, self.guard.clock()))
            if now.ref is None or now.placement is None:
                return  # the pose is not known now: no refresh rather than a wrong one
            placement = now.placement
        mask, pos, vel, acc = _fields(placement, ref, fwd, sp.type_mask)
        xyz = pos if pos is not None else ((sp.lat_int, sp.lon_int, sp.alt) if placement.is_global
                                           else (sp.x, sp.y, sp.z))
        vel = vel if vel is not None else (sp.vx, sp.vy, sp.vz)
        acc = acc if acc is not None else (sp.afx, sp.afy, sp.afz)
        if placement.is_global:
            lat, lon, alt = xyz
            msg = _dialect.MAVLink_set_position_target_global_int_message(
                sp.time_boot_ms, sp.target_system, sp.target_component, sp.coordinate_frame, mask,
                int(lat), int(lon), float(alt), *vel, *acc, sp.yaw, sp.yaw_rate)
        else:
            msg = _dialect.MAVLink_set_position_target_local_ned_message(
                sp.time_boot_ms, sp.target_system, sp.target_component, sp.coordinate_frame, mask,
                *xyz, *vel, *acc, sp.yaw, sp.yaw_rate)
        self._send_refresh(v, msg)


def _in_form(placement, ref: Reference, fwd: Reference, engine) -> Reference:
    """``fwd`` as it can be delivered in the GCS's form: a global position takes the
    correction as a position offset (the acceleration engine.forward put in, over kp)."""
    if placement is None or not placement.is_global or ref.position is None or fwd.position is None:
        return fwd
    if fwd.acceleration is None or ref.acceleration is fwd.acceleration:
        return fwd
    model = getattr(engine, "model", None)
    kp = getattr(model, "kp", None)
    if kp is None:
        return fwd
    da = fwd.acceleration - ref.a()
    return Reference.trusted(fwd.position + da / kp, ref.velocity, ref.acceleration, fwd.yaw)


def _fields(placement, ref: Reference, fwd: Reference, mask: int):
    """(type_mask, position, velocity, acceleration) on the wire for ``fwd``: the groups
    ``fwd`` carries in the placement's frame, the type_mask with their bits cleared."""
    pos = vel = acc = None
    if fwd.position is not None:
        pos, mask = placement.position_to_wire(fwd.position), mask & ~POSITION_IGNORE
    if fwd.velocity is not None:
        vel, mask = placement.vector_to_wire(fwd.velocity), mask & ~VELOCITY_IGNORE
    if fwd.acceleration is not None:
        acc, mask = placement.vector_to_wire(fwd.acceleration), mask & ~(ACCELERATION_IGNORE | FORCE_SET)
    return mask, pos, vel, acc


def _rewrite(frame, placement, ref: Reference, fwd: Reference, key) -> bytes:
    """The GCS's frame carrying ``fwd`` in its own form (``replace_setpoint``)."""
    if placement is None or placement is LOCAL_PLACEMENT:
        return replace_setpoint(frame, position=fwd.position, velocity=fwd.velocity,
                                acceleration=fwd.acceleration, signing_key=key)
    _, pos, vel, acc = _fields(placement, ref, fwd, 0)
    if placement.is_global:
        lat, lon, alt = pos if pos is not None else (None, None, None)
        return replace_setpoint(frame, position=None if pos is None else (lat, lon, alt), velocity=vel,
                                acceleration=acc, signing_key=key)
    return replace_setpoint(frame, position=pos, velocity=vel, acceleration=acc, signing_key=key)
