"""The airframe the stock ArduCopter controller flies: ArduPilot SITL's default quad X
(libraries/SITL/SIM_Frame.h) and what normalised thrust and torque mean on it
(AP_MotorsMatrix; docs/mock_arducopter.md, section 5).

This module never imports mavguard nor pymavlink.
"""

from __future__ import annotations

import math
from typing import Optional

from ..controller import GRAVITY, Airframe
from .control import Vec3


# ---------------------------------------------------------------------------------------------
# The airframe: what normalised thrust and torque mean.
# ---------------------------------------------------------------------------------------------
SITL_QUAD_MASS = 3.0  # kg, libraries/SITL/SIM_Frame.h default_model.mass (ArduPilot SITL's "quad")
SITL_QUAD_DIAGONAL = 0.35  # m, SIM_Frame.h default_model.diagonal_size (motor to motor)
PROP_MOMENT_CONSTANT = 0.06  # m, reaction torque / thrust: the Gazebo iris motor model's momentConstant
MOT_THST_HOVER_DEFAULT = 0.35  # AP_MotorsMulticopter.cpp, AP_MOTORS_THST_HOVER_DEFAULT


def arducopter_airframe(mass: float = SITL_QUAD_MASS, inertia: Optional[Vec3] = None, *,
                        diagonal: float = SITL_QUAD_DIAGONAL, hover_throttle: float = MOT_THST_HOVER_DEFAULT,
                        moment_constant: float = PROP_MOMENT_CONSTANT) -> Airframe:
    """A quad X whose motors hover it at ``hover_throttle`` (MOT_THST_HOVER's default).

    Thrust: ArduPilot's motor output is thrust-linearised (MOT_THST_EXPO), so normalised
    throttle is proportional to thrust; ``max_thrust`` = m g / hover_throttle, i.e. each of
    the four motors gives m g / (4 hover_throttle) at full output.
    Torque: AP_MotorsMatrix normalises a quad X's roll/pitch/yaw factors to +-0.5
    (``normalise_rpy_factors``), so roll = 1 drives the four motors at +-0.5 of full thrust
    T_m on arms at L/sqrt(2) (L = diagonal/2) from the axis:
    tau_roll = 4 * 0.5 * T_m * L / sqrt(2) = sqrt(2) T_m L (pitch the same); yaw = 1 gives
    reaction torques 4 * 0.5 * T_m * k_q = 2 k_q T_m, k_q = ``moment_constant``.
    ``inertia`` defaults to the four motors as point masses carrying half the mass on the
    arms (Izz = 0.5 m L^2, Ixx = Iyy = Izz / 2) plus a 0.1 m solid sphere of the other half.
    """
    t_motor = mass * GRAVITY / (4.0 * hover_throttle)
    arm = 0.5 * diagonal
    if inertia is None:
        core = 0.4 * (0.5 * mass) * 0.1 ** 2
        izz = 0.5 * mass * arm ** 2 + core
        inertia = (0.5 * 0.5 * mass * arm ** 2 + core, 0.5 * 0.5 * mass * arm ** 2 + core, izz)
    tau_rp = math.sqrt(2.0) * t_motor * arm
    tau_y = 2.0 * moment_constant * t_motor
    return Airframe(mass=float(mass), inertia=tuple(float(c) for c in inertia), max_thrust=4.0 * t_motor,
                    max_torque=(tau_rp, tau_rp, tau_y), name="ArduPilot SITL quad X (SIM_Frame default_model)")
