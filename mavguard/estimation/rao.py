"""Robust adaptive observer (Pan et al., Section 4, Theorem 3, Eq. 29-36).

    x_hat' = A x_hat + B (u_0 + u_c) + L z_y + B F_hat          (29)
    F_hat' = Gamma (H1 z_y' + H2 z_y),   z_y = y - C x_hat

Eq. 29 prints F_hat = Gamma(H1 z_y' + H2 z_y); the proof of Theorem 3 (Appendix C,
V2 = e' Q e + e_F' Gamma^-1 e_F and the terms -2 e_F' H1 z_y', -2 e_F' H2 z_y) needs
the adaptive law on F_hat', as written above.  Integrated, it is a PI law:

    F_hat = Gamma H1 z_y + F_I,   F_I' = Gamma H2 z_y,

which needs no numerical derivative of the telemetry.  Substituting it into Eq. 29
gives a linear observer in xi = [x_hat; F_I] driven by the known input and y:

    xi' = [[A - L' C, B], [-Gamma H2 C, 0]] xi + [[B], [0]] a + [[L'], [Gamma H2]] y
    L'  = L + B Gamma H1

sampled exactly per measured step (first-order hold).  The estimation error obeys
Eq. 30, e_rao' = (A - L C) e_rao + B (F_a - F_hat) + D dd, identically.

C = I6 (position and velocity): with C = [I, 0] the matching term H1 C B of
Theorem 3 is zero and the LMI (33) cannot hold (its (2,2) block is S > 0).

``a`` is the acceleration the guard expects without attack (u_0 + u_c of Eq. 29,
through the response lag when one is configured), so F_hat estimates what the
attack adds to it: with compensation running, F_hat still estimates F_a.
"""

from __future__ import annotations

import numpy as np

from .linalg import Discretizer, as_matrix
from .model import A, B


class RAO:
    """``step(dt, y, a)``; keeps ``x_hat``, ``z_y`` and ``F_hat``."""

    def __init__(self, L, H1, H2, Gamma):
        self.L = as_matrix(L, (6, 6), "RAO L")
        self.H1 = as_matrix(H1, (3, 6), "RAO H1")
        self.H2 = as_matrix(H2, (3, 6), "RAO H2")
        self.Gamma = as_matrix(Gamma, (3, 3), "RAO Gamma")
        if np.min(np.linalg.eigvalsh(0.5 * (self.Gamma + self.Gamma.T))) <= 0:
            raise ValueError("RAO learning rate Gamma must be positive definite")
        self.GH1 = self.Gamma @ self.H1
        self.GH2 = self.Gamma @ self.H2
        Lp = self.L + B @ self.GH1
        self.M = np.block([[A - Lp, B], [-self.GH2, np.zeros((3, 3))]])
        if np.max(np.linalg.eigvals(self.M).real) >= 0:
            raise ValueError("RAO error dynamics are not Hurwitz: the gains are not a Theorem 3 design")
        N = np.block([[B, Lp], [np.zeros((3, 3)), self.GH2]])
        self._disc = Discretizer(self.M, N)
        self.xi = np.zeros(9)
        self.x_hat = np.zeros(6)
        self.z_y = np.zeros(6)
        self.F_hat = np.zeros(3)
        self._w_prev = None

    def reset(self, y, F0=None) -> None:
        y = np.asarray(y, dtype=float)
        self.xi = np.concatenate([y, np.zeros(3) if F0 is None else np.asarray(F0, float)])
        self.x_hat = y.copy()
        self.z_y = np.zeros(6)
        self.F_hat = self.xi[6:].copy()
        self._w_prev = None

    def rebase(self, a) -> None:
        """The expected acceleration jumped at this sample (a new setpoint went out)."""
        if self._w_prev is not None:
            self._w_prev = np.concatenate([np.asarray(a, dtype=float), self._w_prev[3:]])

    def step(self, dt: float, y, a) -> np.ndarray:
        y = np.asarray(y, dtype=float)
        a = np.asarray(a, dtype=float)
        w = np.concatenate([a, y])
        if self._w_prev is None:
            self.reset(y)
            self._w_prev = w
            return self.F_hat
        phi, g0, g1 = self._disc(dt)
        self.xi = phi @ self.xi + g0 @ self._w_prev + g1 @ (w - self._w_prev)
        self.x_hat = self.xi[:6]
        # z_y = y - C x_hat;  F_hat = Gamma H1 z_y + F_I      (29, integrated)
        self.z_y = y - self.x_hat
        self.F_hat = self.GH1 @ self.z_y + self.xi[6:]
        self._w_prev = w
        return self.F_hat
