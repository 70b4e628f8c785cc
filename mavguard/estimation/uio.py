"""Unknown input observer (Pan et al., Section 3.1, Theorem 1, Eq. 18-21).

    z'    = R A x_hat + L C (x - x_hat)                        (18)
    x_hat = z + H x
    R + H = I,  R B = 0                                        (19)

With R B = 0 the observer never sees the input channel B (u_0 + u_c + F_a), so its
error does not respond to an attack on the desired trajectory, whatever the
compensation does:

    x_tilde' = (R A - L C) x_tilde + R D dd                    (20, with the D the
                                                                paper drops)

and it leaves zero under an AUD with a component outside span(B) (R D != 0).

Written as a linear system in z with the measured state as input:
    z' = (R A - L) z + ((R A - L) H + L) x        (C = I)
and sampled exactly for each measured step (first-order hold on x).
"""

from __future__ import annotations

import numpy as np

from .linalg import Discretizer, as_matrix
from .model import A, B


class UIO:
    """``step(dt, x)`` on measured time steps; keeps ``x_hat`` and ``x_tilde``."""

    def __init__(self, R, H, L):
        self.R = as_matrix(R, (6, 6), "UIO R")
        self.H = as_matrix(H, (6, 6), "UIO H")
        self.L = as_matrix(L, (6, 6), "UIO L")
        if not np.allclose(self.R + self.H, np.eye(6), atol=1e-9):
            raise ValueError("UIO gains violate Eq. 19: R + H must equal I")
        if not np.allclose(self.R @ B, 0.0, atol=1e-9):
            raise ValueError("UIO gains violate Eq. 19: R B must be 0")
        self.M = self.R @ A - self.L  # error matrix of Eq. 20 (C = I)
        if np.max(np.linalg.eigvals(self.M).real) >= 0:
            raise ValueError("UIO error matrix R A - L C is not Hurwitz (Eq. 21 fails)")
        self._disc = Discretizer(self.M, self.M @ self.H + self.L)
        self.z = np.zeros(6)
        self.x_hat = np.zeros(6)
        self.x_tilde = np.zeros(6)
        self._x_prev = None

    def reset(self, x) -> None:
        """Start with x_hat = x (zero error), e.g. after a vehicle reboot."""
        x = np.asarray(x, dtype=float)
        self.z = self.R @ x
        self.x_hat = x.copy()
        self.x_tilde = np.zeros(6)
        self._x_prev = x.copy()

    def step(self, dt: float, x) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        if self._x_prev is None:
            self.reset(x)
            return self.x_tilde
        phi, g0, g1 = self._disc(dt)
        self.z = phi @ self.z + g0 @ self._x_prev + g1 @ (x - self._x_prev)
        # x_hat = z + H x, x_tilde = x - x_hat   (18)
        self.x_hat = self.z + self.H @ x
        self.x_tilde = x - self.x_hat
        self._x_prev = x
        return self.x_tilde
