"""Detection logic (Pan et al., Section 3.3, Eq. 27-28), made robust.

Eq. 28 as printed:
    flag 0  |e_p| <= eps                                  safe
    flag 1  |e_p| >  eps, |x_tilde| <= eps                under attack
    flag 2  |e_p| >  eps, |x_tilde| >  eps, r <= 0        under AUD
    flag 3  |e_p| >  eps, |x_tilde| >  eps, r >  0        under AUD and attack

Two defects, both fixed here (docs/theory.md, section 6):

1. It reads "tracking error without UIO error" as an attack, so a small AUD inside
   its bounds that acts along the input channel (x_tilde stays small) is flagged
   as an attack, and so is the first moments of any AUD (x_tilde rises slower than
   e_p).  The interval observer's residual r is the evidence that separates an
   attack from a bounded AUD, so the attack decision is made on r alone.
2. With compensation cancelling the attack, e_p returns below eps while the attack
   goes on, and Eq. 28 says "safe".  r keeps the evidence: the interval observer
   predicts the vehicle's motion from the setpoint the guard forwarded, and the
   attacker's offset keeps the vehicle from obeying it.  (The RAO's F_hat is not
   used as evidence: it also absorbs the AUD's component along B.)
3. A tracking error alone is not an AUD.  When the GCS's setpoints pause (a stalled
   GCS, a lossy radio) the vehicle holds the last one, velocity feed-forward and
   all, and drifts off it; when they resume the reference jumps.  The vehicle did
   what it was told, yet |e_p| exceeds eps for as long as that lasts.  An AUD along
   B is a force the vehicle did not command, and F_hat sees it (it absorbs it, see
   2.); the tracking-error rule therefore also needs |F_hat| above f, the force
   that can hold e_p at eps/2 against the position loop: f = kp_min eps / 2
   (steady state of e_p'' = -kp e_p - kv e_p' + d).

Verdict per sample:
    attack   = r > 0, persistent
    aud      = |x_tilde_p| > eps_x persistent, or |e_p| > eps and |F_hat| > f
               persistent without attack
    flag     = 3 if attack and aud, 1 if attack, 2 if aud, 0 otherwise
    compensated = attack and the guard is compensating and |e_p| <= eps

Persistence (hysteresis): a condition must hold for ``t_on`` seconds of vehicle
time to become true and be absent for ``t_off`` seconds to become false, so one
noisy sample cannot flip the verdict.

Noise: e_p, x_tilde_p and F_hat (vectors) are low-pass filtered (time constant ``tau``)
before their norms meet the thresholds.  A first-order filter sampled every dt,
k = 1 - exp(-dt / tau), leaves white noise of std s with std s sqrt(k / (2 - k)); the
norm of three such axes stays below 5 sqrt(3) of that with overwhelming
probability, so each threshold in use is
    max(eps, 5 sqrt(3) s sqrt(k / (2 - k)))
with s the position noise of the telemetry (x_tilde_p carries the position noise
almost unfiltered: the UIO's position estimate is a slow complementary filter).
``thresholds`` reports the values in force.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .linalg import columns

SAFE, ATTACK, AUD, AUD_AND_ATTACK = 0, 1, 2, 3
FLAG_NAMES = {SAFE: "safe", ATTACK: "under attack", AUD: "under AUD",
              AUD_AND_ATTACK: "under AUD and attack"}


class Persistent:
    """A boolean that turns on after ``t_on`` s of evidence and off after ``t_off`` s without."""

    def __init__(self, t_on: float, t_off: float):
        self.t_on, self.t_off = float(t_on), float(t_off)
        self.state = False
        self._since = 0.0

    def reset(self) -> None:
        self.state = False
        self._since = 0.0

    def update(self, dt: float, evidence: bool) -> bool:
        if evidence == self.state:
            self._since = 0.0
        else:
            self._since += dt
            if self._since >= (self.t_on if evidence else self.t_off) - 1e-9:
                self.state = evidence
                self._since = 0.0
        return self.state


@dataclass
class DetectorConfig:
    eps: float = 0.05  # |e_p| threshold [m] (the paper's epsilon)
    eps_x: float = 0.05  # |x_tilde_p| threshold [m]
    r_threshold: float = 0.0  # r > this is attack evidence
    tau: float = 0.05  # low-pass time constant on |e_p| and |x_tilde| [s]
    t_on: float = 0.06  # persistence to raise a condition [s]
    t_off: float = 0.5  # persistence to clear it [s]
    warmup: float = 1.0  # no verdict during the first seconds after a (re)start [s]
    # |F_hat| that makes a tracking error an AUD [m/s^2]; None: kp_min * eps / 2
    # (the engine knows kp), 0 without a model
    f_eps: float | None = None


def noise_threshold(eps: float, sigma: float, dt: float, tau: float) -> float:
    """The threshold actually used for a filtered 3-vector norm (see the module doc)."""
    if sigma <= 0:
        return eps
    k = 1.0 - math.exp(-dt / tau) if tau > 0 else 1.0
    return max(eps, 5.0 * math.sqrt(3.0) * sigma * math.sqrt(k / (2.0 - k)))


class Detector:
    """``update(dt, e_p, x_tilde, r, compensating, F_hat)`` -> flag; keeps the evidence.

    ``kp_min``: the smallest position gain of the vehicle model, for the default
    F_hat threshold (module doc, 3.).  ``F_hat`` None in ``update``: no force
    condition on the tracking-error rule (the paper's Eq. 28 reading).

    A sample is two parts, so that the engine's batch path runs the same code:
    ``conditions`` (the low-pass filters and the thresholds, on one sample or on rows
    of samples) and ``decide`` (the warm-up, the persistence and the verdict: a state
    machine, one sample at a time).  ``update`` is the two for one sample; ``run``
    for a sequence.
    """

    def __init__(self, config: DetectorConfig | None = None, sigma_p: float = 0.0, rate: float = 50.0,
                 kp_min: float | None = None):
        self.cfg = config or DetectorConfig()
        self._rate, self._kp_min = rate, kp_min
        self.set_noise(sigma_p)
        # False while the noise the thresholds need is not known yet (the engine estimates
        # it from the telemetry, section 14): no verdict until it is
        self.ready = True
        # the batch path's record, per sample, of "attack evidence or flag" after it (None: off)
        self.trace: list | None = None
        c = self.cfg
        self._attack = Persistent(c.t_on, c.t_off)
        self._uio = Persistent(c.t_on, c.t_off)
        self._track = Persistent(c.t_on, c.t_off)
        self._gains: dict = {}
        self.reset()

    def set_noise(self, sigma_p: float, f_noise: float = 0.0) -> None:
        """The thresholds for position noise ``sigma_p`` (the module doc, Noise): at
        construction, and again when the engine's estimate of the noise changes.
        ``f_noise``: what the telemetry's noise alone puts into the filtered |F_hat|
        (the engine's ``noise_f``, docs/theory.md 7, "F_hat's noise"): the force
        threshold f is never below it, since a force the noise can fake is no evidence
        of an AUD."""
        c, rate, kp_min = self.cfg, self._rate, self._kp_min
        eps = noise_threshold(c.eps, sigma_p, 1.0 / rate, c.tau)
        if c.f_eps is not None:
            f = float(c.f_eps)
        else:
            f = 0.5 * float(kp_min) * eps if kp_min is not None else 0.0
        f = max(f, float(f_noise))
        self.thresholds = {"eps": eps,
                           "eps_x": noise_threshold(c.eps_x, sigma_p, 1.0 / rate, c.tau),
                           "r": c.r_threshold, "f": f}

    def reset(self) -> None:
        self._attack.reset()
        self._uio.reset()
        self._track.reset()
        self.ep_f = 0.0
        self.xt_f = 0.0
        self.fh_f = 0.0
        self._y = [0.0] * 9  # the filtered e_p, x_tilde_p, F_hat
        self.flag = SAFE
        self.compensated = False
        self.attack = False
        self.aud = False
        self.elapsed = 0.0
        self.evidence = False

    @property
    def armed(self) -> bool:
        """Past the warm-up: verdicts (and compensation) may start."""
        return self.ready and self.elapsed >= self.cfg.warmup - 1e-9

    def _filter_gains(self, dt: float, rows: bool) -> tuple:
        """k = 1 - exp(-dt / tau), a = 1 - k, and for rows the block weights of ``ema``."""
        hit = self._gains.get(dt)
        if hit is None or (rows and hit[2] is None):
            c = self.cfg
            k = 1.0 - math.exp(-dt / c.tau) if c.tau > 0 else 1.0
            hit = (k, 1.0 - k) + (ema_weights(k, EMA_BLOCK) if rows else (None, None))
            if len(self._gains) > 64:
                self._gains.clear()
            self._gains[dt] = hit
        return hit

    def filtered(self, dt: float, e_p, x_tilde, F_hat=None) -> tuple:
        """The low-pass of e_p, x_tilde_p and F_hat (the module doc, Noise) over one sample
        (1-D arrays) or rows of samples every ``dt``: the norms |e_p_f|, |x_tilde_p_f| and
        |F_hat_f| (None without F_hat), floats or arrays of m."""
        rows = e_p.ndim > 1
        c = 6 if F_hat is None else 9
        if rows:
            xt = x_tilde[:, :3]
            x = np.concatenate((e_p, xt) if F_hat is None else (e_p, xt, F_hat), axis=1)
            y = ema(x, np.array(self._y[:c]), *self._filter_gains(dt, True))
            self._y[:c] = y[-1].tolist()
        else:
            x = e_p.tolist() + x_tilde.tolist()[:3] + ([] if F_hat is None else F_hat.tolist())
            y = self._y[:c] = ema(x, self._y[:c], *(self._gains.get(dt) or self._filter_gains(dt, False)))
        xp, f = columns(y)
        ep_f = xp.sqrt(f[0] * f[0] + f[1] * f[1] + f[2] * f[2])
        xt_f = xp.sqrt(f[3] * f[3] + f[4] * f[4] + f[5] * f[5])
        fh_f = xp.sqrt(f[6] * f[6] + f[7] * f[7] + f[8] * f[8]) if c == 9 else None
        if rows:
            self.ep_f, self.xt_f = float(ep_f[-1]), float(xt_f[-1])
            self.fh_f = self.fh_f if fh_f is None else float(fh_f[-1])
        else:
            self.ep_f, self.xt_f = ep_f, xt_f
            self.fh_f = self.fh_f if fh_f is None else fh_f
        return ep_f, xt_f, fh_f

    def conditions(self, dt: float, e_p, x_tilde, r, F_hat=None) -> tuple:
        """``filtered`` and the thresholds: per sample (bools, or lists for rows) the
        attack evidence (r above its threshold), the UIO condition (|x_tilde_p| above
        eps_x), the tracking condition (|e_p| above eps, and |F_hat| above f when F_hat
        is given) and the compensated condition (|e_p| within eps)."""
        th = self.thresholds
        ep, xt, fh = self.filtered(dt, e_p, x_tilde, F_hat)
        track = ep > th["eps"]
        if F_hat is not None:
            track = track & (fh > th["f"])
        if isinstance(ep, float):
            return r > th["r"], xt > th["eps_x"], track, ep <= th["eps"]
        return (r > th["r"]).tolist(), (xt > th["eps_x"]).tolist(), track.tolist(), (ep <= th["eps"]).tolist()

    def decide(self, dt: float, evidence: bool, uio: bool, track: bool, near: bool, compensating: bool) -> int:
        """One sample's verdict from its conditions (``conditions``): the warm-up, the
        persistence of each condition, the flag, and ``compensated``."""
        self.elapsed += dt
        if self.elapsed < self.cfg.warmup - 1e-9 or not self.ready:  # not armed
            if self.trace is not None:
                self.trace.append(self.evidence or self.attack)
            return self.flag
        self.evidence = evidence
        self.attack = self._attack.update(dt, evidence)
        uio = self._uio.update(dt, uio)
        track = self._track.update(dt, track)
        self.aud = uio or (track and not self.attack)
        if self.attack:
            self.flag = AUD_AND_ATTACK if uio else ATTACK
        else:
            self.flag = AUD if self.aud else SAFE
        self.compensated = bool(self.attack and compensating and near)
        if self.trace is not None:
            self.trace.append(self.evidence or self.attack)
        return self.flag

    def update(self, dt: float, e_p, x_tilde, r: float, compensating: bool, F_hat=None) -> int:
        """One sample: ``conditions`` and ``decide``."""
        a = np.asarray
        return self.decide(dt, *self.conditions(dt, a(e_p, float), a(x_tilde, float), float(r),
                                                None if F_hat is None else a(F_hat, float)), compensating)

    def run(self, dt: float, e_p, x_tilde, r, F_hat=None, compensating=False) -> list:
        """``update`` for rows of samples every ``dt`` (the same filters on the rows, the
        same decisions in order): the flags."""
        a = np.asarray
        ev, uio, track, near = self.conditions(dt, a(e_p, float), a(x_tilde, float), a(r, float),
                                               None if F_hat is None else a(F_hat, float))
        return [self.decide(dt, *c, compensating) for c in zip(ev, uio, track, near)]


EMA_BLOCK = 64


def ema_weights(k: float, block: int) -> tuple:
    """The closed form of y_j = (1 - k) y_j-1 + k x_j over a block of ``block`` samples:
    y_j = a^j y_0 + sum_i<=j k a^(j-i) x_i (a = 1 - k), as the weights W (lower
    triangular, W_ji = k a^(j-i)) and P (P_j = a^j), j, i = 1..block."""
    a = 1.0 - k
    j = np.arange(block, dtype=float)
    d = j[:, None] - j[None, :]
    W = np.where(d >= 0, k * a ** np.maximum(d, 0.0), 0.0)
    return W, a ** (j + 1.0)


def ema(x: np.ndarray, y0: np.ndarray, k: float, a: float, W, P) -> np.ndarray:
    """The first-order low-pass y_j = y_j-1 + k (x_j - y_j-1) = a y_j-1 + k x_j (a = 1 - k)
    from y0: one step for one sample (x and y0 lists of floats), or rows block by block
    in the closed form (``ema_weights``)."""
    if isinstance(x, list):
        return [y + k * (v - y) for v, y in zip(x, y0)]
    b = P.shape[0]
    m = x.shape[0]
    out = np.empty_like(x)
    y = y0
    for s in range(0, m, b):
        n = min(b, m - s)
        out[s:s + n] = W[:n, :n] @ x[s:s + n] + P[:n, None] * y
        y = out[s + n - 1]
    return out
