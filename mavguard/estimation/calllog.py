"""The engine calls of one vehicle as arrays: what a replay feeds ``Engine.run_log``.

The live guard calls, per vehicle and in this order, ``step(t, p, v, ref, attitude)``
for each telemetry sample it estimates on, ``forwarded(setpoint, t_sent)`` for each
setpoint the vehicle was sent, and ``restart()`` where the estimator restarted.  A
``CallLog`` holds the same sequence column-wise, so that a 10-minute flight (30,000
samples, 60,000 setpoints) is a few arrays instead of 100,000 Python objects:

* a table of references (``ref_p``, ``ref_v``, ``ref_a``: rows of NaN where the
  setpoint has no such field; ``ref_yaw``: NaN for none); samples and setpoints
  point into it, so a setpoint repeated by the GCS is stored once or many times,
  as the producer likes;
* the samples in call order: ``t``, ``p``, ``v``, ``att`` (roll, pitch, yaw, p, q, r;
  a row of NaN where the sample had no attitude) and ``ref`` (the trusted reference);
* the other calls in call order: ``forwarded`` reports, restarts and coasts, with
  ``ev_ref`` the reference (``RESTART``, -1, for a restart; ``COAST``, -2, for a
  ``coast(t, p, v)``: the sample in ``ev_x``), ``ev_t`` the time sent (NaN:
  ``t_sent`` None; a coast's t) and ``ev_before`` the index of the first sample
  stepped after the call (after the last sample: ``len(t)``); ``ev_x`` (e, 6) is the
  coasted sample's [p; v] (NaN for the other calls).

``take`` and ``in_force_or`` are the rule for which reported setpoint is in force over
a step, used by ``Engine.step`` and the batch path alike.

``from_calls`` and ``to_calls`` convert from and to the list form of ``Engine.run``
(items ``(t, p, v, ref, attitude)``, ``(FORWARDED, setpoint, t_sent)``, ``(COAST, t, p,
v)``, None for a restart); ``to_calls(log) == calls`` element for element, to the bit.
"""

from __future__ import annotations

import math
from itertools import chain
from operator import itemgetter

from dataclasses import dataclass
from typing import Optional

import numpy as np

from .model import Reference

__all__ = ["CallLog", "CallRecorder", "COAST", "FORWARDED", "RESTART", "in_force_or", "take"]

FORWARDED = "forwarded"  # the tag of a forwarded report in the list form (engine.FORWARDED)
COAST = "coast"  # the tag of a coast in the list form; its ev_ref is COAST_REF
RESTART = -1  # ev_ref of a restart
COAST_REF = -2  # ev_ref of a coast


_NAN6 = (np.nan,) * 6  # the attitude row of a sample without one
_NAN3 = (np.nan,) * 3  # a reference row without the field


@dataclass
class CallLog:
    ref_p: np.ndarray  # (r, 3)
    ref_v: np.ndarray  # (r, 3)
    ref_a: np.ndarray  # (r, 3)
    ref_yaw: np.ndarray  # (r,)
    t: np.ndarray  # (m,)
    p: np.ndarray  # (m, 3)
    v: np.ndarray  # (m, 3)
    att: np.ndarray  # (m, 6)
    ref: np.ndarray  # (m,) int
    ev_t: np.ndarray  # (e,)
    ev_ref: np.ndarray  # (e,) int; RESTART for a restart
    ev_before: np.ndarray  # (e,) int, non-decreasing
    ev_x: Optional[np.ndarray] = None  # (e, 6): a coast's [p; v], NaN for the other calls

    def __post_init__(self):
        self._refs: dict[int, Reference] = {}
        if self.ev_x is None:
            self.ev_x = np.full((self.ev_t.shape[0], 6), np.nan)

    def __len__(self) -> int:
        return int(self.t.shape[0])

    # -- references -------------------------------------------------------------------
    def reference(self, i: int) -> Reference:
        """Row ``i`` of the table as a Reference (made once, then shared)."""
        r = self._refs.get(i)
        if r is None:
            p, v, a, y = self.ref_p[i], self.ref_v[i], self.ref_a[i], self.ref_yaw[i]
            r = Reference.trusted(None if np.isnan(p[0]) else p.copy(), None if np.isnan(v[0]) else v.copy(),
                                  None if np.isnan(a[0]) else a.copy(), None if np.isnan(y) else float(y))
            self._refs[i] = r
        return r

    def attitude(self, k: int) -> Optional[tuple]:
        a = self.att[k]
        return None if np.isnan(a[0]) else tuple(float(x) for x in a)

    def check(self) -> None:
        """Raise ValueError if the arrays do not fit together."""
        m, e, r = len(self), self.ev_t.shape[0], self.ref_p.shape[0]
        shapes = {"ref_v": (self.ref_v, (r, 3)), "ref_a": (self.ref_a, (r, 3)), "ref_yaw": (self.ref_yaw, (r,)),
                  "p": (self.p, (m, 3)), "v": (self.v, (m, 3)), "att": (self.att, (m, 6)), "ref": (self.ref, (m,)),
                  "ev_ref": (self.ev_ref, (e,)), "ev_before": (self.ev_before, (e,)), "ev_x": (self.ev_x, (e, 6))}
        for name, (a, shape) in shapes.items():
            if a.shape != shape:
                raise ValueError(f"CallLog.{name} has shape {a.shape}, expected {shape}")
        for name, idx, lo in (("ref", self.ref, 0), ("ev_ref", self.ev_ref, COAST_REF)):
            if idx.size and (idx.min() < lo or idx.max() >= r):
                raise ValueError(f"CallLog.{name} points outside the reference table")
        pos = self.ev_before
        if pos.size and (np.any(np.diff(pos) < 0) or pos.min() < 0 or pos.max() > m):
            raise ValueError(f"CallLog.ev_before must be non-decreasing sample indices in 0..{m}")

    # -- the list form ------------------------------------------------------------------
    @classmethod
    def from_calls(cls, calls) -> "CallLog":
        """From ``Engine.run`` items (None: a restart).  References are tabled by identity."""
        rec = CallRecorder()
        for c in calls:
            if c is None:
                rec.restart()
            elif not isinstance(c[0], str):  # a sample (t, p, v, ref, attitude): most calls
                rec.step(*c)
            elif c[0] == COAST:
                rec.coast(c[1], c[2], c[3])
            elif c[0] == FORWARDED:
                rec.forwarded(c[1], c[2] if len(c) > 2 else None)
            else:
                rec.step(*c)
        return rec.log()

    @classmethod
    def _from_columns(cls, rec: "CallRecorder") -> "CallLog":
        samples, seq, ev_t, ev_obj, ev_before = rec.samples, rec.seq, rec.ev_t, rec.ev_obj, rec.ev_before
        # the table in order of first appearance (a dict keeps its keys' first insertion)
        first = {id(r): r for r in seq}
        pos = {k: i for i, k in enumerate(first)}
        rows = list(first.values())
        no_att = _NAN6
        att = [no_att if a is None else a[:6] for a in map(itemgetter(4), samples)]
        nan3 = _NAN3
        m = len(samples)
        log = cls(np.array([nan3 if r.position is None else r.position for r in rows], dtype=float).reshape(-1, 3),
                  np.array([nan3 if r.velocity is None else r.velocity for r in rows], dtype=float).reshape(-1, 3),
                  np.array([nan3 if r.acceleration is None else r.acceleration for r in rows],
                           dtype=float).reshape(-1, 3),
                  np.array([np.nan if r.yaw is None else float(r.yaw) for r in rows]),
                  np.array(list(map(itemgetter(0), samples)), dtype=float),
                  # the samples' 3- and 6-tuples flattened into one float array each: the
                  # same float64 values as np.array of the tuples, in half the time
                  _flat(map(itemgetter(1), samples), m, 3),
                  _flat(map(itemgetter(2), samples), m, 3),
                  _flat(att, m, 6),
                  np.array(list(map(pos.__getitem__, map(id, map(itemgetter(3), samples)))), dtype=np.int64),
                  np.array(ev_t, dtype=float),
                  np.array([RESTART if r is None else COAST_REF if r is COAST else pos[id(r)] for r in ev_obj],
                           dtype=np.int64),
                  np.array(ev_before, dtype=np.int64))
        for i, x in rec.ev_x.items():
            log.ev_x[i] = x
        log._refs = {i: r for i, r in enumerate(rows)}
        return log

    def to_calls(self) -> list:
        """The list form: what ``Engine.run`` takes (None for a restart)."""
        out: list = []
        e, ne = 0, self.ev_t.shape[0]
        for k in range(len(self) + 1):
            while e < ne and self.ev_before[e] == k:
                i, te = int(self.ev_ref[e]), self.ev_t[e]
                if i == COAST_REF:
                    x = self.ev_x[e]
                    out.append((COAST, float(te), tuple(float(c) for c in x[:3]), tuple(float(c) for c in x[3:])))
                else:
                    out.append(None if i == RESTART else
                               (FORWARDED, self.reference(i), None if np.isnan(te) else float(te)))
                e += 1
            if k < len(self):
                out.append((float(self.t[k]), tuple(float(x) for x in self.p[k]),
                            tuple(float(x) for x in self.v[k]), self.reference(int(self.ref[k])), self.attitude(k)))
        return out


class CallRecorder:
    """The engine's calls recorded as they are made, with the engine's signatures
    (``step``, ``forwarded``, ``restart``, ``coast``): ``log()`` is the CallLog that
    ``from_calls`` makes of the same calls in list form.  A replay's guard pass records
    into one (``replay/run.py``), so its 100,000 and more calls are never a list of items
    to sort again."""

    __slots__ = ("samples", "seq", "ev_t", "ev_obj", "ev_before", "ev_x")

    def __init__(self):
        self.samples: list = []  # (t, p, v, ref, attitude), in call order
        self.seq: list = []  # the reference of each sample and each report, in call order
        self.ev_t: list = []  # the other calls: the time sent (NaN: None), a coast's t
        self.ev_obj: list = []  # ... the report's reference, None for a restart, COAST
        self.ev_before: list = []  # ... the samples before it
        self.ev_x: dict = {}  # call index -> a coast's [p; v]

    def __len__(self) -> int:
        """The calls recorded."""
        return len(self.samples) + len(self.ev_t)

    def step(self, t, p, v, ref, attitude=None) -> None:
        self.samples.append((t, p, v, ref, attitude))
        self.seq.append(ref)

    def forwarded(self, ref, t=None) -> None:
        self.ev_t.append(math.nan if t is None else float(t))
        self.ev_obj.append(ref)
        self.ev_before.append(len(self.samples))
        self.seq.append(ref)

    def restart(self) -> None:
        self.ev_t.append(math.nan)
        self.ev_obj.append(None)
        self.ev_before.append(len(self.samples))

    def coast(self, t, p, v) -> None:
        self.ev_x[len(self.ev_t)] = (*p, *v)
        self.ev_t.append(float(t))
        self.ev_obj.append(COAST)
        self.ev_before.append(len(self.samples))

    def log(self) -> CallLog:
        return CallLog._from_columns(self)


def _flat(rows, m: int, n: int) -> np.ndarray:
    """``m`` rows of ``n`` numbers each as an (m, n) float array (a row of another length
    raises ValueError, as np.array of ragged rows does)."""
    rows = list(rows)
    if any(map(n.__ne__, map(len, rows))):
        raise ValueError(f"rows of {n} expected")
    return np.fromiter(chain.from_iterable(rows), float, m * n).reshape(m, n)


def in_force_or(fwd, gcs):
    """The setpoint in force at the vehicle over a step: the last one reported sent, or,
    until the first report, the GCS's own (a Reference, or a row of the batch path's
    table)."""
    return gcs if fwd is None else fwd


def take(events: list, t_mid: float, fwd, horizon: float = math.inf):
    """The setpoint in force over a step whose middle is ``t_mid``: the last reported of
    those sent up to then (reports come in the order the setpoints were sent), and the
    rest of the queue -- less any stamped more than ``horizon`` after ``t_mid``.  The
    guard stamps a setpoint with its estimate of the vehicle's time as it sends it, never
    seconds ahead of the telemetry it has; a stamp that far ahead is from a clock that
    went back under it (a reboot, a log edited), and would stay queued, and be scanned
    at every step, for ever."""
    keep = []
    late = t_mid + horizon
    for te, f in events:
        if te <= t_mid:
            fwd = f
        elif te <= late:
            keep.append((te, f))
    return fwd, keep
