"""PNG figures of a replay, the paper's Figs. 2-9 in spirit (matplotlib, Agg backend)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np

from ..estimation.detector import ATTACK, AUD, AUD_AND_ATTACK
from .analysis import Track, Truth, truth_at

AXES = ("x (north)", "y (east)", "z (down)")


def pyplot():
    """matplotlib.pyplot on the file-only Agg backend (no display needed)."""
    import matplotlib  # slow to import: only the commands that draw figures pay for it

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _shade(ax, track: Track) -> None:
    """Attack red, AUD orange, attack + AUD purple, behind the curves."""
    colors = {ATTACK: "#f4a6a6", AUD: "#f9d59b", AUD_AND_ATTACK: "#d7b4f0"}
    t, f = track.t, track.flag
    k = 0
    while k < track.n:
        j = k
        while j < track.n and f[j] == f[k]:
            j += 1
        c = colors.get(int(f[k]))
        if c is not None:
            ax.axvspan(t[k], t[min(j, track.n - 1)], color=c, alpha=0.5, lw=0)
        k = j


def save_figure(fig, path: Path) -> Path:
    """Lay out, write (110 dpi) and close ``fig``."""
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    pyplot().close(fig)
    return path


def write_plots(track: Track, out_dir, truth: Optional[Truth] = None, eps: Optional[dict] = None,
                title: str = "") -> list[Path]:
    """Write the figures for one vehicle into ``out_dir``; return their paths."""
    plt = pyplot()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    pre = f"sys{track.sysid}_"
    eps = eps or {}
    t = track.t
    files = []
    head = f"{title} (vehicle {track.sysid})" if title else f"vehicle {track.sysid}"

    fig, axs = plt.subplots(3, 1, figsize=(9, 7), sharex=True)
    for i, ax in enumerate(axs):
        _shade(ax, track)
        ax.plot(t, track.p[:, i], label="p (telemetry)")
        ax.plot(t, track.p_d[:, i], "--", label="p_d (GCS setpoint)")
        ax.set_ylabel(f"{AXES[i]} [m]")
    axs[0].legend(loc="upper right", fontsize=8)
    axs[0].set_title(f"Position and desired trajectory per axis, NED — {head}")
    axs[-1].set_xlabel("vehicle time [s]")
    files.append(save_figure(fig, out / f"{pre}position.png"))

    fig, axs = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    _shade(axs[0], track)
    axs[0].plot(t, np.linalg.norm(track.e_p, axis=1), "k", label="|e_p|")
    if "eps" in eps:
        axs[0].axhline(eps["eps"], color="r", ls=":", label=f"threshold {eps['eps']:.3f} m")
    axs[0].set_ylabel("|e_p| [m]")
    axs[0].legend(loc="upper right", fontsize=8)
    axs[0].set_title(f"Tracking error e_p = p - p_d and UIO error x~ — {head}")
    _shade(axs[1], track)
    for i in range(3):
        axs[1].plot(t, track.x_tilde[:, i], label=f"x~_p {AXES[i][0]}")
    if "eps_x" in eps:
        axs[1].axhline(eps["eps_x"], color="r", ls=":")
        axs[1].axhline(-eps["eps_x"], color="r", ls=":")
    axs[1].set_ylabel("UIO error x~_p [m]")
    axs[1].legend(loc="upper right", fontsize=8)
    axs[1].set_xlabel("vehicle time [s]")
    files.append(save_figure(fig, out / f"{pre}errors.png"))

    fig, axs = plt.subplots(4, 1, figsize=(9, 9), sharex=True)
    _shade(axs[0], track)
    axs[0].plot(t, track.r, "k")
    axs[0].axhline(0.0, color="r", ls=":")
    axs[0].set_ylabel("r(t)")
    axs[0].set_title(f"Interval observer: residual r(t) (> 0: attack) and the velocity interval — {head}")
    for i in range(3):
        ax = axs[i + 1]
        _shade(ax, track)
        ax.fill_between(t, track.lower[:, 3 + i], track.upper[:, 3 + i], color="#9ecae1", alpha=0.6,
                        label="[lower, upper]")
        ax.plot(t, track.v[:, i], "k", lw=0.8, label="v (telemetry)")
        ax.set_ylabel(f"v {AXES[i][0]} [m/s]")
    axs[1].legend(loc="upper right", fontsize=8)
    axs[-1].set_xlabel("vehicle time [s]")
    files.append(save_figure(fig, out / f"{pre}interval.png"))

    fig, ax = plt.subplots(figsize=(9, 3))
    ax.step(t, track.flag, where="post", color="k")
    comp = track.compensated.astype(bool)
    ax.fill_between(t, 0, 3.2, where=comp, step="post", color="#a1d99b", alpha=0.6,
                    label="under attack, compensated")
    ax.set_yticks([0, 1, 2, 3])
    ax.set_yticklabels(["0 safe", "1 attack", "2 AUD", "3 AUD+attack"])
    ax.set_ylim(-0.2, 3.2)
    ax.legend(loc="upper right", fontsize=8)
    ax.set_xlabel("vehicle time [s]")
    ax.set_title(f"Detector flag (Eq. 28, repaired) — {head}")
    files.append(save_figure(fig, out / f"{pre}flag.png"))

    fig, axs = plt.subplots(3, 1, figsize=(9, 7), sharex=True)
    true = truth_at(truth, t) if truth is not None else None
    for i, ax in enumerate(axs):
        _shade(ax, track)
        ax.plot(t, track.F_hat[:, i], label="F_hat_a (estimate)")
        if true is not None:
            ax.plot(t, true[:, i], "--", label="F_a (attacker's log)")
        ax.set_ylabel(f"{AXES[i][0]} [m/s^2]")
    axs[0].legend(loc="upper right", fontsize=8)
    axs[0].set_title(f"Attack estimate F_hat_a{' against the true attack' if true is not None else ''} — {head}")
    axs[-1].set_xlabel("vehicle time [s]")
    files.append(save_figure(fig, out / f"{pre}attack_estimate.png"))

    fig, axs = plt.subplots(3, 1, figsize=(9, 7), sharex=True)
    for i, ax in enumerate(axs):
        _shade(ax, track)
        ax.plot(t, track.u_c[:, i], color="tab:green")
        ax.set_ylabel(f"u_c {AXES[i][0]} [m/s^2]")
    axs[0].set_title(f"Correction u_c the guard added to the setpoints — {head}")
    axs[-1].set_xlabel("vehicle time [s]")
    files.append(save_figure(fig, out / f"{pre}correction.png"))

    fig = plt.figure(figsize=(7, 6))
    ax = fig.add_subplot(projection="3d")
    ax.plot(track.p[:, 1], track.p[:, 0], -track.p[:, 2], label="p")
    ok = np.isfinite(track.p_d[:, 0])
    ax.plot(track.p_d[ok, 1], track.p_d[ok, 0], -track.p_d[ok, 2], "--", label="p_d")
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.set_zlabel("up [m]")
    ax.legend(fontsize=8)
    ax.set_title(f"3-D trajectory — {head}")
    files.append(save_figure(fig, out / f"{pre}trajectory_3d.png"))
    return files
