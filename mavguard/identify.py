"""Identify the vehicle's response lag from a step response (``mavguard identify``).

The lag-aware estimator needs the second-order lag between the acceleration the
position controller commands and the one the vehicle achieves,
    a'' = wn^2 (u - a) - 2 zeta wn a',
per axis.  It is fitted here by least squares to a measured step response: a step
of commanded acceleration (an acceleration-only setpoint, or any record of
commanded and achieved acceleration), achieved acceleration sampled over time.

``step_response_sim`` records that response on the sitl_mock plant in-process, so
that the shipped configuration's lag comes from the same identification a user
runs on a real vehicle's log, not from the plant's parameters.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from sitl_mock.dynamics import Setpoint, make_plant


@dataclass
class LagFit:
    wn: float
    zeta: float
    delay: float
    rms: float  # fit residual relative to the step size

    def as_dict(self) -> dict:
        return {"wn": self.wn, "zeta": self.zeta, "delay": self.delay, "rms": self.rms}


def second_order_step(t: np.ndarray, wn: float, zeta: float, delay: float = 0.0) -> np.ndarray:
    """Unit step response of wn^2 / (s^2 + 2 zeta wn s + wn^2), delayed."""
    tt = np.maximum(np.asarray(t, dtype=float) - delay, 0.0)
    if zeta < 1.0:
        wd = wn * math.sqrt(1.0 - zeta * zeta)
        y = 1.0 - np.exp(-zeta * wn * tt) * (np.cos(wd * tt) + zeta / math.sqrt(1 - zeta * zeta) * np.sin(wd * tt))
    elif zeta == 1.0:
        y = 1.0 - np.exp(-wn * tt) * (1.0 + wn * tt)
    else:
        r = math.sqrt(zeta * zeta - 1.0)
        s1, s2 = -wn * (zeta - r), -wn * (zeta + r)
        y = 1.0 + (s2 * np.exp(s1 * tt) - s1 * np.exp(s2 * tt)) / (s1 - s2)
    return y


def fit_lag(t, achieved, step: float, fit_delay: bool = False) -> LagFit:
    """Fit (wn, zeta[, delay]) to ``achieved`` acceleration after a step of size ``step`` at t = 0."""
    t = np.asarray(t, dtype=float)
    y = np.asarray(achieved, dtype=float) / step

    def res(x):
        wn, zeta = x[0], x[1]
        d = x[2] if fit_delay else 0.0
        return second_order_step(t, wn, zeta, d) - y

    x0 = [10.0, 0.7] + ([0.01] if fit_delay else [])
    lo = [0.5, 0.05] + ([0.0] if fit_delay else [])
    hi = [200.0, 3.0] + ([0.5] if fit_delay else [])
    sol = least_squares(res, x0, bounds=(lo, hi))
    r = res(sol.x)
    return LagFit(float(sol.x[0]), float(sol.x[1]), float(sol.x[2]) if fit_delay else 0.0,
                  float(np.sqrt(np.mean(r * r))))


def step_response_sim(plant: str = "rigid-body", step: float = 0.5, duration: float = 1.5,
                      rate: float = 500.0) -> dict:
    """Commanded-acceleration steps on each axis of the sitl_mock plant, hovering."""
    out = {}
    n = int(round(duration * rate))
    for axis in range(3):
        pl = make_plant(plant, position=(0.0, 0.0, -10.0))
        acc = [0.0, 0.0, 0.0]
        acc[axis] = step
        pl.set_setpoint(Setpoint(acceleration=tuple(acc)))
        ts, ys = [], []
        for k in range(n):
            pl.step(1.0 / rate)
            ts.append((k + 1) / rate)
            ys.append(pl.state.acceleration[axis])
        out["xyz"[axis]] = (np.array(ts), np.array(ys))
    return out


def identify_sim(plant: str = "rigid-body", step: float = 0.5, lag_threshold: float = 0.02) -> dict:
    """Fit the lag on each axis; an axis whose response is a step to within
    ``lag_threshold`` (relative rms) is reported lag-free (wn = 0)."""
    data = step_response_sim(plant, step)
    res = {}
    for ax, (t, y) in data.items():
        instant = float(np.sqrt(np.mean((y / step - 1.0) ** 2)))
        if instant < lag_threshold:
            res[ax] = {"wn": 0.0, "zeta": 0.7, "rms": instant, "lag": False}
            continue
        f = fit_lag(t, y, step)
        res[ax] = {**f.as_dict(), "lag": True}
    return res
