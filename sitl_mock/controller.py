"""The flight controller the rigid body flies with: a pluggable interface.

``dynamics.RigidBody`` integrates the airframe (Eq. 1-2 of Pan et al. and Euler's
equation); what turns a setpoint into thrust and torques is a ``FlightController``:

* ``PaperController`` (here) -- the paper's Eq. 5 position law, Eq. 3 attitude target
  and the (sign-corrected) attitude law tau = -K_xi e_xi - K_w xi'.  The default, and
  the one the paper's scenarios reproduce on.
* ``px4.Px4Controller`` -- PX4 v1.14's multicopter position, attitude and rate control.
* ``arducopter.ArduCopterController`` -- ArduCopter's (a package of its own).

The controller is sampled once per plant step and held over it (zero-order hold), as
an autopilot's loops are; it sees the true state (no estimator).

The interface, for a controller author:

* ``PARAMS``: firmware name -> (firmware default, MAV_PARAM_TYPE, one-line doc with
  its source).  The vehicle's MAVLink face serves exactly these, with these types and
  defaults; ``set_param`` is what a PARAM_SET does (effective at the next step) and
  ``get_param`` returns what the controller applies.
* ``__init__(params, *, airframe, yaw)``: ``params`` overrides defaults by name;
  ``airframe`` (``Airframe``) is what the rigid body is made of and what normalised
  thrust/torque mean; ``yaw`` the initial heading.
* ``reset(state)``: ground contact, lift-off, a placed body: clear integrators and
  any shaping/filter state, and take the heading of ``state``.
* ``update(dt, sp, st) -> Command``: one control step.

This module never imports mavguard, nor pymavlink (it is on the lockstep simulation's
import path).
"""

from __future__ import annotations

import importlib
import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, Mapping, Optional


Vec3 = tuple[float, float, float]
GRAVITY = 9.80665  # the same constant as dynamics.GRAVITY (kept here to avoid an import cycle)

# MAV_PARAM_TYPE (MAVLink common.xml): the types a controller's parameters are served as.
MAV_PARAM_TYPE_INT8 = 2
MAV_PARAM_TYPE_INT16 = 4
MAV_PARAM_TYPE_INT32 = 6
MAV_PARAM_TYPE_REAL32 = 9
_INT_TYPES = (1, 2, 3, 4, 5, 6, 7, 8)  # UINT8 .. INT64


@dataclass(frozen=True)
class Airframe:
    """What the rigid body is made of, and what the controller's normalised outputs mean.

    ``max_thrust``: the collective thrust [N] at normalised thrust 1 (all motors full).
    ``max_torque``: the body torque [N m] per axis at normalised torque 1.
    A controller that works in SI units (the paper's) ignores the two.
    """

    mass: float  # [kg]
    inertia: Vec3  # principal moments Ixx, Iyy, Izz [kg m^2]
    max_thrust: float = math.inf  # [N]
    max_torque: Vec3 = (math.inf, math.inf, math.inf)  # [N m]
    name: str = ""

    def __post_init__(self):
        if not self.mass > 0:
            raise ValueError(f"airframe mass must be positive, got {self.mass!r}")
        if not (len(self.inertia) == 3 and min(self.inertia) > 0):
            raise ValueError(f"airframe inertia must be three positive numbers, got {self.inertia!r}")
        if not self.max_thrust > 0 or not min(self.max_torque) > 0:
            raise ValueError("airframe max_thrust and max_torque must be positive")


@dataclass(frozen=True)
class Command:
    """One control step's output.

    ``thrust`` [N] is the collective thrust along the body's -z axis and ``torque``
    [N m] the body torques: these drive the rigid body.  The rest is for telemetry and
    tests: ``accel_demand`` the acceleration the position loop asked for (NED, m/s^2,
    gravity not included: hover is 0), ``attitude_target`` (roll, pitch, yaw) [rad],
    ``velocity_setpoint`` the velocity setpoint the velocity loop tracked (None: no
    velocity loop ran, e.g. acceleration-only control), ``thrust_normalised`` and
    ``torque_normalised`` the firmware's normalised outputs (None where it has none).
    """

    thrust: float
    torque: Vec3
    accel_demand: Vec3
    attitude_target: Vec3
    velocity_setpoint: Optional[Vec3] = None
    thrust_normalised: Optional[float] = None
    torque_normalised: Optional[Vec3] = None


class FlightController(ABC):
    """Setpoint and true state in, thrust and torques out; see the module docstring."""

    name: str = ""
    PARAMS: dict[str, tuple[float, int, str]] = {}

    def __init__(self, params: Optional[Mapping[str, float]] = None, *, airframe: Airframe,
                 yaw: float = 0.0):
        self.airframe = airframe
        self.yaw0 = float(yaw)
        self._values: dict[str, float] = {n: float(d) for n, (d, _, _) in self.PARAMS.items()}
        for n in self.PARAMS:
            self._apply(n, self._values[n])
        for n, v in (params or {}).items():
            self.set_param(n, v)

    # parameters ---------------------------------------------------------------------------
    def set_param(self, name: str, value: float) -> None:
        """Set a firmware parameter; it takes effect at the next ``update``."""
        if name not in self.PARAMS:
            raise ValueError(f"unknown parameter {name!r} for the {self.name} controller")
        try:
            value = float(value)
        except (TypeError, ValueError):
            raise ValueError(f"{name} must be a number, got {value!r}") from None
        if not math.isfinite(value):
            raise ValueError(f"{name} must be finite, got {value!r}")
        if self.PARAMS[name][1] in _INT_TYPES:
            value = float(int(round(value)))
        self._values[name] = value
        self._apply(name, value)

    def get_param(self, name: str) -> float:
        """The value the controller applies."""
        try:
            return self._values[name]
        except KeyError:
            raise ValueError(f"unknown parameter {name!r} for the {self.name} controller") from None

    def param_values(self) -> dict[str, float]:
        return dict(self._values)

    def _apply(self, name: str, value: float) -> None:
        """Hook: recompute what depends on parameter ``name`` (called by ``set_param``)."""

    # control ------------------------------------------------------------------------------
    @abstractmethod
    def reset(self, state: Any) -> None:  # a dynamics.State
        """Ground contact or lift-off: clear integrators and shaping state; hold ``state``'s yaw."""

    @abstractmethod
    def update(self, dt: float, sp: Any, st: Any) -> Command:  # a dynamics.Setpoint, a dynamics.State
        """One control step of ``dt`` seconds towards ``sp`` from the true state ``st``."""


# --------------------------------------------------------------------------------------
# The registry
# --------------------------------------------------------------------------------------

# name -> (module, class).  A module is imported when its controller is first asked for,
# so a controller whose module is not there yet is a clear error, not an import failure.
CONTROLLERS: dict[str, tuple[str, str]] = {
    "paper": ("sitl_mock.dynamics", "PaperController"),
    "px4": ("sitl_mock.px4", "Px4Controller"),
    "arducopter": ("sitl_mock.arducopter", "ArduCopterController"),
}


def controller_class(name: str) -> type[FlightController]:
    """The FlightController class registered as ``name``; ValueError if unavailable."""
    try:
        module, cls = CONTROLLERS[name]
    except KeyError:
        raise ValueError(f"unknown flight controller {name!r}; choose one of {', '.join(CONTROLLERS)}") from None
    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if exc.name != module:
            raise
        raise ValueError(f"the {name} flight controller is not available (module {module} is not installed)") from None
    try:
        return getattr(mod, cls)
    except AttributeError:
        raise ValueError(f"the {name} flight controller is not available ({module} has no {cls})") from None


def available_controllers() -> list[str]:
    """The registered controllers whose module imports."""
    out = []
    for name in CONTROLLERS:
        try:
            controller_class(name)
        except ValueError:
            continue
        out.append(name)
    return out
