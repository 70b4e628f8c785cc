"""PX4's thrust vector and its saturation in the guard's envelope (docs/theory.md 15.6):
the acceleration the envelope says the vehicle produces of a demand is what the mock's
stock PX4 controller (sitl_mock/px4.py, PositionControl::_accelerationControl and
_velocityControl) makes of it, the tilt limit, the minimum thrust, the vertical priority
with its horizontal margin and the horizontal saturation included."""

import math
import random

import numpy as np

from mavguard.estimation.model import Envelope
from sitl_mock.dynamics import Setpoint, State
from sitl_mock.px4 import Px4Controller

G = 9.80665


def _produced_by_the_mock(ctl, a):
    """The specific force the mock's controller commands for an acceleration-only setpoint
    ``a`` at rest, as an acceleration (the thrust along its attitude target, plus gravity)."""
    st = State((0.0, 0.0, -5.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0),
               (0.0, 0.0, 0.0), 0.0, (0.0, 0.0, 0.0))
    ctl.reset(st)
    cmd = ctl.update(0.002, Setpoint(acceleration=a, yaw=0.0), st)
    r, p, y = cmd.attitude_target
    b3 = (math.cos(y) * math.sin(p) * math.cos(r) + math.sin(y) * math.sin(r),
          math.sin(y) * math.sin(p) * math.cos(r) - math.cos(y) * math.sin(r), math.cos(p) * math.cos(r))
    f = cmd.thrust / ctl.airframe.mass
    return np.array([-f * b3[0], -f * b3[1], G - f * b3[2]])


def _envelope(ctl):
    p = ctl._values
    h = p["MPC_THR_HOVER"]
    return Envelope(math.radians(p["MPC_TILTMAX_AIR"]), G * (1 - p["MPC_THR_MAX"] / h),
                    G * (1 - p["MPC_THR_MIN"] / h), xy_margin=p["MPC_THR_XY_MARG"] / p["MPC_THR_MAX"])


def test_the_envelope_produces_what_px4_makes_of_a_demand():
    ctl = Px4Controller()
    env = _envelope(ctl)
    old = Envelope(env.max_tilt, env.az_min, env.az_max)  # the tilt limit and the vertical clamp alone
    rng = random.Random(7)
    worst = worst_old = 0.0
    rows, want = [], []
    for _ in range(2000):
        a = (rng.uniform(-30, 30), rng.uniform(-30, 30), rng.uniform(-15, 25))
        true = _produced_by_the_mock(ctl, a)
        u = np.array([a[0] * (G - a[2]) / G, a[1] * (G - a[2]) / G, a[2]])  # (15.4), unsaturated
        for e, which in ((env, "new"), (old, "old")):
            s = e.excess(u)
            err = float(np.abs((u if s is None else u - s) - true).max())
            if which == "new":
                worst = max(worst, err)
            else:
                worst_old = max(worst_old, err)
        rows.append(u)
        want.append(true)
    assert worst < 1e-9
    assert worst_old > 5.0  # the rule matters: without it the climb's horizontal was 2x off
    U = np.array(rows)
    assert np.abs(U - env.excess(U) - np.array(want)).max() < 1e-9  # rows: the same formula


def test_the_margin_rule_is_off_unless_asked():
    env = Envelope(math.radians(45.0), G * (1 - 2.0), G * (1 - 0.24))
    assert env.excess(np.array([1.0, 2.0, -3.0])) is None
    assert not env.excess(np.array([[1.0, 2.0, -3.0]])).any()
