"""The sliding-mode observer of the paper's ref. [16], as far as the paper describes it.

The paper says of [16] (Su et al.) only that it is "a sliding mode observer for attack
detection and reconstruction without security control", inspired by fault estimation,
that it needs the attack's upper bound in advance and a strictly-positive-real
condition, and it compares its Upsilon_p in Tables 6 and 7.  The construction that has
exactly those two requirements is the fault-reconstruction SMO of Edwards, Spurgeon and
Patton ("Sliding mode observers for fault detection and isolation", Automatica 36,
2000), after Walcott and Zak: for x' = A x + B (u + f), y = C x,

    x_hat' = A x_hat + B u + L (y - C x_hat) + B nu,   nu = rho F e_y / |F e_y|
    P (A - L C) + (A - L C)' P < 0,   P B = C' F'        (the SPR / matching condition)

with rho >= |f| (the bound known in advance), and the attack reconstructed from the
equivalent output injection nu_eq (nu low-pass filtered).  The choices the paper leaves
open, made here:

* the model is the paper's Eq. 16 per axis (x = [p; v], B = [0; 1], C = I: the guard
  measures both), u Eq. 5 for the setpoint the vehicle was sent (``common.command``),
  no response lag (the paper's model has none);
* L = A + lam I, so A - L C = -lam I, P = I / (2 lam) and F = B' P: s = e_v / (2 lam)
  per axis, nu = rho s / (|s| + delta) on the 3-vector (the unit-vector form with a
  boundary layer delta so that it does not chatter at the sample rate);
* lam = 5 s^-1; rho = the guard's own u_max (the largest attack it is configured to
  cancel, 150 m/s^2 shipped); delta such that the linear gain inside the layer,
  rho / (2 lam delta), is 50 s^-1;
* continuous time integrated by Euler sub-steps of at most 2 ms, y interpolated
  linearly between samples; nu_eq the first-order low-pass of nu, tau = 0.05 s (the
  detector's filter constant);
* detection: |nu_eq| above a threshold h from the tuning (``baselines/__init__.py``).
"""

from __future__ import annotations

import math

import numpy as np

from .common import command

__all__ = ["smo_statistic", "LAMBDA", "GAIN", "TAU", "SUBSTEP"]

LAMBDA = 5.0  # s^-1: the observer's error decay
GAIN = 50.0  # s^-1: rho / (2 lam delta), the linear gain inside the boundary layer
TAU = 0.05  # s: the equivalent output injection's low-pass
SUBSTEP = 0.002  # s


def smo_statistic(rec, rho: float) -> np.ndarray:
    """|nu_eq| per sample (NaN at each (re)start)."""
    u = command(rec)
    lam = LAMBDA
    delta = rho / (2.0 * lam * GAIN)
    n = len(rec)
    out = np.full(n, np.nan)
    P, V = rec.p.tolist(), rec.v.tolist()
    xp = xv = f = None
    for k in range(n):
        if rec.start[k]:
            xp, xv, f = list(P[k]), list(V[k]), [0.0, 0.0, 0.0]
            continue
        dt = rec.t[k] - rec.t[k - 1]
        m = max(1, int(math.ceil(dt / SUBSTEP - 1e-9)))
        h = dt / m
        a = h / TAU
        p0, v0, p1, v1, uk = P[k - 1], V[k - 1], P[k], V[k], u[k - 1]
        for j in range(1, m + 1):
            w = (j - 1) / m  # y at the sub-step's start, interpolated
            yp = [p0[i] + w * (p1[i] - p0[i]) for i in range(3)]
            yv = [v0[i] + w * (v1[i] - v0[i]) for i in range(3)]
            s = [(yv[i] - xv[i]) / (2.0 * lam) for i in range(3)]
            ns = math.sqrt(s[0] * s[0] + s[1] * s[1] + s[2] * s[2])
            nu = [rho * c / (ns + delta) for c in s]
            for i in range(3):
                xp[i] += h * (yv[i] + lam * (yp[i] - xp[i]))
                xv[i] += h * (uk[i] + lam * (yv[i] - xv[i]) + nu[i])
                f[i] += a * (nu[i] - f[i])
        out[k] = math.sqrt(f[0] * f[0] + f[1] * f[1] + f[2] * f[2])
    return out
