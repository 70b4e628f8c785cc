"""``--plots DIR`` of ``mavguard evaluate --suite attacks``: the ROC curve and the delays.

* ``roc.png``: each detector's detection rate against its false attack flags per flight
  hour (before onset) as its threshold is swept (the proposed chain: the interval
  residual's threshold, offline on the recorded r; the baselines: their h around the
  tuned one); the operating point in use is marked.
* ``delays.png``: the distribution of the detection delays per detector (box plot over
  the detected attacks, with the points).
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["write_plots"]


def write_plots(doc: dict, out_dir: str) -> list:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    d = Path(out_dir)
    d.mkdir(parents=True, exist_ok=True)
    written = []
    fig, ax = plt.subplots(figsize=(7, 5))
    for name, pts in doc["roc"].items():
        xs = [p["false_attack_flags_per_hour"] for p in pts if p["detection_rate"] is not None]
        ys = [p["detection_rate"] for p in pts if p["detection_rate"] is not None]
        if not xs:
            continue
        order = sorted(range(len(xs)), key=lambda i: xs[i])
        line, = ax.plot([xs[i] for i in order], [ys[i] for i in order], marker=".", label=name)
        det = doc["detectors"][name]
        if det["detection_rate"] is not None:
            ax.plot([det["false_attack_flags_per_hour"]], [det["detection_rate"]], marker="o", ms=9,
                    mfc="none", color=line.get_color())
    ax.set_xscale("symlog", linthresh=1.0)
    ax.set_xlabel("false attack flags per flight hour (before onset)")
    ax.set_ylabel("detection rate")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(f"ROC, {doc['flights']} flights, seed {doc['seed']} (circles: thresholds in use)")
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    p = d / "roc.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    written.append(str(p))
    fig, ax = plt.subplots(figsize=(7, 4.5))
    names, data = [], []
    for name in doc["detectors"]:
        delays = [r["detectors"][name]["delay_s"] for r in doc["per_flight"]
                  if r["detectors"][name]["delay_s"] is not None]
        names.append(f"{name}\n({len(delays)})")
        data.append(delays or [float("nan")])
    ax.boxplot(data, showfliers=False)
    for i, ys in enumerate(data, start=1):
        ax.plot([i] * len(ys), ys, ".", alpha=0.5)
    ax.set_xticks(range(1, len(names) + 1), names)
    ax.set_ylabel("detection delay [s]")
    ax.set_title("detection delays (detected attacks, count in parentheses)")
    ax.grid(True, axis="y", alpha=0.3)
    fig.tight_layout()
    p = d / "delays.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    written.append(str(p))
    return written
