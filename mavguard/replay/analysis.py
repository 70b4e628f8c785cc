"""What a replay concludes: the flag timeline, the Section 6.4 metrics, the truth.

Everything here works on arrays of one vehicle's analysed samples (``Track``); it
knows nothing of files or frames.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from ..estimation.detector import ATTACK, AUD_AND_ATTACK, FLAG_NAMES

GRAVITY = 9.80665


@dataclass
class Track:
    """One vehicle's analysed telemetry and the engine's outputs, sample by sample (NED, SI)."""

    sysid: int
    t: np.ndarray  # vehicle time [s]
    p: np.ndarray  # (n, 3)
    v: np.ndarray  # (n, 3)
    p_d: np.ndarray  # (n, 3) the reference position, NaN where the setpoint had none
    a_d: np.ndarray  # (n, 3) the reference acceleration (0 where absent)
    attitude: np.ndarray  # (n, 3) roll, pitch, yaw, NaN without ATTITUDE
    flag: np.ndarray  # (n,)
    compensated: np.ndarray  # (n,) bool
    compensating: np.ndarray  # (n,) bool
    F_hat: np.ndarray  # (n, 3)
    u_c: np.ndarray  # (n, 3)
    e_p: np.ndarray  # (n, 3)
    x_tilde: np.ndarray  # (n, 6)
    r: np.ndarray  # (n,)
    upper: np.ndarray  # (n, 6)
    lower: np.ndarray  # (n, 6)
    restarts: list = field(default_factory=list)  # vehicle times at which the chain restarted

    @property
    def n(self) -> int:
        return int(self.t.size)


def transitions(track: Track) -> list[dict]:
    """Where the (flag, compensated) pair changes: what the live guard alerts on."""
    n = track.n
    if not n:
        return []
    flag = np.asarray(track.flag)[:n].astype(np.int64)  # int() of each, as the keys compare
    comp = np.asarray(track.compensated)[:n].astype(bool)
    at = np.flatnonzero(np.r_[True, (flag[1:] != flag[:-1]) | (comp[1:] != comp[:-1])])
    return [{"t": t, "flag": f, "name": FLAG_NAMES[f], "compensated": c}
            for t, f, c in zip(np.asarray(track.t)[at].astype(float).tolist(), flag[at].tolist(), comp[at].tolist())]


def onsets(track: Track) -> list[float]:
    """Vehicle times at which an attack flag (1 or 3) starts."""
    att = np.isin(track.flag, (ATTACK, AUD_AND_ATTACK))
    starts = np.flatnonzero(att & ~np.r_[False, att[:-1]])
    return [float(track.t[k]) for k in starts]


def desired_attitude(a_d: np.ndarray) -> np.ndarray:
    """Eq. 3 in NED for the reference's acceleration, yaw 0: (roll_d, pitch_d) per sample."""
    fx, fy, fz = -a_d[:, 0], -a_d[:, 1], np.maximum(GRAVITY - a_d[:, 2], 0.05 * GRAVITY)
    theta = np.arctan(fx / fz)
    phi = np.arctan(np.cos(theta) * (-fy) / fz)
    return np.stack([phi, theta], axis=1)


def metrics(track: Track, start: Optional[float] = None, end: Optional[float] = None) -> dict:
    """Upsilon/Gamma of position and attitude tracking (Section 6.4) over [start, end).

    |p - p_d| where the reference has a position; |xi - xi_d| with xi_d the attitude
    Eq. 3 gives for the reference's acceleration (yaw against 0), where ATTITUDE was
    received.  n - 1 in the standard deviation, as the paper writes it.
    """
    sel = np.ones(track.n, bool)
    if start is not None:
        sel &= track.t >= start
    if end is not None:
        sel &= track.t < end
    out = {"from": start, "to": end, "samples": int(sel.sum())}
    ep = np.linalg.norm(track.p - track.p_d, axis=1)
    okp = sel & np.isfinite(ep)
    out.update(_mae_std(ep[okp], "p"))
    xi_d = desired_attitude(np.nan_to_num(track.a_d))
    att = track.attitude
    yaw = (att[:, 2] + math.pi) % (2 * math.pi) - math.pi
    ea = np.sqrt((att[:, 0] - xi_d[:, 0]) ** 2 + (att[:, 1] - xi_d[:, 1]) ** 2 + yaw ** 2)
    oka = sel & np.isfinite(ea)
    out.update(_mae_std(ea[oka], "att"))
    return out


def _mae_std(x: np.ndarray, name: str) -> dict:
    if x.size == 0:
        return {f"mae_{name}": None, f"std_{name}": None}
    return {f"mae_{name}": float(x.mean()), f"std_{name}": float(x.std(ddof=1)) if x.size > 1 else 0.0}


@dataclass
class Truth:
    """The attack an attacker log says it applied: F_a (acceleration) at vehicle times."""

    t: np.ndarray
    F_a: np.ndarray
    source: str


class TruthError(ValueError):
    """The --truth file cannot be read (the user's to fix)."""


def read_attacker_log(path: str, kp, kv) -> Truth:
    """F_a = kp dp + kv dv + da (the fields the setpoint carried) for each tampered setpoint
    of ``sitl-mock attacker --log`` (JSON lines with "event": "tamper")."""
    ts, fa = [], []
    try:
        with open(path) as f:
            for n, line in enumerate(f, 1):
                line = line.strip()
                if not line:
                    continue
                try:
                    rec = json.loads(line)
                except json.JSONDecodeError:
                    raise TruthError(f"{path}:{n}: not a JSON line") from None
                if rec.get("event") != "tamper":
                    continue
                o, tp = rec.get("original", {}), rec.get("tampered", {})
                f_ = np.zeros(3)
                for i, ax in enumerate("xyz"):
                    f_[i] += kp[i] * (tp.get(ax, 0.0) - o.get(ax, 0.0))
                    f_[i] += kv[i] * (tp.get("v" + ax, 0.0) - o.get("v" + ax, 0.0))
                    f_[i] += tp.get("af" + ax, 0.0) - o.get("af" + ax, 0.0)
                ts.append(float(rec["t"]))
                fa.append(f_)
    except OSError as exc:
        raise TruthError(f"cannot read {path}: {exc.strerror}") from None
    if not ts:
        raise TruthError(f"{path}: no tampered setpoints in it")
    order = np.argsort(ts)
    return Truth(np.asarray(ts)[order], np.asarray(fa)[order], path)


def truth_at(truth: Truth, t: np.ndarray, hold: float = 0.5) -> np.ndarray:
    """The truth held from each tampered setpoint to the next (0 where none for ``hold`` s)."""
    idx = np.searchsorted(truth.t, t, side="right") - 1
    out = np.zeros((t.size, 3))
    ok = idx >= 0
    out[ok] = truth.F_a[idx[ok]]
    stale = ~ok | (t - truth.t[np.maximum(idx, 0)] > hold)
    out[stale] = 0.0
    return out
