"""The telemetry's noise, estimated from the telemetry (docs/theory.md, section 14).

A user need not know how noisy LOCAL_POSITION_NED is.  Three consecutive samples
(t1, x1), (t2, x2), (t3, x3) with steps h1 = t2 - t1, h2 = t3 - t2 give the second
divided difference

    d = ((x3 - x2) / h2 - (x2 - x1) / h1) / sqrt(1/h1^2 + (1/h1 + 1/h2)^2 + 1/h2^2)

which for white noise of std s on x has std exactly s, while the motion contributes only
x'' (h1 + h2) / (2 sqrt(...)) ~ 1.6e-4 x'' at 50 Hz (1.6 mm for a 10 m/s^2 maneuver on
the position, 0.03 m/s for a 200 m/s^3 jerk on the velocity).  The median of |d| over
the last ``window`` seconds, all three axes, is robust to the maneuvers that do show:

    s_hat = median |d| / 0.6745

(0.6745: the median of |N(0, 1)|).  Its standard error is about 1.2533 s / sqrt(N) for N
values; the window's bound is s_hat (1 + 3 c), c = 1.2533 / sqrt(N), three standard errors
above.  The estimate is updated every ``every`` seconds of vehicle time, the first as soon
as ``min_count`` values are in (31 samples; the engine gives no verdict before it,
``Detector.ready``).

**The value in force** (``held``; the engine takes max(configured, held)) changes only when
the estimate has moved (section 14): it is anchored at an estimate (s0, N0) as

    held = s0 (1 + 3 c0) (1 + K c0),    c0 = 1.2533 / sqrt(N0),  K = 3 sqrt(2)

and kept while an update finds the same N and |s_hat - s0| <= K c0 s0 (two estimates of
one noise from disjoint windows differ by sqrt(2) c s: K is three standard errors of
that difference).  Inside the band s_hat (1 + 3 c) <= held: the held value bounds the
noise at every update at least as surely as the window's bound it replaces.  Outside it
(a rise or a fall), or while the window fills (N grows), the update anchors anew at once.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Optional

import numpy as np

MEDIAN_ABS_NORMAL = 0.6744897501960817  # median of |N(0, 1)|
MEDIAN_SE = 1.2533141373155003  # sqrt(pi / 2): the median's standard error, in s / sqrt(N)
BOUND_SE = 3.0  # the window's bound: this many standard errors above the estimate
HOLD_SE = 3.0 * math.sqrt(2.0)  # the hold's band: three standard errors of two estimates' difference


def window_bound(s: float, n: int) -> float:
    """The window's bound on the noise: s_hat (1 + 3 c), c = 1.2533 / sqrt(N)."""
    return s * (1.0 + BOUND_SE * MEDIAN_SE / math.sqrt(n))


def hold(anchor: Optional[tuple], s: float, n: int) -> tuple:
    """The anchor (s0, N0) in force after an update that estimates ``s`` (s_hat) from ``n``
    values (the module doc): ``anchor`` itself while N is unchanged and s_hat within
    K c0 s0 of s0, else (s, n)."""
    if anchor is not None:
        s0, n0 = anchor
        if n == n0 and abs(s - s0) <= HOLD_SE * MEDIAN_SE / math.sqrt(n0) * s0:
            return anchor
    return (s, n)


def held_value(anchor: tuple) -> float:
    """The noise in force of an anchor: s0 (1 + 3 c0) (1 + K c0), the window's bound of the
    largest estimate the band holds."""
    s0, n0 = anchor
    return window_bound(s0, n0) * (1.0 + HOLD_SE * MEDIAN_SE / math.sqrt(n0))


def median(a: np.ndarray) -> float:
    """``float(np.median(a))`` of a non-empty 1-D array, bit for bit (the order statistics
    by one partition, the middle two averaged as np.median averages them, NaN if any
    value is NaN), without np.median's generic machinery: a third of its cost on the
    noise estimate's windows, which the batch path takes twice a second of flight."""
    n = a.shape[0]
    k = n // 2
    if n % 2:
        q = np.partition(a, (k, n - 1))
        mid = q[k]
    else:
        q = np.partition(a, (k - 1, k, n - 1))
        mid = (q[k - 1] + q[k]) / 2.0
    return float(mid) if q[n - 1] == q[n - 1] else math.nan  # NaNs sort last


def second_differences(T: np.ndarray, X: np.ndarray) -> np.ndarray:
    """d of the module doc for each interior sample of rows (T: m, X: m x k): (m - 2) x k."""
    h1 = (T[1:-1] - T[:-2])[:, None]
    h2 = (T[2:] - T[1:-1])[:, None]
    norm = np.sqrt(1.0 / (h1 * h1) + (1.0 / h1 + 1.0 / h2) ** 2 + 1.0 / (h2 * h2))
    return ((X[2:] - X[1:-1]) / h2 - (X[1:-1] - X[:-2]) / h1) / norm


class NoiseEstimate:
    """The position and velocity noise of the telemetry, from its second differences."""

    def __init__(self, rate: float, window: float = 10.0, every: float = 1.0, min_count: int = 90):
        n = max(int(round(window * rate)) * 3, min_count)
        self.d_p: deque = deque(maxlen=n)
        self.d_v: deque = deque(maxlen=n)
        self.every = float(every)
        self.min_count = int(min_count)
        self.next_t: Optional[float] = None
        self._last: list = []  # the last two (t, x)
        self.sigma_p = 0.0  # the last window's bound (the module doc)
        self.sigma_v = 0.0
        self.estimated = False  # an estimate is in use
        self.anchor: tuple = (None, None)  # (s0, N0) of the position and the velocity noise
        self.held = (0.0, 0.0)  # the noise in force (the module doc), once estimated

    def forget_samples(self) -> None:
        """A restart: the next difference starts from new samples (the values stay)."""
        self._last = []

    def push(self, t: float, x: np.ndarray) -> None:
        """One sample x = [p; v] at t."""
        last = self._last
        if len(last) == 2:
            (t1, x1), (t2, x2) = last
            h1, h2 = t2 - t1, t - t2
            if h1 > 0 and h2 > 0:
                norm = math.sqrt(1.0 / (h1 * h1) + (1.0 / h1 + 1.0 / h2) ** 2 + 1.0 / (h2 * h2))
                d = np.abs(((x - x2) / h2 - (x2 - x1) / h1) / norm)
                self.d_p.extend(d[:3].tolist())
                self.d_v.extend(d[3:].tolist())
            last.pop(0)
        last.append((t, x))
        if self.next_t is None:
            self.next_t = t + self.every

    def push_rows(self, T: np.ndarray, X: np.ndarray) -> None:
        """``push`` for rows of samples (m, and m x 6), in order."""
        m = T.shape[0]
        if m == 0:
            return
        last = self._last
        Tf = np.concatenate([[s[0] for s in last], T]) if last else T
        Xf = np.vstack([np.vstack([s[1] for s in last]), X]) if last else X
        if Tf.shape[0] >= 3:
            good = (np.diff(Tf)[:-1] > 0) & (np.diff(Tf)[1:] > 0)
            D = np.abs(second_differences(Tf, Xf))[good]
            self.d_p.extend(D[:, :3].ravel().tolist())
            self.d_v.extend(D[:, 3:].ravel().tolist())
        self._last = [(float(Tf[i]), Xf[i]) for i in range(max(0, Tf.shape[0] - 2), Tf.shape[0])]
        if self.next_t is None:
            self.next_t = float(T[0]) + self.every

    def due(self, t: float) -> bool:
        """An update is due: every ``every`` s, and before the first estimate as soon as
        ``min_count`` values are in."""
        if not self.estimated and len(self.d_p) >= self.min_count:
            return True
        return self.next_t is not None and t >= self.next_t - 1e-9

    def update(self, t: float) -> bool:
        """Recompute at ``t`` (when ``due``); True when the value in force (``held``)
        changed: the first estimate, or the rule of the module doc anchored anew."""
        self.next_t = t + self.every
        n = len(self.d_p)
        if n < self.min_count:
            return False
        s_p = median(np.fromiter(self.d_p, float, n)) / MEDIAN_ABS_NORMAL
        s_v = median(np.fromiter(self.d_v, float, n)) / MEDIAN_ABS_NORMAL
        return self._estimate(s_p, s_v, n)

    def _estimate(self, s_p: float, s_v: float, n: int) -> bool:
        self.sigma_p, self.sigma_v = window_bound(s_p, n), window_bound(s_v, n)
        self.estimated = True
        a_p, a_v = hold(self.anchor[0], s_p, n), hold(self.anchor[1], s_v, n)
        if (a_p, a_v) == self.anchor:
            return False
        self.anchor = (a_p, a_v)
        self.held = (held_value(a_p), held_value(a_v))
        return True

    # -- the batch path: the pushes and updates of rows, planned, then made -------------
    _STATE = ("next_t", "sigma_p", "sigma_v", "estimated", "anchor", "held")

    def scan(self, T: np.ndarray, X: np.ndarray) -> tuple:
        """What ``push`` and ``due``/``update`` would do on each of the rows (T: m,
        increasing; X: m x 6), without doing it: (r, plan), r the rows up to the first
        update that changes ``held``, that row included (m if none does), and the plan
        ``commit`` makes (the estimate depends on the samples alone, so the batch path
        runs through the updates that leave the value in force as it is)."""
        m = T.shape[0]
        last, L = self._last, len(self._last)
        Tf = np.concatenate([[q[0] for q in last], T]) if last else T
        Xf = np.vstack([np.vstack([q[1] for q in last]), X]) if last else X
        if Tf.shape[0] >= 3:
            dT = np.diff(Tf)
            good = (dT[:-1] > 0) & (dT[1:] > 0)
            D = np.abs(second_differences(Tf, Xf))[good]
            # the good rows pushed once row i is in: those of the samples Tf[2..i + L]
            upto = np.concatenate([np.zeros(max(0, 2 - L), np.int64), np.cumsum(good)])[:m]
        else:
            D, upto = np.zeros((0, 6)), np.zeros(m, np.int64)
        n0, cap = len(self.d_p), self.d_p.maxlen
        ests, saved, nt = self.estimated, {}, self.next_t
        if nt is None:
            nt = float(T[0]) + self.every
        updates, cols = [], None
        r, i = m, 0
        while i < m:
            i = int(np.searchsorted(T, nt - 1e-9, "left"))  # the first at or past the time...
            if not ests:  # ...or, before the first estimate, where min_count values are in
                full = np.nonzero(n0 + 3 * upto >= self.min_count)[0]
                if full.size:
                    i = min(i, int(full[0]))
            if i >= m:
                break
            nt = float(T[i]) + self.every
            total = n0 + 3 * int(upto[i])
            n = min(cap, total)
            if n < self.min_count:
                updates.append((i, {"next_t": nt}, False))
                i += 1
                continue
            if cols is None:
                cols = [np.concatenate([np.fromiter(dq, float, n0), D[:, a:a + 3].ravel()])
                        for dq, a in ((self.d_p, 0), (self.d_v, 3))]
            s_p = median(cols[0][total - n:total]) / MEDIAN_ABS_NORMAL
            s_v = median(cols[1][total - n:total]) / MEDIAN_ABS_NORMAL
            if not saved:
                saved = {k: getattr(self, k) for k in self._STATE}
            changed = self._estimate(s_p, s_v, n)
            self.next_t, ests = nt, True
            updates.append((i, {k: getattr(self, k) for k in self._STATE}, changed))
            if changed:
                r = i + 1
                break
            i += 1
        self.__dict__.update(saved)  # nothing made yet
        return r, (T, X, updates)

    def commit(self, plan: tuple, r: int) -> bool:
        """Make the pushes of a ``scan``'s first ``r`` rows and its updates among them;
        True when the last of them changed ``held`` (its row the last: set it in force)."""
        T, X, updates = plan
        self.push_rows(T[:r], X[:r])
        changed = False
        for i, state, changed in updates:
            if i >= r:
                return False
            self.__dict__.update(state)
        return changed
