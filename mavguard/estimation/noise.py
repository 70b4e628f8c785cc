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
values; the guard uses s_hat (1 + 3 * 1.2533 / sqrt(N)), three standard errors above, and
never less than the configured noise.  The estimate is updated every ``every`` seconds of
vehicle time, the first as soon as ``min_count`` values are in (31 samples; the engine
gives no verdict before it, ``Detector.ready``).
"""

from __future__ import annotations

import math
from collections import deque
from typing import Optional

import numpy as np

MEDIAN_ABS_NORMAL = 0.6744897501960817  # median of |N(0, 1)|
MEDIAN_SE = 1.2533141373155003  # sqrt(pi / 2): the median's standard error, in s / sqrt(N)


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
        self.sigma_p = 0.0
        self.sigma_v = 0.0
        self.estimated = False  # an estimate is in use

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
        """Recompute at ``t`` (when ``due``); True when the estimate is in use."""
        self.next_t = t + self.every
        n = len(self.d_p)
        if n < self.min_count:
            return False
        k = 1.0 + 3.0 * MEDIAN_SE / math.sqrt(n)
        self.sigma_p = k * float(np.median(np.fromiter(self.d_p, float, n))) / MEDIAN_ABS_NORMAL
        self.sigma_v = k * float(np.median(np.fromiter(self.d_v, float, len(self.d_v)))) / MEDIAN_ABS_NORMAL
        self.estimated = True
        return True
