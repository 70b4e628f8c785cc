"""Seeded random legitimate flights: what an ordinary ground station asks of a vehicle.

``generate(seed, n, ...)`` gives ``n`` ``Flight`` records; flight ``i`` depends only on
(seed, i) (and the options), never on how many flights were asked for or in which
process it is flown.  A flight is a takeoff, a list of maneuver ``Segment`` s flown in
the vehicle's setpoint mode (PX4 OFFBOARD, ArduPilot GUIDED), and a landing:

* ``enter``      hover where the takeoff ended (the setpoint mode is entered here)
* ``hover``      hold a position
* ``step``       a position step of up to 10 m (position-only setpoints)
* ``velocity``   velocity-only setpoints: a ramp or a jump to a velocity, cruise, stop
* ``accel``      acceleration-only setpoints: +a then -a (bang-bang), then velocity 0
* ``trajectory`` a circle or a line with position, velocity and acceleration
                 feed-forward, started from hover and stopped (smooth time warp)
* ``yaw``        hold a position and turn to a new heading
* ``pause``      the GCS sends nothing for 0.2-2 s

Any segment but a pause may also carry a ``gap``: a shorter hiccup (0.2-0.9 s) of the
GCS's stream inside it.  Accelerations and speeds stay within ``LIMITS`` of the
vehicle, positions within a box above home (``BOX``) assuming perfect tracking; the
ground station anchors each segment on what it sees when it starts (``lockstep.py``).
"""

from __future__ import annotations

import math
import random
from dataclasses import asdict, dataclass, field
from typing import Optional

__all__ = ["KINDS", "MANEUVERS", "LIMITS", "BOX", "VehicleLimits", "Segment", "Flight", "generate",
           "flight", "flight_seed", "setpoint_at", "path_at", "end_point", "anchors_on_telemetry",
           "MAX_STEP", "PAUSE_RANGE", "GAP_RANGE", "NOISE_MAX"]

#: every kind a moment of a flight is attributed to, in flight order
KINDS = ("takeoff", "enter", "hover", "step", "velocity", "accel", "trajectory", "yaw", "pause", "land")
#: the maneuvers the generator mixes (each flight has each once when its length allows)
MANEUVERS = ("step", "velocity", "accel", "trajectory", "yaw", "pause")

MAX_STEP = 10.0  # m: the largest position step
PAUSE_RANGE = (0.2, 2.0)  # s: a pause in the GCS's stream (a pause segment)
GAP_RANGE = (0.2, 0.9)  # s: a hiccup inside another segment
NOISE_MAX = (0.05, 0.1)  # sigma_p [m], sigma_v [m/s] of the telemetry noise, when on
GRAVITY = 9.80665

#: NED box the planned positions stay in: |x|, |y| <= 25 m, 2.5 to 8 m above home
BOX = ((-25.0, 25.0), (-25.0, 25.0), (-8.0, -2.5))


@dataclass(frozen=True)
class VehicleLimits:
    """What a GCS may ask of a vehicle: the autopilot's own limits on its setpoints."""

    name: str
    accel_xy: float  # m/s^2, horizontal acceleration
    accel_z: float  # m/s^2, vertical acceleration
    speed_xy: float  # m/s
    speed_z: float  # m/s
    source: str = ""


# The paper's vehicle has only its 45 degree tilt limit (g tan 45 = 9.8 m/s^2: 80 % of it);
# PX4 and ArduCopter: their default parameters.
LIMITS = {
    "paper": VehicleLimits("paper", 7.8, 4.0, 10.0, 3.0, "0.8 g tan(max_tilt 45 deg)"),
    "px4": VehicleLimits("px4", 5.0, 3.0, 12.0, 1.5,
                         "MPC_ACC_HOR_MAX 5, MPC_ACC_DOWN_MAX 3, MPC_XY_VEL_MAX 12, MPC_Z_VEL_MAX_DN 1.5"),
    "arducopter": VehicleLimits("arducopter", 4.5, 2.5, 10.0, 1.5,
                                "0.8 g tan(ANGLE_MAX 30 deg), WPNAV_SPEED 10 m/s, PILOT_SPEED_DN 1.5 m/s"),
}


@dataclass(frozen=True)
class Segment:
    """One maneuver.  ``duration`` [s] is its whole length, its final hold included.

    Fields by kind (NED, SI; unused ones keep their defaults):

    * step: ``vector`` (the position change)
    * velocity: ``vector`` (the velocity), ``ramp`` (0: a jump), ``cruise``
    * accel: ``vector`` (the acceleration), ``burst`` (each half of the bang-bang)
    * trajectory: ``shape`` circle|line, ``speed``, ``ramp``, ``cruise``; circle:
      ``radius``, ``vector`` (unit, from the start to the centre), ``turn`` (+1 clockwise
      seen from above, -1 counter-clockwise); line: ``vector`` (unit direction)
    * yaw: ``yaw`` (the heading change, rad)
    * ``gap``: (offset, length) of a hiccup of the stream inside the segment, or None
    """

    kind: str
    duration: float
    vector: tuple = (0.0, 0.0, 0.0)
    ramp: float = 0.0
    cruise: float = 0.0
    burst: float = 0.0
    shape: str = ""
    speed: float = 0.0
    radius: float = 0.0
    turn: int = 1
    yaw: float = 0.0
    gap: Optional[tuple] = None

    def as_dict(self) -> dict:
        d = {"kind": self.kind, "duration": round(self.duration, 4)}
        defaults = Segment(self.kind, self.duration)
        for k, v in asdict(self).items():
            if k in ("kind", "duration") or v == getattr(defaults, k):
                continue
            d[k] = [round(c, 4) for c in v] if isinstance(v, tuple) else (round(v, 4) if isinstance(v, float) else v)
        return d


@dataclass
class Flight:
    """One legitimate flight: who flies what, with which GCS and telemetry noise."""

    index: int
    seed: int
    vehicle: str  # paper | px4 | arducopter (LIMITS)
    autopilot: str  # px4 | ardupilot
    duration: float  # s: the planned length, boot to touchdown
    rate: float  # Hz: the GCS's setpoint rate
    phase: float  # s: its first setpoint's offset within its period
    altitude: float  # m above home after the takeoff
    sigma_p: float = 0.0
    sigma_v: float = 0.0
    segments: list = field(default_factory=list)

    def as_dict(self) -> dict:
        return {"index": self.index, "seed": self.seed, "vehicle": self.vehicle, "autopilot": self.autopilot,
                "duration": self.duration, "rate": self.rate, "phase": round(self.phase, 6),
                "altitude": round(self.altitude, 4), "sigma_p": round(self.sigma_p, 6),
                "sigma_v": round(self.sigma_v, 6), "segments": [s.as_dict() for s in self.segments]}


def flight_seed(seed: int, index: int) -> int:
    """Flight ``index``'s own seed (the telemetry noise's too)."""
    return (int(seed) * 1_000_003 + int(index) * 7919 + 1) % (1 << 31)


def generate(seed: int, n: int, *, duration: float = 60.0, vehicle: str = "paper", autopilot: str = "px4",
             noise: str = "off") -> list[Flight]:
    """``n`` flights (the same (seed, i) gives the same flight i, whatever ``n``)."""
    return [flight(seed, i, duration=duration, vehicle=vehicle, autopilot=autopilot, noise=noise)
            for i in range(n)]


def _takeoff_time(altitude: float, autopilot: str) -> float:
    speed = 1.5 if autopilot == "px4" else 2.5  # MPC_TKO_SPEED, WPNAV_SPEED_UP
    return 1.5 + altitude / speed + speed / 2.0 + 1.5  # arming, climb, ramp, settle and mode change


def _land_time(altitude: float, autopilot: str) -> float:
    speed = 0.7 if autopilot == "px4" else 0.5  # MPC_LAND_SPEED, LAND_SPEED
    return altitude / speed + 1.0 + (2.5 if autopilot == "px4" else 0.5)  # descent, ramp, disarm


def flight(seed: int, index: int, *, duration: float = 60.0, vehicle: str = "paper", autopilot: str = "px4",
           noise: str = "off") -> Flight:
    if vehicle not in LIMITS:
        raise ValueError(f"vehicle must be one of {', '.join(LIMITS)}, got {vehicle!r}")
    if autopilot not in ("px4", "ardupilot"):
        raise ValueError(f"autopilot must be px4 or ardupilot, got {autopilot!r}")
    if noise not in ("on", "off", "mixed"):
        raise ValueError(f"noise must be on, off or mixed, got {noise!r}")
    fs = flight_seed(seed, index)
    rng = random.Random(fs)
    lim = LIMITS[vehicle]
    rate = float(rng.randint(10, 50))
    phase = rng.uniform(0.0, 1.0 / rate)
    altitude = rng.uniform(3.0, 6.0)
    noisy = noise == "on" or (noise == "mixed" and rng.random() < 0.5)
    sigma_p = rng.uniform(0.005, NOISE_MAX[0]) if noisy else 0.0
    sigma_v = rng.uniform(0.01, NOISE_MAX[1]) if noisy else 0.0
    f = Flight(index, fs, vehicle, autopilot, float(duration), rate, phase, altitude, sigma_p, sigma_v)
    budget = duration - _takeoff_time(altitude, autopilot) - _land_time(-BOX[2][0], autopilot)
    f.segments = _plan(rng, lim, budget, (0.0, 0.0, -altitude))
    return f


# --- planning ---------------------------------------------------------------------------

def _inside(p) -> bool:
    return all(BOX[i][0] <= p[i] <= BOX[i][1] for i in range(3))


def _clip(p) -> tuple:
    return tuple(min(BOX[i][1], max(BOX[i][0], p[i])) for i in range(3))


def _add(p, d, k=1.0) -> tuple:
    return tuple(p[i] + k * d[i] for i in range(3))


def _unit_dir(rng: random.Random, z_share: float) -> tuple:
    """A random unit vector, its vertical component scaled down by ``z_share``."""
    while True:
        v = (rng.gauss(0, 1), rng.gauss(0, 1), z_share * rng.gauss(0, 1))
        n = math.sqrt(sum(c * c for c in v))
        if n > 1e-6:
            return tuple(c / n for c in v)


def _gap(rng: random.Random, duration: float) -> Optional[tuple]:
    if rng.random() >= 0.15 or duration < 2.0:
        return None
    length = rng.uniform(*GAP_RANGE)
    return (rng.uniform(0.3, duration - length - 0.3), length)


def _scaled(v: tuple, lim_xy: float, lim_z: float) -> tuple:
    """``v`` scaled down so that its horizontal and vertical parts are within the limits."""
    h = math.hypot(v[0], v[1])
    k = 1.0
    if h > lim_xy:
        k = lim_xy / h
    if abs(v[2]) * k > lim_z:
        k = lim_z / abs(v[2])
    return tuple(c * k for c in v)


def _step(rng, lim, p):
    for _ in range(20):
        d = _unit_dir(rng, 0.4)
        mag = rng.uniform(0.5, MAX_STEP)
        q = _add(p, d, mag)
        if _inside(q):
            break
    else:
        q = _clip(q)
    vec = tuple(q[i] - p[i] for i in range(3))
    return Segment("step", rng.uniform(3.0, 7.0), vector=vec), q


def _velocity(rng, lim, p):
    for _ in range(20):
        d = _unit_dir(rng, 0.3)
        v = _scaled(tuple(c * rng.uniform(0.5, lim.speed_xy) for c in d), lim.speed_xy, lim.speed_z)
        ramp = 0.0 if rng.random() < 0.5 else rng.uniform(0.5, 2.0)
        # the ramp's acceleration (1.5 |v| / ramp at its steepest) within the limits too
        if ramp > 0:
            ramp = max(ramp, 1.5 * math.hypot(v[0], v[1]) / lim.accel_xy, 1.5 * abs(v[2]) / lim.accel_z)
        cruise = rng.uniform(0.5, 4.0)
        q = _add(p, v, cruise + ramp)  # a ramp up and a ramp down cover one ramp at full speed
        if _inside(q):
            break
    else:
        v, cruise, ramp, q = (0.0, 0.0, 0.0), 0.5, 0.0, p
    settle = rng.uniform(1.0, 2.0)  # velocity 0 before the GCS holds the position it sees
    return Segment("velocity", 2 * ramp + cruise + settle, vector=v, ramp=ramp, cruise=cruise), q


def _accel(rng, lim, p):
    for _ in range(20):
        d = _unit_dir(rng, 0.3)
        a = _scaled(tuple(c * rng.uniform(0.5, lim.accel_xy) for c in d), lim.accel_xy, lim.accel_z)
        burst = rng.uniform(0.3, 1.5)
        peak = tuple(c * burst for c in a)  # velocity at the end of the first half
        if math.hypot(peak[0], peak[1]) > lim.speed_xy or abs(peak[2]) > lim.speed_z:
            continue
        q = _add(p, a, burst * burst)
        if _inside(q):
            break
    else:
        a, burst, q = (0.0, 0.0, 0.0), 0.3, p
    settle = rng.uniform(1.0, 2.0)
    return Segment("accel", 2 * burst + settle, vector=a, burst=burst), q


def _trajectory(rng, lim, p):
    hold = rng.uniform(1.0, 3.0)
    if rng.random() < 0.5:  # a horizontal circle through p
        for _ in range(20):
            radius = rng.uniform(2.0, 8.0)
            speed = min(lim.speed_xy, rng.uniform(0.5, 1.0) * math.sqrt(0.6 * lim.accel_xy * radius))
            ramp = max(rng.uniform(1.0, 3.0), 1.5 * speed / (0.4 * lim.accel_xy))
            cruise = rng.uniform(2.0, 10.0)
            ang = rng.uniform(-math.pi, math.pi)
            u = (math.cos(ang), math.sin(ang), 0.0)
            c = _add(p, u, radius)
            if all(BOX[i][0] <= c[i] - radius and c[i] + radius <= BOX[i][1] for i in range(2)):
                seg = Segment("trajectory", 2 * ramp + cruise + hold, vector=u, ramp=ramp, cruise=cruise,
                              shape="circle", speed=speed, radius=radius, turn=rng.choice((1, -1)))
                return seg, _path_end(seg, p)
    for _ in range(40):
        d = _unit_dir(rng, 0.25)
        speed = rng.uniform(0.5, 1.0) * lim.speed_xy
        if abs(d[2]) * speed > lim.speed_z:
            speed = lim.speed_z / abs(d[2])
        ramp = max(rng.uniform(1.0, 3.0), 1.5 * speed / lim.accel_xy,
                   1.5 * abs(d[2]) * speed / lim.accel_z)
        cruise = rng.uniform(0.5, 5.0)
        q = _add(p, d, speed * (ramp + cruise))
        if _inside(q):
            seg = Segment("trajectory", 2 * ramp + cruise + hold, vector=d, ramp=ramp, cruise=cruise,
                          shape="line", speed=speed)
            return seg, q
    return Segment("hover", hold), p


def _path_end(seg: Segment, p) -> tuple:
    return tuple(path_at(seg, p, seg.duration)[0])


# --- what the GCS sends --------------------------------------------------------------

ZERO = (0.0, 0.0, 0.0)


def _warp(seg: Segment, tau: float) -> tuple:
    """(s, s', s''): arc length along a trajectory's path at ``tau``, started and stopped
    smoothly (s' goes 0 -> speed -> 0 with a smoothstep; s'' continuous, zero at the ends)."""
    V, Tr, Tc = seg.speed, seg.ramp, seg.cruise
    if tau <= 0.0:
        return 0.0, 0.0, 0.0
    if tau < Tr:
        x = tau / Tr
        return V * Tr * (x ** 3 - x ** 4 / 2), V * (3 * x * x - 2 * x ** 3), V * (6 * x - 6 * x * x) / Tr
    if tau < Tr + Tc:
        return V * Tr / 2 + V * (tau - Tr), V, 0.0
    if tau < 2 * Tr + Tc:
        x = (tau - Tr - Tc) / Tr
        return (V * Tr / 2 + V * Tc + V * Tr * (x - x ** 3 + x ** 4 / 2), V * (1 - 3 * x * x + 2 * x ** 3),
                V * (-6 * x + 6 * x * x) / Tr)
    return V * (Tr + Tc), 0.0, 0.0


def path_at(seg: Segment, p0, tau: float) -> tuple:
    """A trajectory segment's (p, v, a) at ``tau`` from its start at ``p0`` (NED)."""
    s, sd, sdd = _warp(seg, tau)
    if seg.shape == "circle":
        R, u = seg.radius, seg.vector
        c = (p0[0] + R * u[0], p0[1] + R * u[1], p0[2])
        th = math.atan2(-u[1], -u[0]) + seg.turn * s / R
        ct, st = math.cos(th), math.sin(th)
        t1 = (-seg.turn * st, seg.turn * ct, 0.0)  # unit tangent
        p = (c[0] + R * ct, c[1] + R * st, c[2])
        v = (t1[0] * sd, t1[1] * sd, 0.0)
        a = (-ct * sd * sd / R + t1[0] * sdd, -st * sd * sd / R + t1[1] * sdd, 0.0)
        return p, v, a
    d = seg.vector
    return _add(p0, d, s), tuple(c * sd for c in d), tuple(c * sdd for c in d)


def _smooth(x: float) -> float:
    return 3 * x * x - 2 * x ** 3


def setpoint_at(seg: Segment, anchor, tau: float) -> tuple:
    """What the GCS sends ``tau`` seconds into ``seg`` that starts at ``anchor``:
    (groups, p, v, a) with groups "p", "v", "a" or "pva" (None: nothing is sent)."""
    if seg.kind == "pause":
        return None, None, None, None
    g = seg.gap
    if g is not None and g[0] <= tau < g[0] + g[1]:
        return None, None, None, None
    k = seg.kind
    if k == "step":
        return "p", _add(anchor, seg.vector), None, None
    if k == "velocity":
        Tr, Tc, vec = seg.ramp, seg.cruise, seg.vector
        if Tr <= 0.0:
            f = 1.0 if tau < Tc else 0.0
        elif tau < Tr:
            f = _smooth(tau / Tr)
        elif tau < Tr + Tc:
            f = 1.0
        elif tau < 2 * Tr + Tc:
            f = 1.0 - _smooth((tau - Tr - Tc) / Tr)
        else:
            f = 0.0
        return "v", None, tuple(c * f for c in vec), None
    if k == "accel":
        b = seg.burst
        if tau < b:
            return "a", None, None, seg.vector
        if tau < 2 * b:
            return "a", None, None, tuple(-c for c in seg.vector)
        return "v", None, ZERO, None
    if k == "trajectory":
        p, v, a = path_at(seg, anchor, tau)
        return "pva", p, v, a
    return "p", tuple(anchor), None, None  # enter, hover, yaw


def anchors_on_telemetry(seg: Segment) -> bool:
    """After this segment the GCS holds where it sees the vehicle (velocity and
    acceleration setpoints do not say where it ends); otherwise at the segment's end point."""
    return seg.kind in ("velocity", "accel")


def end_point(seg: Segment, anchor) -> tuple:
    """Where a position-defined segment leaves the reference (the next one's anchor)."""
    if seg.kind == "step":
        return _add(anchor, seg.vector)
    if seg.kind == "trajectory":
        return tuple(path_at(seg, anchor, seg.duration)[0])
    return tuple(anchor)


def _plan(rng: random.Random, lim: VehicleLimits, budget: float, p0) -> list:
    """Segments for ``budget`` seconds from hover at ``p0``: each maneuver once (shuffled),
    then random ones, as long as they fit."""
    segs = [Segment("enter", rng.uniform(1.5, 3.0))]
    used = segs[0].duration
    p = p0
    first = list(MANEUVERS)
    rng.shuffle(first)
    weights = {"step": 0.22, "velocity": 0.18, "accel": 0.14, "trajectory": 0.2, "yaw": 0.1, "pause": 0.08,
               "hover": 0.08}
    kinds, w = list(weights), list(weights.values())
    tries = 0
    while tries < 50:
        kind = first.pop(0) if first else rng.choices(kinds, w)[0]
        if kind == "step":
            seg, q = _step(rng, lim, p)
        elif kind == "velocity":
            seg, q = _velocity(rng, lim, p)
        elif kind == "accel":
            seg, q = _accel(rng, lim, p)
        elif kind == "trajectory":
            seg, q = _trajectory(rng, lim, p)
        elif kind == "yaw":
            seg, q = Segment("yaw", rng.uniform(2.0, 4.0),
                             yaw=rng.choice((1, -1)) * math.radians(rng.uniform(30.0, 180.0))), p
        elif kind == "pause":
            seg, q = Segment("pause", rng.uniform(*PAUSE_RANGE)), p
        else:
            seg, q = Segment("hover", rng.uniform(1.0, 3.0)), p
        if used + seg.duration > budget:
            tries += 1
            if not first and budget - used < 1.0:
                break
            continue
        if seg.kind != "pause":
            g = _gap(rng, seg.duration)
            if g is not None:
                seg = Segment(**{**seg.__dict__, "gap": g})
        segs.append(seg)
        used += seg.duration
        p = q
    segs.append(Segment("hover", max(1.0, budget - used) if budget - used < 4.0 else rng.uniform(1.0, 2.0)))
    return segs
