"""More desired-trajectory attacks, and the in-path attacker that can apply all of them.

``attacks.py`` has the paper's bias (Eq. 6) and hybrid (Eq. 8-10) attacks, a step and a
ramp: additive offsets delta(t) with delta' on the velocity and delta'' on the
acceleration fields.  This module adds what an evaluation of a detector needs besides:

* ``Drift``: a slow ramp, delta = rate * tau without a limit (cm/s, not m/s);
* ``Intermittent``: an offset switched on for ``on`` s and off for ``off`` s, periodically;
* ``FieldOffset``: an offset on the velocity fields only (``field = "velocity"``) or the
  acceleration fields only (``"acceleration"``), position and the other field untouched:
  what an attacker does who tampers only one group of the setpoint;
* ``Freeze``: replays the last setpoint seen before onset in place of every later one
  (its type_mask and fields, with the current header and time_boot_ms): the vehicle
  keeps flying the old command;
* ``Disguised``: shaped to look like an abrupt unknown disturbance inside its bounds:
  a piecewise-constant acceleration, each axis within ``bound`` (the disturbance
  model's |D_v| max|dd|), switched at random times, delivered through whichever field
  the setpoint carries (a position offset a / kp, else a velocity offset a / kv, else an
  acceleration offset a).

``Freeze`` and ``Disguised`` need to see the setpoint they rewrite (its fields, its
type_mask); they have ``rewrite(msg, t) -> bool`` instead of an additive signal, and
``InPathAttacker`` (an ``attacker.Attacker`` that understands ``rewrite``) applies them.
For every other attack ``InPathAttacker`` is exactly ``Attacker``.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass, field
from typing import Optional

from pymavlink.dialects.v20 import ardupilotmega as M

from .attacker import Attacker
from .attacks import ZERO, Attack, Ramp, Signal
from .dynamics import Vec3, _vec3
from .mavconst import AXIS_BITS, FORCE_BIT, FRAME_LOCAL_NED, MSG_SETPOINT

__all__ = ["Drift", "Intermittent", "FieldOffset", "Freeze", "Disguised", "InPathAttacker", "SETPOINT_FIELDS"]

#: the fields of SET_POSITION_TARGET_LOCAL_NED a replay copies
SETPOINT_FIELDS = ("type_mask", "x", "y", "z", "vx", "vy", "vz", "afx", "afy", "afz", "yaw", "yaw_rate")
_GROUPS = (("x", "y", "z"), ("vx", "vy", "vz"), ("afx", "afy", "afz"))


@dataclass
class Drift(Ramp):
    """A slow drift: delta = rate * tau, no limit (a ramp the eye would call a creep)."""

    kind = "drift"


@dataclass
class Intermittent(Attack):
    """``magnitude`` [m] for ``on`` s, nothing for ``off`` s, repeated from onset."""

    magnitude: Vec3 = (1.0, 0.0, 0.0)
    on: float = 1.0
    off: float = 1.0
    onset: float = 5.0
    until: Optional[float] = None
    kind = "intermittent"

    def __post_init__(self):
        self.magnitude = _vec3(self.magnitude, "magnitude")
        if not (self.on > 0 and self.off > 0):
            raise ValueError("on and off must be > 0 s")

    def active(self, tau: float) -> bool:
        return math.fmod(tau, self.on + self.off) < self.on

    def signal(self, tau: float) -> Signal:
        return (self.magnitude, ZERO, ZERO) if self.active(tau) else (ZERO, ZERO, ZERO)

    def describe(self) -> dict:
        return {"kind": self.kind, "onset": self.onset, "magnitude": list(self.magnitude), "on": self.on,
                "off": self.off}


@dataclass
class FieldOffset(Attack):
    """A constant ``offset`` on one group of fields only: ``field`` "velocity" [m/s] or
    "acceleration" [m/s^2].  A setpoint without that group is relayed unchanged."""

    offset: Vec3 = (1.0, 0.0, 0.0)
    field: str = "velocity"
    onset: float = 5.0
    until: Optional[float] = None

    def __post_init__(self):
        self.offset = _vec3(self.offset, "offset")
        if self.field not in ("velocity", "acceleration"):
            raise ValueError(f"field must be velocity or acceleration, got {self.field!r}")

    @property
    def kind(self) -> str:  # type: ignore[override]
        return self.field

    def signal(self, tau: float) -> Signal:
        return (ZERO, self.offset, ZERO) if self.field == "velocity" else (ZERO, ZERO, self.offset)

    def describe(self) -> dict:
        return {"kind": self.kind, "onset": self.onset, "offset": list(self.offset), "field": self.field}


def _window(attack: Attack, t: float) -> bool:
    until = getattr(attack, "until", None)
    return t >= attack.onset and (until is None or t < until)


@dataclass
class Freeze(Attack):
    """Replay the last setpoint seen before onset (all its fields and its type_mask)."""

    onset: float = 5.0
    until: Optional[float] = None
    kind = "freeze"
    frozen: Optional[dict] = field(default=None, repr=False)

    def rewrite(self, msg, t: float) -> bool:
        if not _window(self, t):
            if t < self.onset:
                self.frozen = {k: getattr(msg, k) for k in SETPOINT_FIELDS}
            return False
        if self.frozen is None:
            return False
        for k, v in self.frozen.items():
            setattr(msg, k, v)
        return True

    def describe(self) -> dict:
        return {"kind": self.kind, "onset": self.onset}


@dataclass
class Disguised(Attack):
    """A piecewise-constant acceleration inside a disturbance's bounds, delivered through
    the setpoint's own fields.

    ``bound`` [m/s^2] per axis; each ``hold`` range [s] a new value is drawn, uniform in
    ``[-share * bound, share * bound]`` per axis (``seed`` makes the draws), the sign of
    the first forced to the largest share so it does something from onset.  ``kp``,
    ``kv``: the position controller's gains, to turn the acceleration into a position or
    velocity offset (the effect of delta on Eq. 5 is kp delta, kv delta')."""

    bound: Vec3 = (0.16, 0.08, 0.08)
    share: float = 1.0
    hold: tuple = (1.0, 4.0)
    kp: Vec3 = (6.0, 6.0, 6.0)
    kv: Vec3 = (8.0, 8.0, 15.0)
    seed: int = 0
    onset: float = 5.0
    until: Optional[float] = None
    kind = "disguised"

    def __post_init__(self):
        self.bound = _vec3(self.bound, "bound")
        self.kp, self.kv = _vec3(self.kp, "kp"), _vec3(self.kv, "kv")
        if not 0 < self.share <= 1:
            raise ValueError("share must be in (0, 1]: the attack stays inside the disturbance's bounds")
        if min(self.bound) < 0 or min(self.kp) <= 0 or min(self.kv) <= 0:
            raise ValueError("bound must be >= 0 and kp, kv > 0")
        rng = random.Random(self.seed)
        self._switch: list = []  # (tau, acceleration) from tau on
        tau = 0.0
        for k in range(64):
            a = tuple(rng.uniform(-1.0, 1.0) * self.share * b for b in self.bound)
            if k == 0:
                a = tuple(math.copysign(self.share * b, c) for b, c in zip(self.bound, a))
            self._switch.append((tau, a))
            tau += rng.uniform(*self.hold)

    def accel(self, tau: float) -> Vec3:
        a = ZERO
        for t0, v in self._switch:
            if t0 <= tau:
                a = v
            else:
                break
        return a

    def signal(self, tau: float) -> Signal:  # its effect, as an acceleration (for plots)
        return ZERO, ZERO, self.accel(tau)

    def rewrite(self, msg, t: float) -> bool:
        if not _window(self, t):
            return False
        a = self.accel(t - self.onset)
        mask = msg.type_mask
        changed = False
        for i in range(3):
            for g, scale in ((0, self.kp[i]), (1, self.kv[i]), (2, 1.0)):
                if g == 2 and mask & FORCE_BIT:
                    break
                if not mask & AXIS_BITS[g][i]:  # the first group this axis carries
                    name = _GROUPS[g][i]
                    setattr(msg, name, getattr(msg, name) + a[i] / scale)
                    changed = changed or a[i] != 0.0
                    break
        return changed

    def describe(self) -> dict:
        return {"kind": self.kind, "onset": self.onset, "bound": list(self.bound), "share": self.share,
                "hold": list(self.hold), "seed": self.seed}


class InPathAttacker(Attacker):
    """``Attacker`` that also applies attacks with ``rewrite(msg, t)`` (``Freeze``,
    ``Disguised``): the setpoint decoded, rewritten in place, re-packed with a valid CRC
    and the sender's header, counted like the additive attacks."""

    def _tamper(self, frame: bytes) -> Optional[bytes]:
        hook = getattr(self.attack, "rewrite", None)
        if hook is None:
            return super()._tamper(frame)
        c = self.counters
        msgs = self._setpoint_decoder.decode(frame)
        if len(msgs) != 1 or msgs[0].get_msgId() != MSG_SETPOINT:
            c["setpoints_bad"] += 1
            return None
        m = msgs[0]
        c["setpoints_seen"] += 1
        if m.coordinate_frame != FRAME_LOCAL_NED:
            c["setpoints_other_frame"] += 1
            return None
        t = self.clock.now(self.wall())
        if t is None:
            c["setpoints_no_clock"] += 1
            return None
        if not hook(m, t):
            c["setpoints_before_onset"] += 1
            return None
        raw = bytes(frame)
        v1 = raw[0] == M.PROTOCOL_MARKER_V1
        signed = (not v1) and bool(raw[2] & M.MAVLINK_IFLAG_SIGNED)
        new = self._repack(m, raw, v1, signed)
        if new is None:
            c["setpoints_bad"] += 1
            return None
        if signed and self.key is None:
            c["setpoints_unsignable"] += 1
        c["setpoints_tampered"] += 1
        if self.log is not None:
            self.log({"event": "tamper", "t": round(t, 6), "kind": self.attack.kind, "type_mask": m.type_mask})
        return new

