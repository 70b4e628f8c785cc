"""What the engine concludes: ``Output`` for one sample (``Engine.step``), ``RunResult``
for a log (``Engine.run_log``, one row per sample)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Output:
    """What the chain concluded at one telemetry sample (all NED, SI)."""

    t: float
    flag: int
    compensated: bool
    compensating: bool
    F_hat: np.ndarray
    u_c: np.ndarray
    e_p: np.ndarray
    x_tilde: np.ndarray
    r: float
    upper: np.ndarray
    lower: np.ndarray
    sigma: np.ndarray
    restarted: bool = False


@dataclass
class RunResult:
    """``Engine.run_log``'s outputs, one row per sample (the fields of ``Output``)."""

    t: np.ndarray
    flag: np.ndarray
    compensated: np.ndarray
    compensating: np.ndarray
    F_hat: np.ndarray
    u_c: np.ndarray
    e_p: np.ndarray
    x_tilde: np.ndarray
    r: np.ndarray
    upper: np.ndarray
    lower: np.ndarray
    sigma: np.ndarray
    restarted: np.ndarray

    @classmethod
    def empty(cls, m: int) -> "RunResult":
        z = lambda w: np.zeros((m, w))  # noqa: E731
        return cls(np.zeros(m), np.zeros(m, np.int64), np.zeros(m, bool), np.zeros(m, bool), z(3), z(3), z(3),
                   z(6), np.zeros(m), z(6), z(6), z(3), np.zeros(m, bool))

    def __len__(self) -> int:
        return int(self.t.shape[0])

    def put(self, k: int, o: Output) -> None:
        self.t[k], self.flag[k], self.compensated[k], self.compensating[k] = o.t, o.flag, o.compensated, o.compensating
        self.F_hat[k], self.u_c[k], self.e_p[k], self.x_tilde[k] = o.F_hat, o.u_c, o.e_p, o.x_tilde
        self.r[k], self.upper[k], self.lower[k], self.sigma[k], self.restarted[k] = \
            o.r, o.upper, o.lower, o.sigma, o.restarted

    def put_many(self, k0, t, flag, compensated, compensating, F_hat, u_c, e_p, x_tilde, r, upper, lower,
                 sigma) -> None:
        s = slice(k0, k0 + len(t))
        self.t[s], self.flag[s], self.compensated[s], self.compensating[s] = t, flag, compensated, compensating
        self.F_hat[s], self.u_c[s], self.e_p[s], self.x_tilde[s] = F_hat, u_c, e_p, x_tilde
        self.r[s], self.upper[s], self.lower[s], self.sigma[s] = r, upper, lower, sigma

    def output(self, k: int) -> Output:
        return Output(float(self.t[k]), int(self.flag[k]), bool(self.compensated[k]), bool(self.compensating[k]),
                      self.F_hat[k].copy(), self.u_c[k].copy(), self.e_p[k].copy(), self.x_tilde[k].copy(),
                      float(self.r[k]), self.upper[k].copy(), self.lower[k].copy(), self.sigma[k].copy(),
                      bool(self.restarted[k]))

    def outputs(self) -> list:
        return [self.output(k) for k in range(len(self))]
