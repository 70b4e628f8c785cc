"""Moving targets (takeoff, land, return): a point travelling at a bounded speed."""

from __future__ import annotations

import math
from typing import Sequence

from .dynamics import Vec3


class Ramp:
    """A straight-line target from ``start`` to ``goal``: a trapezoidal speed profile.

    It accelerates at ``accel`` to ``speed``, cruises and decelerates to stop at the
    goal, and hands the controller position, velocity and acceleration feed-forward,
    as an autopilot's trajectory generator does (no overshoot from a velocity step).
    """

    def __init__(self, start: Sequence[float], goal: Sequence[float], speed: float, t0: float,
                 accel: float = 2.0):
        self.start = tuple(start)
        self.goal = tuple(goal)
        d = [g - s for g, s in zip(goal, start)]
        self.dist = math.sqrt(sum(c * c for c in d))
        self.dir = tuple(c / self.dist for c in d) if self.dist > 1e-9 else (0.0, 0.0, 0.0)
        self.accel = a = max(1e-3, float(accel))
        vmax = max(1e-3, float(speed))
        t_a = vmax / a
        if a * t_a * t_a > self.dist:  # never reaches cruise speed
            vmax = math.sqrt(a * self.dist)
            t_a = vmax / a
        self.vmax, self.t_a = vmax, t_a
        self.t_c = max(0.0, (self.dist - a * t_a * t_a) / vmax)
        self.T = 2 * t_a + self.t_c
        self.t0 = t0

    def profile(self, tau: float) -> tuple[float, float, float]:
        """(distance, speed, acceleration) along the line at ``tau`` after the start."""
        a, t_a, t_c, vmax = self.accel, self.t_a, self.t_c, self.vmax
        if tau <= 0:
            return 0.0, 0.0, 0.0
        if tau < t_a:
            return 0.5 * a * tau * tau, a * tau, a
        if tau < t_a + t_c:
            return 0.5 * a * t_a * t_a + vmax * (tau - t_a), vmax, 0.0
        if tau < self.T:
            r = self.T - tau
            return self.dist - 0.5 * a * r * r, a * r, -a
        return self.dist, 0.0, 0.0

    def at(self, t: float) -> tuple[Vec3, Vec3, Vec3]:
        s, v, a = self.profile(t - self.t0)
        e = self.dir
        return (tuple(self.start[i] + e[i] * s for i in range(3)), tuple(e[i] * v for i in range(3)),
                tuple(e[i] * a for i in range(3)))

    def done(self, t: float) -> bool:
        return t - self.t0 >= self.T
