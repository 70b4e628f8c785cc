"""Engagement of the compensation and the integral sliding mode controller (Pan et al., Eq. 37-39).

Error system (37), e = x - x_d, A_bar = [[0, I], [Kp, Kv]]:
    e' = A_bar e + B (F_a + u_c) + D dd
Sliding variable (38), W = (B'B)^-1 B' = [0, I]:
    sigma = W e(t) - W e(t0) - W int_t0^t A_bar e
W e - W int A_bar e = e_v - int (Kp e_p + Kv e_v) = v - v_d - int (u_0 - a_d), so
    sigma = (v - v(t0)) - int_t0^t u_0
whenever the reference is consistent (a_d = v_d'); this form needs only the
measured velocity and the guard's u_0, and stays right for position-only or
position+velocity setpoints (the paper's form would count the missing
feed-forward as an attack).  sigma' = F_a + u_c + W D dd.
Control (39) with a boundary layer phi against chattering:
    u_c = -rho (W B)^-1 sigma / max(|sigma|, phi) - F_hat
Inside the layer the switching term is the linear feedback -(rho/phi) sigma
(config.sliding_bandwidth chooses rho/phi).  ``estimate`` drops the switching
term (u_c = -F_hat); |u_c| is limited to u_max.

Compensation engages on the first sample of attack evidence, before the flag's
persistence confirms it: F_hat is ~0 without an attack, so an early start costs
nothing, and every sample of delay lets the attack push the vehicle.  The sliding
surface starts at the previous (clean) sample, so sigma holds the whole impulse the
attack gave since then (Eq. 38, t0 = t_k-1).  It disengages when the evidence clears.

``engage`` is the state machine (one sample at a time); ``apply`` the controller on
the samples of a run (one, or rows), the engaged stretches as arrays: the engine's
step and its batch path run the same two.
"""

from __future__ import annotations

import numpy as np

from .equations import integral, ismsc_control, limited, sliding_variable


_ZERO3 = np.zeros(3)
_ZERO3.flags.writeable = False


class Compensator:
    """The compensation's state: engaged or not, the sliding surface of the engaged
    stretch (v(t0), the integral, the last integrand) and the last u_c and sigma, which
    ``Engine.forward`` delivers.  ``mode``: "estimate" (u_c = -F_hat) or "ismsc"."""

    def __init__(self, mode: str, rho: float, phi: float, u_max: float):
        self.mode = mode
        self.rho = rho if mode == "ismsc" else 0.0  # "estimate": no switching term
        self.phi, self.u_max = phi, u_max
        self.on = False
        self.u_c = np.zeros(3)
        self.sigma = np.zeros(3)
        self._v0 = self._int = self._g_prev = None  # the sliding surface of the engaged stretch
        self.v_prev = self.g_prev = None  # the last sample's velocity and integrand

    def reset(self) -> None:
        """A restart of the chain: not compensating (the last sample's values stay, as
        the surface's start if it engages on the first sample)."""
        self.on = False
        self.u_c = np.zeros(3)
        self.sigma = np.zeros(3)

    def engage(self, evidence: bool, attack: bool, armed: bool) -> bool:
        """One sample's engagement: on at the first evidence (attack evidence, the
        attack flag, or a large F_hat) once the detector is armed, off when the evidence
        and the attack flag have cleared.  Returns whether it engaged at this sample."""
        if evidence and not self.on and armed:
            self.on = True
            return True
        if not evidence and self.on and not attack:
            self.on = False
            self.u_c, self.sigma = np.zeros(3), np.zeros(3)
        return False

    def apply(self, dt, v: np.ndarray, g: np.ndarray, F_pred: np.ndarray, u_aud, on, start) -> tuple:
        """u_c and sigma for samples whose engagement ``engage`` decided: one sample (1-D
        v, g, F_pred, u_aud; ``on``, ``start`` bools) or rows (lists of bools).  ``g`` is
        the integrand of sigma (u_0 plus the AUD correction), ``dt`` the step lengths
        (a float, or a column (m, 1)).  Leaves the state after the last sample."""
        if v.ndim == 1:
            if on:  # (off: zero since ``engage`` disengaged, or since the start)
                self.u_c, self.sigma = self._stretch(dt, v, g, F_pred, u_aud, start, None)
            self.v_prev, self.g_prev = v, g
            return self.u_c, self.sigma
        m = v.shape[0]
        uc, sig = np.zeros((m, 3)), np.zeros((m, 3))
        k = 0
        while k < m:
            if not on[k]:
                k += 1
                continue
            k1 = k + 1
            while k1 < m and on[k1] and not start[k1]:
                k1 += 1
            s = slice(k, k1)
            prev = None if k == 0 else (v[k - 1], g[k - 1])
            uc[s], sig[s] = self._stretch(dt if np.ndim(dt) == 0 else dt[s], v[s], g[s], F_pred[s],
                                          None if u_aud is None else u_aud[s], start[k], prev)
            k = k1
        if m:
            self.u_c, self.sigma = uc[-1], sig[-1]
            self.v_prev, self.g_prev = v[-1], g[-1]
        return uc, sig

    def _stretch(self, dt, v, g, F_pred, u_aud, start: bool, prev) -> tuple:
        """One engaged stretch (one sample, or rows) from its first sample on."""
        one = v.ndim == 1
        if start:
            # the surface starts at the previous sample (t0 = t_k-1)
            v_prev, g_prev = prev if prev is not None else (self.v_prev, self.g_prev)
            self._v0 = v_prev if v_prev is not None else (v if one else v[0])
            self._g_prev = g_prev if g_prev is not None else (g if one else g[0])
            self._int = _ZERO3
        I = integral(self._int, self._g_prev, g, dt)  # int_t0^t u_0, trapezoid   (38)
        S = sliding_variable(v, self._v0, I)  # (38)
        u = limited(ismsc_control(F_pred, u_aud, S, self.rho, self.phi), self.u_max)  # (39)
        if one:
            self._int, self._g_prev = I, g
        else:
            self._int, self._g_prev = I[-1], g[-1]
        return u, S
