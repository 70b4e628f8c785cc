"""What the baselines share: the command the vehicle was sent, as Eq. 5 evaluates it on
the recorded samples, and the alarm logic every detector is judged with.

``command(rec)``: per sample k, Eq. 5 (``model.control``) on the measured state x_k and
the setpoint in force over the next step (the one ending at sample k+1, ``calllog.take``'s
rule, the engine's), clipped by the guard's envelope when it has one: the acceleration
the vehicle is asked for over [t_k, t_k+1] (zero-order hold).  The last sample's is its
own step's.

``alarm_states(rec, stat, h)``: statistic above the threshold, through the proposed
detector's persistence (``detector.Persistent`` with the configured t_on, t_off) and
its warm-up after every estimator (re)start (``rec.armed``): the same rule for every
detector, so that a rising edge means the same thing in each column of the tables.
"""

from __future__ import annotations

import math

import numpy as np

from mavguard.estimation.detector import DetectorConfig, Persistent
from mavguard.estimation.model import ControlTerms, control

__all__ = ["command", "alarm_states", "rising", "PERSISTENCE"]

_D = DetectorConfig()
#: (t_on, t_off) of the proposed detector's defaults (configs/guard.toml [detector])
PERSISTENCE = (_D.t_on, _D.t_off)


def _table(refs: list) -> tuple:
    n = len(refs)
    P, V, A = (np.full((n, 3), np.nan) for _ in range(3))
    for k, ref in enumerate(refs):
        if ref is None:
            continue
        if ref.position is not None:
            P[k] = ref.position
        if ref.velocity is not None:
            V[k] = ref.velocity
        if ref.acceleration is not None:
            A[k] = ref.acceleration
    return P, V, A


def command(rec) -> np.ndarray:
    """Eq. 5's command over the step after each sample (m x 3), zero where nothing was sent."""
    fwd = rec.in_force()
    nxt = fwd[1:] + fwd[-1:]  # over the step after sample k: the setpoint in force at k+1
    for k in range(len(nxt) - 1):
        if rec.start[k + 1]:
            nxt[k] = fwd[k]  # a restart after k: no next step
    m = rec.model
    X = np.hstack([rec.p, rec.v])
    P, V, A = _table(nxt)
    u = control(X, ControlTerms(m.kp, m.kv).rows(P, V, A))
    u[np.isnan(P[:, 0]) & np.isnan(V[:, 0]) & np.isnan(A[:, 0])] = 0.0
    u = np.nan_to_num(u)
    if rec.envelope is not None and len(u):
        u = u - rec.envelope.excess(u)
    return u


def alarm_states(rec, stat: np.ndarray, h: float, persistence: tuple = PERSISTENCE) -> np.ndarray:
    """Per sample: the detector says "attack" (stat > h, persistent, past the warm-up)."""
    out = np.zeros(len(rec), bool)
    per = Persistent(*persistence)
    t, start, armed = rec.t, rec.start, rec.armed
    above = stat > h
    prev = None
    for k in range(len(t)):
        if start[k]:
            per.reset()
            prev = t[k]
            continue
        dt = t[k] - prev
        prev = t[k]
        if not armed[k]:
            continue
        out[k] = per.update(dt, bool(above[k]))
    return out


def rising(states: np.ndarray, start: np.ndarray) -> np.ndarray:
    """Indices where ``states`` turns on (a restart begins a new episode, as in the alert stage)."""
    before = np.concatenate([[False], states[:-1]])
    before[start] = False
    return np.flatnonzero(states & ~before)


def finite_or(x: float, default=None):
    return default if x is None or not math.isfinite(x) else x
