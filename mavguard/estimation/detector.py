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

    def run(self, dt: float, evidence) -> list:
        """``update`` for a sequence of evidence sampled every ``dt``: the states after
        each sample.  Works through the runs of equal evidence, not sample by sample."""
        out = []
        n = len(evidence)
        k = 0
        while k < n:
            e = bool(evidence[k])
            j = k
            while j < n and bool(evidence[j]) == e:
                j += 1
            if e == self.state:
                self._since = 0.0
                out.extend([self.state] * (j - k))
            else:
                need = self.t_on if e else self.t_off
                for _ in range(k, j):
                    self._since += dt
                    if self._since >= need - 1e-9:
                        self.state = e
                        self._since = 0.0
                    out.append(self.state)
            k = j
        return out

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
    """

    def __init__(self, config: DetectorConfig | None = None, sigma_p: float = 0.0, rate: float = 50.0,
                 kp_min: float | None = None):
        self.cfg = config or DetectorConfig()
        c = self.cfg
        eps = noise_threshold(c.eps, sigma_p, 1.0 / rate, c.tau)
        if c.f_eps is not None:
            f = float(c.f_eps)
        else:
            f = 0.5 * float(kp_min) * eps if kp_min is not None else 0.0
        self.thresholds = {"eps": eps,
                           "eps_x": noise_threshold(c.eps_x, sigma_p, 1.0 / rate, c.tau),
                           "r": c.r_threshold, "f": f}
        c = self.cfg
        self._attack = Persistent(c.t_on, c.t_off)
        self._uio = Persistent(c.t_on, c.t_off)
        self._track = Persistent(c.t_on, c.t_off)
        self.reset()

    def reset(self) -> None:
        self._attack.reset()
        self._uio.reset()
        self._track.reset()
        self.ep_f = 0.0
        self.xt_f = 0.0
        self.fh_f = 0.0
        self._ep = [0.0, 0.0, 0.0]
        self._xt = [0.0, 0.0, 0.0]
        self._fh = [0.0, 0.0, 0.0]
        self.flag = SAFE
        self.compensated = False
        self.attack = False
        self.aud = False
        self.elapsed = 0.0
        self.evidence = False

    @property
    def armed(self) -> bool:
        """Past the warm-up: verdicts (and compensation) may start."""
        return self.elapsed >= self.cfg.warmup - 1e-9

    def update_many(self, dt: float, e_p, x_tilde, r, F_hat=None):
        """``update`` for N samples every ``dt`` seconds (the engine's linear path).
        Requires ``armed``.  Returns per sample: the flags, the attack evidence (r above
        its threshold), the attack condition and the filtered |e_p|; ``compensated`` is
        left to the caller, which knows when compensation ran."""
        import numpy as np

        c = self.cfg
        n = len(r)
        k = 1.0 - math.exp(-dt / c.tau) if c.tau > 0 else 1.0
        a = 1.0 - k
        ep = _ema(np.asarray(e_p, dtype=float), np.array(self._ep), a, k)
        xt = _ema(np.asarray(x_tilde, dtype=float)[:, :3], np.array(self._xt), a, k)
        ep_n = np.sqrt((ep * ep).sum(axis=1))
        xt_n = np.sqrt((xt * xt).sum(axis=1))
        th = self.thresholds
        ev = np.asarray(r) > th["r"]
        att = self._attack.run(dt, ev)
        uio = self._uio.run(dt, xt_n > th["eps_x"])
        off_track = ep_n > th["eps"]
        if F_hat is not None:
            fh = _ema(np.asarray(F_hat, dtype=float), np.array(self._fh), a, k)
            fh_n = np.sqrt((fh * fh).sum(axis=1))
            off_track &= fh_n > th["f"]
            self._fh, self.fh_f = fh[-1].tolist(), float(fh_n[-1])
        track = self._track.run(dt, off_track)
        flags = [(AUD_AND_ATTACK if u else ATTACK) if at else (AUD if (u or tr) else SAFE)
                 for at, u, tr in zip(att, uio, track)]
        self.elapsed += dt * n
        self._ep, self._xt = ep[-1].tolist(), xt[-1].tolist()
        self.ep_f, self.xt_f = float(ep_n[-1]), float(xt_n[-1])
        self.evidence = bool(ev[-1])
        self.attack = att[-1]
        self.aud = uio[-1] or (track[-1] and not self.attack)
        self.flag = flags[-1]
        return flags, ev, att, ep_n

    def update(self, dt: float, e_p, x_tilde, r: float, compensating: bool, F_hat=None) -> int:
        c = self.cfg
        self.elapsed += dt
        k = 1.0 - math.exp(-dt / c.tau) if c.tau > 0 else 1.0
        ep, xt = self._ep, self._xt
        for i in range(3):  # first-order low-pass on the vectors, then the norms
            ep[i] += k * (float(e_p[i]) - ep[i])
            xt[i] += k * (float(x_tilde[i]) - xt[i])
        self.ep_f = math.sqrt(ep[0] * ep[0] + ep[1] * ep[1] + ep[2] * ep[2])
        self.xt_f = math.sqrt(xt[0] * xt[0] + xt[1] * xt[1] + xt[2] * xt[2])
        if F_hat is not None:
            fh = self._fh
            for i in range(3):
                fh[i] += k * (float(F_hat[i]) - fh[i])
            self.fh_f = math.sqrt(fh[0] * fh[0] + fh[1] * fh[1] + fh[2] * fh[2])
        if not self.armed:
            return self.flag
        th = self.thresholds
        self.evidence = r > th["r"]
        self.attack = self._attack.update(dt, self.evidence)
        uio = self._uio.update(dt, self.xt_f > th["eps_x"])
        track = self._track.update(dt, self.ep_f > th["eps"] and (F_hat is None or self.fh_f > th["f"]))
        self.aud = uio or (track and not self.attack)
        if self.attack:
            self.flag = AUD_AND_ATTACK if uio else ATTACK
        else:
            self.flag = AUD if self.aud else SAFE
        self.compensated = bool(self.attack and compensating and self.ep_f <= th["eps"])
        return self.flag


def _ema(x, y0, a: float, k: float, block: int = 64):
    """y_k = a y_k-1 + k x_k for the rows of x, from y0: closed form within blocks
    (y_k = a^k (y0 + sum_j k a^-j x_j)), blocks short enough that a^-block stays finite."""
    import numpy as np

    n = x.shape[0]
    out = np.empty_like(x)
    y = y0
    step = block if a <= 0 or -math.log(a) * block < 600 else max(1, int(600 / -math.log(a)))
    for s in range(0, n, step):
        xs = x[s:s + step]
        m = xs.shape[0]
        if a <= 0:
            out[s:s + m] = k * xs
            y = out[s + m - 1]
            continue
        j = np.arange(1, m + 1, dtype=float)[:, None]
        inv = a ** -j
        out[s:s + m] = a ** j * (y + np.cumsum(k * xs * inv, axis=0))
        y = out[s + m - 1]
    return out
