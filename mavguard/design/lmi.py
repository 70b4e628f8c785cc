"""Gain synthesis: the LMIs of Theorems 1-3, solved with cvxpy and a conic solver.

Imported only by ``mavguard design`` (cvxpy costs about a second to import); the
daemon and the simulator read the gains file this writes.  docs/theory.md derives
every problem solved here.

All three observers are designed for the full-state output C = I6 of the guard.
Pole regions are LMI regions (Chilali & Gahinet): a vertical strip
-beta <= Re(s) <= -alpha and, for the RAO, a disk of radius ``radius`` about the
origin so that the observer stays well inside what the telemetry rate can follow.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

import cvxpy as cp

from ..estimation.model import A, B

EPS = 1e-6


class DesignError(RuntimeError):
    """An LMI problem is infeasible or the solver failed (the configuration's to fix)."""


def _solver() -> str:
    installed = cp.installed_solvers()
    for name in ("CLARABEL", "SCS"):
        if name in installed:
            return name
    raise DesignError("no conic solver: install clarabel or scs")


def _solve(prob: cp.Problem, what: str) -> float:
    t0 = time.perf_counter()
    solver = _solver()
    try:
        prob.solve(solver=solver)
    except cp.SolverError as exc:
        raise DesignError(f"{what}: solver {solver} failed: {exc}") from None
    if prob.status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE):
        raise DesignError(f"{what}: LMI problem is {prob.status}")
    return time.perf_counter() - t0


def _he(X):
    return X + X.T


@dataclass
class Solved:
    gains: dict
    solve_time: float
    info: dict = field(default_factory=dict)


def design_uio(alpha: float = 1.0, beta: float = 4.0) -> Solved:
    """Theorem 1: R + H = I, R B = 0 and Eq. 21, P (R A - L) + (R A - L)' P < 0.

    H = B (B'B)^-1 B' (the minimum-norm solution of H B = B), R = I - H.  With
    Y = P L, Eq. 21 plus the strip -beta <= Re(s) <= -alpha is
        He(P R A - Y) + 2 alpha P <= 0,   He(P R A - Y) + 2 beta P >= 0,
    minimising |Y| with P >= I (the smallest gain in that region: least noise).
    """
    H = B @ np.linalg.solve(B.T @ B, B.T)
    R = np.eye(6) - H
    RA = R @ A
    P = cp.Variable((6, 6), symmetric=True)
    Y = cp.Variable((6, 6))
    M = P @ RA - Y
    cons = [P >> np.eye(6), _he(M) + 2 * alpha * P << -EPS * np.eye(6),
            _he(M) + 2 * beta * P >> EPS * np.eye(6)]
    prob = cp.Problem(cp.Minimize(cp.norm(Y, "fro")), cons)
    t = _solve(prob, "UIO (Theorem 1)")
    Pv = P.value
    L = np.linalg.solve(Pv, Y.value)
    return Solved({"R": R, "H": H, "L": L}, t, {"P": Pv})


def design_interval(D: np.ndarray, alpha: float = 1.0, beta: float = 6.0) -> Solved:
    """Lemma 2 / Theorem 2 (full state): Psi = A - L Metzler and Hurwitz.

    A Metzler matrix is Hurwitz iff it has a diagonal Lyapunov matrix, so with a
    diagonal P > 0 and Y = P L:
        off-diagonal entries of P A - Y >= 0        (Psi Metzler; P diagonal > 0)
        He(P A - Y) + 2 alpha P <= 0                (Lemma 2's LMI with decay alpha)
        He(P A - Y) + 2 beta P >= 0                 (no faster than beta)
    minimising the l1 norm of Y, because |L| n widens the bounds by the noise.
    Lemma 2's equality P E = C' F' (decoupling) is void for C = I6: every input is
    measured through its effect on x, nothing needs decoupling, and decoupling the
    attack channel would blind the observer to it (docs/theory.md).
    """
    d = cp.Variable(6)
    P = cp.diag(d)
    Y = cp.Variable((6, 6))
    M = P @ A - Y
    off = np.ones((6, 6)) - np.eye(6)
    cons = [d >= 1.0, cp.multiply(off, M) >= 0,
            _he(M) + 2 * alpha * P << -EPS * np.eye(6), _he(M) + 2 * beta * P >> EPS * np.eye(6)]
    prob = cp.Problem(cp.Minimize(cp.sum(cp.abs(Y))), cons)
    t = _solve(prob, "interval observer (Theorem 2)")
    Pv = np.diag(d.value)
    L = np.linalg.solve(Pv, Y.value)
    Psi = A - L
    offdiag = ~np.eye(6, dtype=bool)
    if np.any(Psi[offdiag] < -1e-6):
        raise DesignError("interval observer: solver returned a non-Metzler Psi")
    # Entries the solver left at -1e-9 and the like are zero: clean them so that
    # Psi is exactly Metzler, and L = A - Psi stays exactly consistent with it.
    Psi[offdiag & (np.abs(Psi) < 1e-7)] = 0.0
    Psi[offdiag] = np.maximum(Psi[offdiag], 0.0)
    return Solved({"Psi": Psi, "L": A - Psi}, t, {"P": Pv})


def design_rao(D: np.ndarray, gamma_rate: float = 10.0, alpha: float = 1.0,
               radius: float = 25.0) -> Solved:
    """Theorem 3 through an exact convex reparametrisation (docs/theory.md, section 5).

    With F_hat = Gamma H1 z_y + F_I, F_I' = Gamma H2 z_y (Eq. 29 integrated), the
    estimation error xi = [e_rao; F_a - F_I] obeys
        xi' = (Aa - La Ca) xi + [D, 0; 0, I] [dd; F_a']
        Aa = [[A, B], [0, 0]],  Ca = [I6, 0],  La = [L + B Gamma H1; Gamma H2]
    and the attack-estimation error is e_F = F_a - F_hat = [-Gamma H1, I] xi.
    The paper's V2 = e'Qe + e_F' Gamma^-1 e_F is one quadratic form in xi; allowing
    any Pa > 0 makes the synthesis convex (Ya = Pa La, Mh = Gamma H1):
        bounded real lemma  [[He(Pa Aa - Ya Ca), Pa Bw, Cz'], [*, -g2 I, 0], [*, *, -I]] < 0,
        Cz = [-Mh, I3]      (H-infinity bound g from [dd; F_a'] to e_F, Eq. 31)
        He(Pa Aa - Ya Ca) + 2 alpha Pa < 0                  (decay rate)
        [[-r Pa, Pa Aa - Ya Ca], [*, -r Pa]] < 0            (poles in |s| < r)
    minimising g2.  This replaces the cone-complementarity iteration of Eq. 34-36
    (Algorithm 1) with one SDP: every solution of Theorem 3's conditions is a
    solution of this one, and no iteration is needed.
    """
    n, m = 6, 3
    q = D.shape[1]
    Aa = np.block([[A, B], [np.zeros((m, n)), np.zeros((m, m))]])
    Ca = np.hstack([np.eye(n), np.zeros((n, m))])
    Bw = np.block([[D, np.zeros((n, m))], [np.zeros((m, q)), np.eye(m)]])
    na = n + m
    P = cp.Variable((na, na), symmetric=True)
    Y = cp.Variable((na, n))
    Mh = cp.Variable((m, n))
    g2 = cp.Variable(nonneg=True)
    Cz = cp.hstack([-Mh, np.eye(m)])
    X = P @ Aa - Y @ Ca
    nw = q + m
    brl = cp.bmat([[_he(X), P @ Bw, Cz.T],
                   [Bw.T @ P, -g2 * np.eye(nw), np.zeros((nw, m))],
                   [Cz, np.zeros((m, nw)), -np.eye(m)]])
    disk = cp.bmat([[-radius * P, X], [X.T, -radius * P]])
    cons = [P >> EPS * np.eye(na), brl << -EPS * np.eye(na + nw + m),
            _he(X) + 2 * alpha * P << -EPS * np.eye(na), disk << -EPS * np.eye(2 * na)]
    prob = cp.Problem(cp.Minimize(g2), cons)
    t = _solve(prob, "RAO (Theorem 3)")
    La = np.linalg.solve(P.value, Y.value)
    Gamma = gamma_rate * np.eye(m)
    Mv = Mh.value
    H1 = np.linalg.solve(Gamma, Mv)
    H2 = np.linalg.solve(Gamma, La[n:])
    L = La[:n] - B @ Mv
    return Solved({"L": L, "H1": H1, "H2": H2, "Gamma": Gamma}, t,
                  {"gamma": float(np.sqrt(g2.value)), "Pa": P.value})


def check_theorem3(gains: dict, D: np.ndarray) -> dict:
    """Look for the paper's own certificate for given RAO gains (Eq. C.6, signs corrected).

    For fixed L, H1, H2, Gamma the matrix Theta of Appendix C is linear in Q, S and
    gamma^2, so Theorem 3's claim can be checked by an SDP: find Q > 0, S > 0 with
        [[He(Q (A - L)) + I,  Q B - (A - L)' H1' - H2',  Q D    ],
         [*,                  S - He(H1 B),              -H1 D  ],
         [*,                  *,                          -g2 I ]] < 0.
    (C = I; Theta_23 is -H1 C D: the paper's +H1 C D loses the sign of the
    -2 e_F' H1 C D dd term of Eq. C.2.)
    """
    L, H1, H2 = gains["L"], gains["H1"], gains["H2"]
    q = D.shape[1]
    Acl = A - L
    Q = cp.Variable((6, 6), symmetric=True)
    S = cp.Variable((3, 3), symmetric=True)
    g2 = cp.Variable(nonneg=True)
    th = cp.bmat([[_he(Q @ Acl) + np.eye(6), Q @ B - Acl.T @ H1.T - H2.T, Q @ D],
                  [(Q @ B - Acl.T @ H1.T - H2.T).T, S - _he(H1 @ B), -H1 @ D],
                  [(Q @ D).T, (-H1 @ D).T, -g2 * np.eye(q)]])
    cons = [Q >> EPS * np.eye(6), S >> EPS * np.eye(3), th << -EPS * np.eye(9 + q)]
    prob = cp.Problem(cp.Minimize(g2), cons)
    t0 = time.perf_counter()
    try:
        prob.solve(solver=_solver())
    except cp.SolverError:
        return {"feasible": False, "status": "solver error", "solve_time": time.perf_counter() - t0}
    ok = prob.status in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE)
    return {"feasible": ok, "status": prob.status, "solve_time": time.perf_counter() - t0,
            "gamma": float(np.sqrt(g2.value)) if ok else None,
            "Q": Q.value if ok else None, "S": S.value if ok else None}
