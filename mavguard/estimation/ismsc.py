"""Integral sliding mode security controller (Pan et al., Section 5, Eq. 37-39).

Error system (37), with e = x - x_d and the paper's A_bar = [[0, I], [Kp, Kv]]:
    e' = A_bar e + B (F_a + u_c) + D dd
Sliding variable (38), W = (B'B)^-1 B' = [0, I]:
    sigma = W e(t) - W e(t0) - W int_t0^t A_bar e dtau
Control (39), with a boundary layer phi against chattering:
    u_c = -rho (W B)^-1 sigma / max(|sigma|, phi) - F_hat,  rho >= |W D dd_max| + |W B e_f| + varrho

W e - W int A_bar e = e_v - int (Kp e_p + Kv e_v) = v - v_d - int (u_0 - a_d), so
    sigma = (v - v(t0)) - int_t0^t u_0 dtau
whenever the reference is consistent (a_d = v_d'), which is the form computed here:
it needs only the measured velocity and the guard's nominal acceleration u_0, and it
stays right when the ground station sends a position-only or position+velocity
setpoint (then the vehicle's own u_0 has no a_d and the paper's form would count
the missing feed-forward as an attack).  Its derivative is
    sigma' = F_a + u_c + W D dd,
so sigma is the integral of everything the nominal loop does not explain.

Inside the boundary layer (|sigma| < phi) the switching term is the linear
feedback -(rho/phi) sigma; outside it is the unit vector of Eq. 39.  A discrete
implementation at the telemetry rate needs rho/phi * dt well below 1 (and, on a
vehicle with an attitude lag, rho/phi below that lag's bandwidth).
"""

from __future__ import annotations

import numpy as np


class ISMSC:
    """``step(dt, v, a_nominal, F_hat)`` -> u_c; keeps ``sigma`` and ``u_c``."""

    def __init__(self, rho: float, phi: float, u_max: float = np.inf, switching: bool = True):
        if not rho >= 0 or not phi > 0:
            raise ValueError("ISMSC needs rho >= 0 and a boundary layer phi > 0")
        self.rho = float(rho)
        self.phi = float(phi)
        self.u_max = float(u_max)
        self.switching = bool(switching)
        self.sigma = np.zeros(3)
        self.u_c = np.zeros(3)
        self.active = False
        self._v0 = None
        self._integral = np.zeros(3)
        self._a_prev = None

    def engage(self, v, a_nominal) -> None:
        """Start the sliding surface at the current state: sigma(t0) = 0 (no reaching phase)."""
        self.active = True
        self._v0 = np.asarray(v, dtype=float).copy()
        self._integral = np.zeros(3)
        self._a_prev = np.asarray(a_nominal, dtype=float).copy()
        self.sigma = np.zeros(3)

    def disengage(self) -> None:
        self.active = False
        self.sigma = np.zeros(3)
        self.u_c = np.zeros(3)
        self._v0 = None

    def step(self, dt: float, v, a_nominal, F_hat) -> np.ndarray:
        F_hat = np.asarray(F_hat, dtype=float)
        if not self.active:
            self.u_c = np.zeros(3)
            return self.u_c
        v = np.asarray(v, dtype=float)
        a = np.asarray(a_nominal, dtype=float)
        # int u_0 dtau, trapezoid over the measured step
        self._integral += 0.5 * dt * (self._a_prev + a)
        self._a_prev = a
        # sigma = W e - W e(t0) - W int A_bar e   (38)
        self.sigma = (v - self._v0) - self._integral
        u = -F_hat
        if self.switching and self.rho > 0:
            # -rho (WB)^-1 sigma / max(|sigma|, phi)   (39), WB = I
            u = u - self.rho * self.sigma / max(float(np.linalg.norm(self.sigma)), self.phi)
        n = float(np.linalg.norm(u))
        if n > self.u_max:
            u = u * (self.u_max / n)
        self.u_c = u
        return u
