"""``mavguard design``: synthesise the observer gains for a guard configuration.

Imports cvxpy (slow to import), so nothing on the daemon's or the simulator's path
imports this package: they read the gains file it writes.
"""

from __future__ import annotations

import time

import numpy as np

from ..config import GuardConfig
from ..estimation.interval import is_metzler
from ..estimation.model import A, B


def design(cfg: GuardConfig) -> tuple[dict, dict]:
    """Solve the three LMI problems; return (gains, report)."""
    from .lmi import check_theorem3, design_interval, design_rao, design_uio  # cvxpy: slow to import

    d = cfg.design
    D = cfg.D
    t0 = time.perf_counter()
    uio = design_uio(d.uio_alpha, d.uio_beta)
    iv = design_interval(D, d.interval_alpha, d.interval_beta)
    rao = design_rao(D, d.rao_gamma, d.rao_alpha, d.rao_radius)
    cert = check_theorem3(rao.gains, D)
    total = time.perf_counter() - t0
    gains = {"uio": uio.gains, "interval": iv.gains, "rao": rao.gains}
    R, L = uio.gains["R"], uio.gains["L"]
    Psi = iv.gains["Psi"]
    GH1 = rao.gains["Gamma"] @ rao.gains["H1"]
    Lp = rao.gains["L"] + B @ GH1
    Mrao = np.block([[A - Lp, B], [-rao.gains["Gamma"] @ rao.gains["H2"], np.zeros((3, 3))]])
    report = {
        "solver_times_s": {"uio": uio.solve_time, "interval": iv.solve_time, "rao": rao.solve_time,
                           "theorem3_certificate": cert["solve_time"], "total": total},
        "uio": {"eig_RA_minus_L": _eig(R @ A - L), "RB_norm": float(np.abs(R @ B).max())},
        "interval": {"eig_Psi": _eig(Psi), "metzler": is_metzler(Psi)},
        "rao": {"hinf_bound_gamma": rao.info["gamma"], "eig_error_dynamics": _eig(Mrao),
                "H1_C_B_rank": int(np.linalg.matrix_rank(rao.gains["H1"] @ B)),
                "theorem3_certificate": {"feasible": cert["feasible"], "status": cert["status"],
                                         "gamma": cert["gamma"]}},
        "config": cfg.source,
        "design": cfg.to_dict()["design"],
    }
    return gains, report


def _eig(M) -> list:
    w = np.linalg.eigvals(M)
    w = w[np.argsort(w.real)]
    return [[round(float(z.real), 6), round(float(z.imag), 6)] for z in w]
