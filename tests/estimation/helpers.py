"""Shared test helpers for the estimation core: standard models and a batch plant."""

from __future__ import annotations

import numpy as np

from mavguard.config import GuardConfig
from mavguard.estimation.gains import load_gains
from mavguard.paths import shipped

GAINS = load_gains(shipped("gains/default.json"))
POINT_MASS = GuardConfig.load(str(shipped("guard-point-mass.toml")))
RIGID_BODY = GuardConfig.load(str(shipped("guard.toml")))


def circle(t):
    """The paper's p_d(t) in NED (x north, y east, z down): (p, v, a)."""
    w = np.pi / 5.0
    p = np.array([0.75 * np.cos(w * t), 0.75 * np.sin(w * t), -1.0])
    v = np.array([-0.75 * w * np.sin(w * t), 0.75 * w * np.cos(w * t), 0.0])
    a = np.array([-0.75 * w * w * np.cos(w * t), -0.75 * w * w * np.sin(w * t), 0.0])
    return p, v, a


class BatchPointMass:
    """N independent translational models x' = A x + B u + D dd, integrated exactly per step
    with u and dd held (the controller is sampled once per step)."""

    def __init__(self, x0: np.ndarray, D: np.ndarray):
        self.x = np.array(x0, dtype=float)
        self.D = D

    def step(self, dt: float, u: np.ndarray, dd: np.ndarray) -> None:
        f = dd @ self.D.T  # (N, 6)
        p, v = self.x[:, :3], self.x[:, 3:]
        acc = u + f[:, 3:]
        self.x = np.hstack([p + (v + f[:, :3]) * dt + 0.5 * acc * dt * dt, v + acc * dt])
