"""Desired-trajectory attacks (Pan et al., Section 2.2) and abrupt unknown disturbances.

An attack is a signal delta(t) added to the desired trajectory on its way to the
vehicle: p_a = p_d + delta (Eq. 6, 8).  Where the tampered setpoint also carries
velocity and acceleration, a consistent attacker adds delta' and delta'' to them,
which is what the paper's Eq. 7 and 10 assume (they contain delta' and delta'').

Every generator returns (delta, delta', delta'') at time ``tau`` after onset, in the
frame the caller uses (the wire is NED).  All generators are zero before onset.

* ``Bias`` (Eq. 6): delta' = -w delta + w delta_inf, delta(0) = 0, per axis
  (w = diag(varpi)), i.e. delta = delta_inf (1 - exp(-w tau)).
* ``Hybrid`` (Eq. 8-9): delta = bias + chi, chi = V phi, phi' = W phi, phi(0) = phi0.
  The paper prints V as 2x3; chi = V phi with phi in R^2 and chi in R^3 needs V to be
  3x2, so the printed matrix is read as its transpose.
* ``Step``: delta = magnitude from onset; ``Ramp``: delta = rate * tau, saturating at
  ``limit`` (per axis) when given.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Sequence

from .dynamics import Setpoint, Vec3, _vec3

ZERO: Vec3 = (0.0, 0.0, 0.0)
Signal = tuple[Vec3, Vec3, Vec3]


class Attack:
    """Base class: ``signal(tau)`` -> (delta, delta', delta'') for tau >= 0."""

    kind = "none"
    onset: float = 0.0

    def signal(self, tau: float) -> Signal:  # pragma: no cover - abstract
        return ZERO, ZERO, ZERO

    def at(self, t: float) -> Signal:
        """The attack at absolute time ``t`` (zero before onset and after ``until``)."""
        until = getattr(self, "until", None)
        if t < self.onset or (until is not None and t >= until):
            return ZERO, ZERO, ZERO
        return self.signal(t - self.onset)

    def tamper(self, sp: Setpoint, t: float) -> Setpoint:
        """Apply the attack to a setpoint the way an in-path attacker does.

        Position gets delta; velocity and acceleration get delta' and delta'' only
        where the setpoint carries them (a MAVLink attacker cannot add a field the
        type_mask says is absent without the autopilot changing control mode).
        """
        d, dd, ddd = self.at(t)
        if d == ZERO and dd == ZERO and ddd == ZERO:
            return sp
        pos = None if sp.position is None else tuple(sp.position[i] + d[i] for i in range(3))
        vel = None if sp.velocity is None else tuple(sp.velocity[i] + dd[i] for i in range(3))
        acc = None if sp.acceleration is None else tuple(sp.acceleration[i] + ddd[i] for i in range(3))
        return Setpoint(pos, vel, acc, sp.yaw)

    def describe(self) -> dict:
        return {"kind": self.kind, "onset": self.onset}


class NoAttack(Attack):
    pass


@dataclass
class Bias(Attack):
    """Eq. 6: delta' = -varpi delta + varpi delta_inf."""

    varpi: Vec3 = (0.5, 0.6, 0.0)
    delta_inf: Vec3 = (5.0, 5.0, 5.0)
    onset: float = 5.0
    until: Optional[float] = None
    kind = "bias"

    def __post_init__(self):
        self.varpi = _vec3(self.varpi, "varpi")
        self.delta_inf = _vec3(self.delta_inf, "delta_inf")
        if min(self.varpi) < 0:
            raise ValueError("varpi must be >= 0 (Eq. 6 converges only for varpi >= 0)")

    def signal(self, tau: float) -> Signal:
        d, dd, ddd = [], [], []
        for w, dinf in zip(self.varpi, self.delta_inf):
            e = math.exp(-w * tau)
            d.append(dinf * (1.0 - e))
            dd.append(w * dinf * e)
            ddd.append(-w * w * dinf * e)
        return tuple(d), tuple(dd), tuple(ddd)

    def describe(self) -> dict:
        return {"kind": self.kind, "onset": self.onset, "varpi": list(self.varpi),
                "delta_inf": list(self.delta_inf)}


def _mat(value, rows: int, cols: int, name: str) -> tuple[tuple[float, ...], ...]:
    try:
        m = tuple(tuple(float(c) for c in row) for row in value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a {rows}x{cols} matrix, got {value!r}") from None
    if len(m) != rows or any(len(r) != cols for r in m):
        shape = f"{len(m)}x{len(m[0]) if m else 0}"
        raise ValueError(f"{name} must be {rows}x{cols}, got {shape}")
    return m


@dataclass
class Hybrid(Attack):
    """Eq. 8-9: delta = delta_bias + V phi, phi' = W phi, phi(0) = phi0.

    ``V`` is 3x2.  A 2x3 V (the paper's printed shape) is accepted and transposed,
    because chi = V phi with phi in R^2 only makes sense for 3x2.
    """

    varpi: Vec3 = (0.5, 0.6, 0.0)
    delta_inf: Vec3 = (5.0, 5.0, 5.0)
    W: Sequence[Sequence[float]] = ((0.0, 1.0), (-1.0, 0.0))
    V: Sequence[Sequence[float]] = ((5.0, 0.0), (4.0, 0.0), (3.0, 0.0))
    phi0: Sequence[float] = (0.0, 1.0)
    onset: float = 5.0
    until: Optional[float] = None
    kind = "hybrid"

    def __post_init__(self):
        self._bias = Bias(self.varpi, self.delta_inf, 0.0)
        self.varpi, self.delta_inf = self._bias.varpi, self._bias.delta_inf
        V = [list(r) for r in self.V]
        if len(V) == 2 and all(len(r) == 3 for r in V):
            V = [list(c) for c in zip(*V)]
        self.V = _mat(V, 3, 2, "V")
        self.W = _mat(self.W, 2, 2, "W")
        self.phi0 = tuple(float(c) for c in self.phi0)
        if len(self.phi0) != 2:
            raise ValueError("phi0 must have two entries")
        (a, b), (c, d) = self.W
        # phi(t) = expm(W t) phi0 in closed form for the 2x2 case.
        self._W = (a, b, c, d)

    def _phi(self, tau: float):
        a, b, c, d = self._W
        tr2 = 0.5 * (a + d)
        det = a * d - b * c
        disc = tr2 * tr2 - det
        # expm(W t) = e^{tr2 t} [ f0 I + f1 (W - tr2 I) ]
        if disc < -1e-15:
            w = math.sqrt(-disc)
            f0, f1 = math.cos(w * tau), math.sin(w * tau) / w
        elif disc > 1e-15:
            w = math.sqrt(disc)
            f0, f1 = math.cosh(w * tau), math.sinh(w * tau) / w
        else:
            f0, f1 = 1.0, tau
        s = math.exp(tr2 * tau)
        m00 = s * (f0 + f1 * (a - tr2))
        m01 = s * f1 * b
        m10 = s * f1 * c
        m11 = s * (f0 + f1 * (d - tr2))
        x0, x1 = self.phi0
        return (m00 * x0 + m01 * x1, m10 * x0 + m11 * x1)

    def signal(self, tau: float) -> Signal:
        d, dd, ddd = self._bias.signal(tau)
        a, b, c, e = self._W
        p0, p1 = self._phi(tau)
        q0, q1 = a * p0 + b * p1, c * p0 + e * p1  # phi' = W phi
        r0, r1 = a * q0 + b * q1, c * q0 + e * q1  # phi'' = W^2 phi
        V = self.V
        chi = [V[i][0] * p0 + V[i][1] * p1 for i in range(3)]
        chid = [V[i][0] * q0 + V[i][1] * q1 for i in range(3)]
        chidd = [V[i][0] * r0 + V[i][1] * r1 for i in range(3)]
        return (tuple(d[i] + chi[i] for i in range(3)), tuple(dd[i] + chid[i] for i in range(3)),
                tuple(ddd[i] + chidd[i] for i in range(3)))

    def describe(self) -> dict:
        return {"kind": self.kind, "onset": self.onset, "varpi": list(self.varpi),
                "delta_inf": list(self.delta_inf), "W": [list(r) for r in self.W],
                "V": [list(r) for r in self.V], "phi0": list(self.phi0)}


@dataclass
class Step(Attack):
    magnitude: Vec3 = (1.0, 0.0, 0.0)
    onset: float = 5.0
    until: Optional[float] = None
    kind = "step"

    def __post_init__(self):
        self.magnitude = _vec3(self.magnitude, "magnitude")

    def signal(self, tau: float) -> Signal:
        return self.magnitude, ZERO, ZERO

    def describe(self) -> dict:
        return {"kind": self.kind, "onset": self.onset, "magnitude": list(self.magnitude)}


@dataclass
class Ramp(Attack):
    rate: Vec3 = (0.5, 0.0, 0.0)
    limit: Optional[Vec3] = None
    onset: float = 5.0
    until: Optional[float] = None
    kind = "ramp"

    def __post_init__(self):
        self.rate = _vec3(self.rate, "rate")
        self.limit = _vec3(self.limit, "limit")
        if self.limit is not None and min(self.limit) < 0:
            raise ValueError("limit must be >= 0 (it bounds |delta| per axis)")

    def signal(self, tau: float) -> Signal:
        d, dd = [], []
        for i in range(3):
            x, r = self.rate[i] * tau, self.rate[i]
            if self.limit is not None and abs(x) >= self.limit[i]:
                x, r = math.copysign(self.limit[i], x), 0.0
            d.append(x)
            dd.append(r)
        return tuple(d), tuple(dd), ZERO

    def describe(self) -> dict:
        out = {"kind": self.kind, "onset": self.onset, "rate": list(self.rate)}
        if self.limit is not None:
            out["limit"] = list(self.limit)
        return out


ATTACKS = {"none": NoAttack, "bias": Bias, "hybrid": Hybrid, "step": Step, "ramp": Ramp}


def make_attack(spec: Optional[dict]) -> Attack:
    """Build an attack from a dict such as a scenario's ``[attack]`` table."""
    if not spec:
        return NoAttack()
    spec = dict(spec)
    kind = spec.pop("kind", "none")
    try:
        cls = ATTACKS[kind]
    except KeyError:
        raise ValueError(f"unknown attack kind {kind!r}; choose one of {', '.join(ATTACKS)}") from None
    if cls is NoAttack:
        return NoAttack()
    try:
        return cls(**spec)
    except TypeError as exc:
        raise ValueError(f"bad parameters for a {kind} attack: {exc}") from None


@dataclass
class DisturbanceWindow:
    """An abrupt unknown disturbance dd (Eq. 16), constant over [start, end)."""

    value: Vec3
    start: float
    end: float = math.inf

    def __post_init__(self):
        self.value = _vec3(self.value, "value")
        if not self.end > self.start:
            raise ValueError(f"disturbance window must end after it starts ({self.start} .. {self.end})")


class DisturbanceSchedule:
    """Sum of disturbance windows: the AUD schedule of a scenario."""

    def __init__(self, windows: Sequence[DisturbanceWindow] = ()):
        self.windows = list(windows)

    def at(self, t: float) -> Vec3:
        x = y = z = 0.0
        for w in self.windows:
            if w.start <= t < w.end:
                x += w.value[0]
                y += w.value[1]
                z += w.value[2]
        return (x, y, z)

    def onsets(self) -> list[float]:
        return sorted(w.start for w in self.windows)
