"""The vehicle's physics and its autopilot's position/attitude controller.

This is the plant of Pan et al., Section 2.1 (Eq. 1-5), in the MAVLink local frame:
NED, z down, gravity +z.  Two plants share one controller and one setpoint interface:

* ``PointMass`` -- the translational model the paper's design assumes (Eq. 16):
  p' = v + D_p dd,  v' = a_cmd + D_v dd.
* ``RigidBody`` -- Eq. 1-5 with the attitude loop: the position controller's
  acceleration demand becomes a thrust vector (Eq. 2-3), the attitude loop
  (Eq. 5, second half) turns the body towards it, and the achieved acceleration
  lags the demand by the attitude dynamics.

The position controller is Eq. 5 written with positive gains, the form PX4 and
ArduPilot use:  a_cmd = -kp (p - p_sp) - kv (v - v_sp) + a_sp.  The paper writes the
same law as Kp e_p + Kv e_v + p''_d with Kp = -diag(kp), e_p = p - p_d.

The attitude law of Eq. 5 as printed (theta = K_xi e_xi + K_w xi', K_xi > 0,
e_xi = xi - xi_d) is unstable; the stabilising law is tau = -K_xi e_xi - K_w xi'.

Everything here is plain Python floats: the plant is stepped at >= 500 Hz in
lockstep simulations and in the mock vehicle, and a 3-vector in numpy costs more
in call overhead than the arithmetic it holds.

This module never imports mavguard: it is the other side of the wire.
"""

from __future__ import annotations

import dataclasses
import math
import random
import sys
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Mapping, Optional, Sequence

from .controller import Airframe, Command, FlightController, controller_class

GRAVITY = 9.80665

Vec3 = tuple[float, float, float]


def _vec3(value, name: str) -> Optional[Vec3]:
    if value is None:
        return None
    try:
        x, y, z = (float(c) for c in value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be three numbers, got {value!r}") from None
    if not all(math.isfinite(c) for c in (x, y, z)):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return (x, y, z)


@dataclass(frozen=True)
class Setpoint:
    """What the position controller tracks: each field present or absent.

    ``None`` means the field is absent (its bit set in a MAVLink type_mask).
    Semantics follow PX4's offboard position controller:
      * position present: the position loop runs; an absent velocity is a zero
        velocity feed-forward, an absent acceleration a zero feed-forward;
      * position absent, velocity present: velocity control;
      * only acceleration present: acceleration control (a_cmd = a_sp);
      * nothing present: hold (zero velocity, zero acceleration).
    """

    position: Optional[Vec3] = None
    velocity: Optional[Vec3] = None
    acceleration: Optional[Vec3] = None
    yaw: Optional[float] = None
    yaw_rate: Optional[float] = None  # [rad/s] feed-forward; only the px4 controller uses it

    def __post_init__(self):
        object.__setattr__(self, "position", _vec3(self.position, "position"))
        object.__setattr__(self, "velocity", _vec3(self.velocity, "velocity"))
        object.__setattr__(self, "acceleration", _vec3(self.acceleration, "acceleration"))
        if self.yaw is not None:
            yaw = float(self.yaw)
            if not math.isfinite(yaw):
                raise ValueError(f"yaw must be finite, got {self.yaw!r}")
            object.__setattr__(self, "yaw", yaw)
        if self.yaw_rate is not None:
            rate = float(self.yaw_rate)
            if not math.isfinite(rate):
                raise ValueError(f"yaw_rate must be finite, got {self.yaw_rate!r}")
            object.__setattr__(self, "yaw_rate", rate)


HOLD = Setpoint()


@dataclass
class Params:
    """Table 4 of the paper, NED frame, gains as positive numbers."""

    mass: float = 1.121
    inertia: Vec3 = (0.01, 0.0082, 0.0148)
    kp: Vec3 = (6.0, 6.0, 6.0)  # paper: Kp = -diag(6, 6, 6)
    kv: Vec3 = (8.0, 8.0, 15.0)  # paper: Kv = -diag(8, 8, 15)
    k_att: Vec3 = (2.25, 1.85, 0.59)  # K_xi  [N m / rad]
    k_rate: Vec3 = (0.2, 0.16, 0.12)  # K_omega [N m s / rad]
    # AUD input matrix D (6x3) as its two diagonal blocks: D = [diag(d_p); diag(d_v)].
    # The paper's D = [0.2, 0.2, 0.1, 0.1, 0.2, 0.1]^T is read as
    # [diag(0.2, 0.2, 0.1); diag(0.1, 0.2, 0.1)] in its z-up (ENU) frame; rotated to
    # NED (x and y swap, z flips sign on both sides of D) it is:
    d_p: Vec3 = (0.2, 0.2, 0.1)
    d_v: Vec3 = (0.2, 0.1, 0.1)
    # Limits a real autopilot applies.  The paper has none; without a tilt limit a
    # large attack drives the rigid body through 90 degrees of tilt, where Euler angles
    # are singular, so the rigid body keeps PX4's default (MPC_TILTMAX_AIR = 45 deg).
    # The point mass ignores it.  None: unlimited.
    max_tilt: Optional[float] = math.radians(45.0)  # [rad]
    max_accel: Optional[float] = None  # horizontal acceleration demand [m/s^2]

    def __post_init__(self):
        for name in ("inertia", "kp", "kv", "k_att", "k_rate", "d_p", "d_v"):
            setattr(self, name, _vec3(getattr(self, name), name))
        if not self.mass > 0:
            raise ValueError(f"mass must be positive, got {self.mass!r}")
        for name in ("inertia", "kp", "kv", "k_att", "k_rate"):
            if min(getattr(self, name)) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)!r}")


@dataclass
class State:
    """The true state of the vehicle (NED, SI units, Euler angles ZYX)."""

    position: Vec3
    velocity: Vec3
    attitude: Vec3  # roll, pitch, yaw [rad]
    rates: Vec3  # body rates p, q, r [rad/s]
    acceleration: Vec3  # achieved kinematic acceleration [m/s^2]
    attitude_target: Vec3  # xi_d of Eq. 3 [rad]
    thrust: float  # f of Eq. 2 [N]
    accel_command: Vec3  # a_cmd of Eq. 5 [m/s^2]


def position_control(sp: Setpoint, p: Sequence[float], v: Sequence[float], params: Params) -> Vec3:
    """Eq. 5, translational part: the acceleration demand for setpoint ``sp``."""
    kp, kv = params.kp, params.kv
    acc = sp.acceleration or (0.0, 0.0, 0.0)
    if sp.position is not None:
        ps = sp.position
        vs = sp.velocity or (0.0, 0.0, 0.0)
        a = [
            -kp[i] * (p[i] - ps[i]) - kv[i] * (v[i] - vs[i]) + acc[i]
            for i in range(3)
        ]
    elif sp.velocity is not None:
        vs = sp.velocity
        a = [-kv[i] * (v[i] - vs[i]) + acc[i] for i in range(3)]
    elif sp.acceleration is not None:
        a = list(acc)
    else:
        a = [-kv[i] * v[i] for i in range(3)]
    lim = params.max_accel
    if lim is not None:
        h = math.hypot(a[0], a[1])
        if h > lim:
            a[0] *= lim / h
            a[1] *= lim / h
    return (a[0], a[1], a[2])


def attitude_target(a_cmd: Sequence[float], yaw: float, params: Params) -> tuple[float, float, float]:
    """Eq. 3 in NED: desired roll and pitch for acceleration ``a_cmd`` and the thrust.

    The thrust vector the body must point along is F~ = m (g e3 - a_cmd) (NED: up is
    -z, so this is -F_des of the paper's z-up Eq. 2).  With psi the yaw,
    theta_d = atan((F~x cos psi + F~y sin psi) / F~z),
    phi_d   = atan(cos theta_d (F~x sin psi - F~y cos psi) / F~z).
    Returns (phi_d, theta_d, |F~|).
    """
    m = params.mass
    fx = -m * a_cmd[0]
    fy = -m * a_cmd[1]
    fz = m * (GRAVITY - a_cmd[2])
    if fz < 0.05 * m * GRAVITY:  # never ask for inverted flight
        fz = 0.05 * m * GRAVITY
    cy, sy = math.cos(yaw), math.sin(yaw)
    theta = math.atan((fx * cy + fy * sy) / fz)
    phi = math.atan(math.cos(theta) * (fx * sy - fy * cy) / fz)
    tilt = params.max_tilt
    if tilt is not None:
        # Scale the horizontal demand down until the tilt fits, keeping its direction.
        c = math.cos(phi) * math.cos(theta)
        if c < math.cos(tilt):
            h = math.hypot(fx, fy)
            k = fz * math.tan(tilt) / h
            fx, fy = fx * k, fy * k
            theta = math.atan((fx * cy + fy * sy) / fz)
            phi = math.atan(math.cos(theta) * (fx * sy - fy * cy) / fz)
    return phi, theta, math.sqrt(fx * fx + fy * fy + fz * fz)


# --------------------------------------------------------------------------------------
# The paper's controller
# --------------------------------------------------------------------------------------

class PaperController(FlightController):
    """Pan et al.'s controller: Eq. 5 (position), Eq. 3 (attitude target), attitude law.

      a_cmd = -kp (p - p_sp) - kv (v - v_sp) + a_sp              (Eq. 5, positive gains)
      xi_d  = Eq. 3 of a_cmd and the yaw setpoint                 (attitude_target)
      f     = F~ . (R e3),  F~ = m (g e3 - a_cmd)                 (thrust along the body axis)
      tau   = -K_xi (xi - xi_d) - K_w xi'                         (Eq. 5, sign corrected)

    Its gains are the paper's Table 4 in ``model`` (a ``Params``, read live, so
    a face that changes ``model.kp`` changes the controller at once); it has no firmware
    parameters of its own (``PARAMS`` is empty: the faces serve MPC_*/PSC_* derived from
    kp/kv for it).  It is stateless; without a yaw setpoint it holds the initial yaw.
    """

    name = "paper"
    PARAMS: dict[str, tuple[float, int, str]] = {}

    def __init__(self, params: Optional[Mapping[str, float]] = None, *, airframe: Optional[Airframe] = None,
                 yaw: float = 0.0, model: Optional[Params] = None):
        self.model = model if model is not None else Params()
        if airframe is None:
            airframe = Airframe(self.model.mass, tuple(self.model.inertia), name="paper Table 4")
        super().__init__(params, airframe=airframe, yaw=yaw)

    def reset(self, state: State) -> None:
        pass  # stateless; the yaw hold stays the initial yaw, as it always has

    def update(self, dt: float, sp: Setpoint, st: State) -> Command:
        prm = self.model
        p, v, xi, w = st.position, st.velocity, st.attitude, st.rates
        # Position loop (Eq. 5) and desired attitude (Eq. 3).
        a_cmd = position_control(sp, p, v, prm)
        yaw_d = sp.yaw if sp.yaw is not None else self.yaw0
        phi_d, theta_d, _ = attitude_target(a_cmd, yaw_d, prm)
        # Thrust along the current body axis: f = F~ . R e3.
        m = prm.mass
        ph, th, ps = xi
        b3 = (math.cos(ps) * math.sin(th) * math.cos(ph) + math.sin(ps) * math.sin(ph),
              math.sin(ps) * math.sin(th) * math.cos(ph) - math.cos(ps) * math.sin(ph),
              math.cos(th) * math.cos(ph))
        f = m * (-a_cmd[0] * b3[0] - a_cmd[1] * b3[1] + (GRAVITY - a_cmd[2]) * b3[2])
        f = max(0.0, f)
        # Attitude loop (Eq. 5, sign corrected) on Euler angles and Euler rates.
        sph, cph = math.sin(ph), math.cos(ph)
        cth = math.cos(th)
        rates = (w[0] + (w[1] * sph + w[2] * cph) * math.tan(th),
                 w[1] * cph - w[2] * sph,
                 (w[1] * sph + w[2] * cph) / cth)
        err = (ph - phi_d, th - theta_d, _wrap(ps - yaw_d))
        ka, kr = prm.k_att, prm.k_rate
        tau = tuple(-ka[i] * err[i] - kr[i] * rates[i] for i in range(3))
        vs = None
        if sp.position is not None:
            vs = sp.velocity or (0.0, 0.0, 0.0)
        elif sp.velocity is not None:
            vs = sp.velocity
        elif sp.acceleration is None:
            vs = (0.0, 0.0, 0.0)
        return Command(f, tau, a_cmd, (phi_d, theta_d, yaw_d), vs)



class Plant(ABC):
    """Common interface: a setpoint in, ``step(dt)`` to advance, ``state`` out."""

    def __init__(self, params: Optional[Params] = None, position: Sequence[float] = (0.0, 0.0, 0.0),
                 velocity: Sequence[float] = (0.0, 0.0, 0.0), yaw: float = 0.0):
        self.params = params or Params()
        self.t = 0.0
        self.setpoint: Setpoint = HOLD
        self.disturbance: Vec3 = (0.0, 0.0, 0.0)  # dd of Eq. 16, enters through D
        self._p = list(_vec3(position, "position"))
        self._v = list(_vec3(velocity, "velocity"))
        self._yaw0 = float(yaw)
        self._a_cmd: Vec3 = (0.0, 0.0, 0.0)

    def set_setpoint(self, sp: Setpoint) -> None:
        self.setpoint = sp

    def set_disturbance(self, dd: Sequence[float]) -> None:
        self.disturbance = _vec3(dd, "disturbance")

    def reset(self, position: Sequence[float], velocity: Sequence[float] = (0.0, 0.0, 0.0),
              yaw: Optional[float] = None) -> None:
        """Put the body at ``position`` with ``velocity``, level, with no body rates.

        For ground contact in the mock vehicle (touchdown, lift-off) and for placing a
        simulation; the setpoint, the disturbance and the clock ``t`` are left alone.
        ``yaw`` defaults to the initial yaw.
        """
        self._p[:] = _vec3(position, "position")
        self._v[:] = _vec3(velocity, "velocity")
        self._a_cmd = (0.0, 0.0, 0.0)
        self._reset_attitude(self._yaw0 if yaw is None else float(yaw))

    def _reset_attitude(self, yaw: float) -> None:
        pass

    def advance(self, duration: float, dt: float) -> None:
        """Advance by ``duration`` seconds in steps of at most ``dt``."""
        n = max(1, int(math.ceil(duration / dt - 1e-9)))
        h = duration / n
        for _ in range(n):
            self.step(h)

    @abstractmethod
    def step(self, dt: float) -> None:
        """Advance by ``dt`` seconds."""

    @property
    @abstractmethod
    def state(self) -> State:
        """The state now."""


class PointMass(Plant):
    """x' = A x + B a_cmd + D dd (Eq. 16 with the autopilot's Eq. 5 closing the loop)."""

    kind = "point-mass"

    def step(self, dt: float) -> None:
        prm = self.params
        sp = self.setpoint
        dd = self.disturbance
        dp = [prm.d_p[i] * dd[i] for i in range(3)]
        dv = [prm.d_v[i] * dd[i] for i in range(3)]
        p, v = self._p, self._v
        # The controller is sampled once per plant step (zero-order hold), as an
        # autopilot's position loop is.  Within the step the model is linear:
        # p'' = a + dv, p' = v + dp, integrated exactly.
        a = position_control(sp, p, v, prm)
        self._a_cmd = a
        for i in range(3):
            acc = a[i] + dv[i]
            p[i] += (v[i] + dp[i]) * dt + 0.5 * acc * dt * dt
            v[i] += acc * dt
        self.t += dt

    def demand_at_rest(self, sp: Setpoint, position: Sequence[float], dt: float = 0.002) -> Vec3:
        """Eq. 5's acceleration demand at rest at ``position`` (lift-off, see RigidBody)."""
        return position_control(sp, tuple(position), (0.0, 0.0, 0.0), self.params)

    @property
    def state(self) -> State:
        a = self._a_cmd
        dv = [self.params.d_v[i] * self.disturbance[i] for i in range(3)]
        acc = (a[0] + dv[0], a[1] + dv[1], a[2] + dv[2])
        phi, theta, thrust = attitude_target(a, self._yaw0, self.params)
        return State(tuple(self._p), tuple(self._v), (phi, theta, self._yaw0), (0.0, 0.0, 0.0),
                     acc, (phi, theta, self._yaw0), thrust, a)


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


class RigidBody(Plant):
    """Eq. 1-2 and Euler's equation, flown by a ``controller.FlightController``.

    State: p, v (NED), Euler angles xi = (phi, theta, psi) (ZYX), body rates w.
      m v' = -f R(xi) e3 + m g e3 + m D_v dd      (Eq. 1-2, NED)
      p'   = v + D_p dd
      I w' = tau - w x (I w)                      (Euler's equation; the paper's M xi'' + N xi' = tau)
      xi'  = T(xi) w                              (Euler-angle kinematics)
    The controller gives the thrust f [N] and the torques tau [N m].  By default it is
    ``controller.PaperController`` (Eq. 5 and Eq. 3 with tau = -K_xi (xi - xi_d) - K_w xi',
    f = F~ . (R e3)); ``px4.Px4Controller`` is PX4's.  The controller is sampled once per
    step; the body is integrated with RK4 within it.

    ``controller``: a FlightController; its ``airframe`` then gives the body's mass and
    inertia (``params`` keeps the disturbance input D).  Without one, the paper's
    controller on ``params`` (read live: changing ``params.kp`` changes the gains).
    """

    kind = "rigid-body"

    def __init__(self, params: Optional[Params] = None, position: Sequence[float] = (0.0, 0.0, 0.0),
                 velocity: Sequence[float] = (0.0, 0.0, 0.0), yaw: float = 0.0,
                 controller: Optional[FlightController] = None):
        if controller is not None:
            af = controller.airframe
            base = params or Params()
            if base.mass != af.mass or tuple(base.inertia) != tuple(af.inertia):
                params = dataclasses.replace(base, mass=af.mass, inertia=tuple(af.inertia))
        super().__init__(params, position, velocity, yaw)
        if controller is None:
            controller = PaperController(airframe=None, yaw=self._yaw0, model=self.params)
        self.controller = controller
        self._xi = [0.0, 0.0, self._yaw0]
        self._w = [0.0, 0.0, 0.0]
        self._xi_d: Vec3 = (0.0, 0.0, self._yaw0)
        self._f = self.params.mass * GRAVITY
        self._acc: Vec3 = (0.0, 0.0, 0.0)
        self._cmd: Optional[Command] = None
        controller.reset(self.state)

    def _reset_attitude(self, yaw: float) -> None:
        self._xi[:] = [0.0, 0.0, _wrap(yaw)]
        self._w[:] = [0.0, 0.0, 0.0]
        self._xi_d = (0.0, 0.0, _wrap(yaw))
        self._f = self.params.mass * GRAVITY
        self._acc = (0.0, 0.0, 0.0)
        self._cmd = None
        self.controller.reset(self.state)

    @property
    def command(self) -> Optional[Command]:
        """The controller's last output (None before the first step and after a reset)."""
        return self._cmd

    def demand_at_rest(self, sp: Setpoint, position: Sequence[float], dt: float = 0.002) -> Vec3:
        """The acceleration the controller asks for at rest, level, at ``position``.

        For lift-off: the vehicle on the ground asks this each step and leaves the
        ground once the demand points up.  The controller is reset afterwards (PX4 and
        ArduCopter hold their integrators while landed).
        """
        yaw = self._xi[2]
        st = State(tuple(position), (0.0, 0.0, 0.0), (0.0, 0.0, yaw), (0.0, 0.0, 0.0),
                   (0.0, 0.0, 0.0), (0.0, 0.0, yaw), 0.0, (0.0, 0.0, 0.0))
        a = self.controller.update(dt, sp, st).accel_demand
        self.controller.reset(st)
        return a

    def _deriv(self, s, tau, f, dp, dv):
        prm = self.params
        m = prm.mass
        ix, iy, iz = prm.inertia
        px, py, pz, vx, vy, vz, ph, th, ps, wp, wq, wr = s
        cph, sph = math.cos(ph), math.sin(ph)
        cth, sth = math.cos(th), math.sin(th)
        cps, sps = math.cos(ps), math.sin(ps)
        # R e3 (third column of R_z(psi) R_y(theta) R_x(phi)); Eq. 2 with its second
        # row corrected to sin(psi) sin(theta) cos(phi) - cos(psi) sin(phi).
        b3x = cps * sth * cph + sps * sph
        b3y = sps * sth * cph - cps * sph
        b3z = cth * cph
        fm = f / m
        ax = -fm * b3x + dv[0]
        ay = -fm * b3y + dv[1]
        az = -fm * b3z + GRAVITY + dv[2]
        # Euler-angle kinematics (ZYX).
        tth = sth / cth
        dph = wp + (wq * sph + wr * cph) * tth
        dth = wq * cph - wr * sph
        dps = (wq * sph + wr * cph) / cth
        # Euler's equation in the body frame.
        dwp = (tau[0] - (iz - iy) * wq * wr) / ix
        dwq = (tau[1] - (ix - iz) * wr * wp) / iy
        dwr = (tau[2] - (iy - ix) * wp * wq) / iz
        return (vx + dp[0], vy + dp[1], vz + dp[2], ax, ay, az, dph, dth, dps, dwp, dwq, dwr)

    def step(self, dt: float) -> None:
        prm = self.params
        dd = self.disturbance
        dp = (prm.d_p[0] * dd[0], prm.d_p[1] * dd[1], prm.d_p[2] * dd[2])
        dv = (prm.d_v[0] * dd[0], prm.d_v[1] * dd[1], prm.d_v[2] * dd[2])
        p, v, xi, w = self._p, self._v, self._xi, self._w
        st = State(tuple(p), tuple(v), tuple(xi), tuple(w), self._acc, self._xi_d, self._f, self._a_cmd)
        cmd = self.controller.update(dt, self.setpoint, st)
        self._cmd = cmd
        self._a_cmd = cmd.accel_demand
        self._xi_d = cmd.attitude_target
        f = cmd.thrust
        self._f = f
        tau = cmd.torque
        # RK4 over the step with the controller held.
        s0 = (*p, *v, *xi, *w)
        k1 = self._deriv(s0, tau, f, dp, dv)
        s1 = tuple(s0[i] + 0.5 * dt * k1[i] for i in range(12))
        k2 = self._deriv(s1, tau, f, dp, dv)
        s2 = tuple(s0[i] + 0.5 * dt * k2[i] for i in range(12))
        k3 = self._deriv(s2, tau, f, dp, dv)
        s3 = tuple(s0[i] + dt * k3[i] for i in range(12))
        k4 = self._deriv(s3, tau, f, dp, dv)
        s = [s0[i] + dt / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]) for i in range(12)]
        self._p[:] = s[0:3]
        self._v[:] = s[3:6]
        self._xi[:] = s[6:9]
        self._xi[2] = _wrap(self._xi[2])
        self._w[:] = s[9:12]
        k = self._deriv(tuple(s), tau, f, dp, dv)
        self._acc = (k[3], k[4], k[5])
        self.t += dt

    @property
    def state(self) -> State:
        return State(tuple(self._p), tuple(self._v), tuple(self._xi), tuple(self._w), self._acc,
                     self._xi_d, self._f, self._a_cmd)


PLANTS = {"point-mass": PointMass, "rigid-body": RigidBody}

# Vehicle names: the plant and the flight controller flying it.  "paper" is the
# rigid body with the paper's controller (the same as "rigid-body"); "px4" and
# "arducopter" the rigid body with the stock autopilot's controller on that
# controller's own airframe (its module's ``AIRFRAME``).
VEHICLES = {"paper": "paper", "rigid-body": "paper", "point-mass": None, "px4": "px4",
            "arducopter": "arducopter"}


def make_plant(kind: str, params: Optional[Params] = None, *, controller_params=None, **kwargs) -> Plant:
    """A plant by name: "point-mass", "rigid-body" / "paper", "px4", "arducopter".

    ``params`` (the paper's Table 4) gives the disturbance input D for all of them and
    the airframe and gains for the paper's two; ``controller_params`` overrides the
    stock controller's firmware defaults by name (px4, arducopter).
    """
    if kind not in VEHICLES:
        raise ValueError(f"unknown plant {kind!r}; choose one of {', '.join(VEHICLES)}")
    ctl = VEHICLES[kind]
    if ctl is None:
        if controller_params:
            raise ValueError("the point mass has no flight controller parameters")
        return PointMass(params, **kwargs)
    if ctl == "paper":
        if controller_params:
            raise ValueError("the paper's controller has no firmware parameters")
        return RigidBody(params, **kwargs)
    cls = controller_class(ctl)
    module = sys.modules[cls.__module__]
    controller = cls(controller_params, airframe=module.AIRFRAME, yaw=float(kwargs.get("yaw", 0.0)))
    return RigidBody(params, controller=controller, **kwargs)


@dataclass
class Noise:
    """White Gaussian noise on the reported states (the controller uses the truth)."""

    sigma_p: float = 0.0
    sigma_v: float = 0.0
    sigma_att: float = 0.0
    sigma_rate: float = 0.0
    seed: int = 0
    _rng: random.Random = field(init=False, repr=False)

    def __post_init__(self):
        for name in ("sigma_p", "sigma_v", "sigma_att", "sigma_rate"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0")
        self._rng = random.Random(self.seed)

    def apply(self, state: State) -> State:
        g = self._rng.gauss
        sp, sv, sa, sr = self.sigma_p, self.sigma_v, self.sigma_att, self.sigma_rate
        if sp == sv == sa == sr == 0.0:
            return state
        p = tuple(c + g(0.0, sp) for c in state.position) if sp else state.position
        v = tuple(c + g(0.0, sv) for c in state.velocity) if sv else state.velocity
        att = tuple(c + g(0.0, sa) for c in state.attitude) if sa else state.attitude
        rates = tuple(c + g(0.0, sr) for c in state.rates) if sr else state.rates
        return State(p, v, att, rates, state.acceleration, state.attitude_target,
                     state.thrust, state.accel_command)
