"""The estimation chain for one vehicle, stepped on the vehicle's clock.

    engine = Engine(EngineConfig.from_gains(...))
    out = engine.step(t, p, v, ref)        # each telemetry sample (LOCAL_POSITION_NED)
    fwd = engine.forward(ref, t)           # each setpoint the GCS sends

Per sample, with x = [p; v] and the trusted reference ``ref`` (what the GCS sent,
as the vehicle interprets it):

1. the acceleration the vehicle should be achieving with what the guard forwarded,
   a = Lag(u(x, forwarded)), and with what the GCS sent, a_0 = Lag(u(x, ref)) (Eq. 5,
   Eq. 12; Lag is the identity unless a response lag is configured);
2. the UIO (Theorem 1), the interval observer (Theorem 2) and the RAO (Theorem 3)
   advance over the measured step;
3. the detector (Eq. 28, repaired) gives the flag;
4. once an attack is flagged, compensation engages: u_c = -F_hat ("estimate") or
   the ISMSC of Eq. 39 ("ismsc"); it disengages when the attack evidence clears.

The correction reaches the vehicle through ``forward``: as acceleration
feed-forward (``delivery = "accel"``: a_sp += u_c, position and velocity as the GCS
sent them, an absent velocity sent as 0, which is what PX4 and ArduPilot assume
when it is absent) or as the equivalent position offset (``delivery = "offset"``:
p_sp += u_c / kp, for autopilots that ignore acceleration feed-forward).

Irregular steps are normal (telemetry jitters and drops samples).  A step that
goes backwards or is longer than ``max_gap`` restarts the chain: a reboot
(time_boot_ms went back) or a telemetry outage the observers cannot bridge.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from .detector import ATTACK, AUD_AND_ATTACK, Detector, DetectorConfig
from .interval import IntervalObserver
from .ismsc import ISMSC
from .lagaware import LagAwareDesign, LagAwareEstimator, attitude_accel
from .linalg import as_vector
from .model import Envelope, LagFilter, Reference, VehicleModel
from .rao import RAO
from .uio import UIO

COMPENSATION = ("none", "estimate", "ismsc")
DELIVERY = ("accel", "offset")


@dataclass
class EngineConfig:
    model: VehicleModel
    gains: dict  # {"uio": {R, H, L}, "interval": {Psi}, "rao": {L, H1, H2, Gamma}} (gains.py)
    detector: DetectorConfig = field(default_factory=DetectorConfig)
    compensation: str = "ismsc"
    estimator: str = "rao"  # "rao" (Theorem 3) or "lagaware" (lagaware.py)
    lagaware: LagAwareDesign = field(default_factory=LagAwareDesign)
    attack_omega: float = 0.0  # known harmonic attack frequency for the lag-aware filter
    latency: float = 0.0  # guard -> vehicle setpoint latency to predict across [s]
    predict: str = "full"  # extrapolate the lag-aware estimate across the hold: full | harmonic | none
    delivery: str = "accel"
    rho: float = 2.0  # ISMSC modulation gain [m/s^2]
    phi: float = 0.2  # ISMSC boundary layer [m/s]
    u_max: float = 40.0  # limit on |u_c| [m/s^2]
    sigma_p: float = 0.0  # telemetry noise, position [m] (1 sigma)
    sigma_v: float = 0.0  # telemetry noise, velocity [m/s]
    noise_k: float = 4.0  # noise bound = noise_k * sigma in the interval observer
    accel_allowance: np.ndarray = field(default_factory=lambda: np.full(3, 0.05))
    max_gap: float = 1.0  # [s]
    rate: float = 50.0  # nominal telemetry rate [Hz] (noise thresholds)
    envelope: Optional[Envelope] = None  # None: the vehicle follows any command
    # |F_hat| beyond this (per axis, m/s^2) engages compensation before r confirms;
    # None: 3x what a bounded AUD along B plus the acceleration allowance explains.
    engage_threshold: Optional[np.ndarray] = None

    def __post_init__(self):
        if self.compensation not in COMPENSATION:
            raise ValueError(f"compensation must be one of {COMPENSATION}, got {self.compensation!r}")
        if self.delivery not in DELIVERY:
            raise ValueError(f"delivery must be one of {DELIVERY}, got {self.delivery!r}")
        self.accel_allowance = as_vector(self.accel_allowance, 3, "accel_allowance")
        if self.engage_threshold is None:
            Dv = np.abs(self.model.D[3:])
            bound = Dv @ np.maximum(np.abs(self.model.dd_lower), np.abs(self.model.dd_upper))
            self.engage_threshold = 3.0 * (bound + self.accel_allowance) + 0.5
        self.engage_threshold = as_vector(self.engage_threshold, 3, "engage_threshold")


@dataclass
class Output:
    """What the chain concluded at one telemetry sample (all NED, SI)."""

    t: float
    flag: int
    compensated: bool
    compensating: bool
    F_hat: np.ndarray
    u_c: np.ndarray
    e_p: np.ndarray
    x_tilde: np.ndarray
    r: float
    upper: np.ndarray
    lower: np.ndarray
    sigma: np.ndarray
    restarted: bool = False


class Engine:
    def __init__(self, config: EngineConfig):
        self.cfg = config
        self.model = config.model
        g = config.gains
        self.uio = UIO(**{k: g["uio"][k] for k in ("R", "H", "L")})
        n_bar = config.noise_k * np.concatenate([np.full(3, config.sigma_p), np.full(3, config.sigma_v)])
        # The guard evaluates Eq. 5 on noisy telemetry; the vehicle on its own state:
        # the expectation is off by up to kp n_p + kv n_v.
        m_bar = config.accel_allowance + self.model.kp * n_bar[:3] + self.model.kv * n_bar[3:]
        self.interval = IntervalObserver(g["interval"]["Psi"], self.model.D, self.model.dd_lower,
                                         self.model.dd_upper, noise_bound=n_bar, accel_bound=m_bar)
        self.rao = RAO(**{k: g["rao"][k] for k in ("L", "H1", "H2", "Gamma")})
        self.lagaware = None
        if config.estimator == "lagaware":
            self.lagaware = LagAwareEstimator(self.model.lag.wn, self.model.lag.zeta,
                                              config.attack_omega, config.lagaware)
        self.ismsc = ISMSC(config.rho, config.phi, config.u_max,
                           switching=config.compensation == "ismsc")
        self.detector = Detector(config.detector, config.sigma_p, config.rate)
        self.lag_fwd = LagFilter(self.model.lag)
        self.lag_ref = LagFilter(self.model.lag)
        self.t: Optional[float] = None
        self.u_c = np.zeros(3)
        self.last: Optional[Output] = None
        self.restarts = 0
        self._v_prev = np.zeros(3)
        self._a0_prev = np.zeros(3)

    # -- the correction as the vehicle receives it -------------------------------
    def forward(self, ref: Reference, t: Optional[float] = None) -> Reference:
        """The setpoint to send in place of ``ref`` (unchanged when not compensating)."""
        if not self.ismsc.active or not np.any(self.u_c):
            return ref
        u = self.u_c
        if self.cfg.delivery == "accel":
            # position + velocity + acceleration: both PX4 offboard and ArduPilot GUIDED
            # accept it; an absent velocity goes out as 0 (its meaning when absent).
            if ref.position is not None:
                return Reference(ref.position, ref.v(), ref.a() + u, ref.yaw)
            return ref.shifted(da=u)
        if ref.position is None:
            return ref.shifted(da=u)  # no position to offset: nothing better to do
        return ref.shifted(dp=u / self.model.kp)

    @property
    def F_hat(self) -> np.ndarray:
        return self.lagaware.F_hat if self.lagaware is not None else self.rao.F_hat

    def _expected(self, x, fwd: Reference) -> np.ndarray:
        """Eq. 5 for the forwarded setpoint, less what the envelope will clip off.

        The vehicle executes sat(u_fwd + F_a); with the current estimate the clipped
        excess is s = (u_fwd + F_hat) - sat(u_fwd + F_hat), and the estimators are fed
        u_fwd - s so that their model saturates where the vehicle does.
        """
        u = self.model.control(x, fwd)
        env = self.cfg.envelope
        if env is None:
            return u
        net = u + self.F_hat
        return u - (net - env.clip(net))

    # -- one telemetry sample ----------------------------------------------------
    def restart(self) -> None:
        self.t = None
        self.u_c = np.zeros(3)
        self.ismsc.disengage()
        self.detector.reset()
        self.restarts += 1

    def step(self, t: float, p, v, ref: Reference, attitude=None) -> Output:
        """One telemetry sample.  ``attitude``: optional (roll, pitch, yaw, p, q, r) at t
        (ATTITUDE, extrapolated to t), which the lag-aware estimator uses."""
        x = np.concatenate([as_vector(p, 3, "p"), as_vector(v, 3, "v")])
        restarted = False
        if self.t is not None and (t <= self.t or t - self.t > self.cfg.max_gap):
            if t == self.t and self.last is not None:
                return self.last  # a duplicate sample
            self.restart()
            restarted = True
        u_fwd = self._expected(x, self.forward(ref, t))
        u_0 = self.model.control(x, ref)
        if self.t is None:
            self.uio.reset(x)
            self.interval.reset(x)
            self.rao.reset(x)
            if self.lagaware is not None:
                self.lagaware.reset(x)
            self.lag_fwd.reset(u_fwd)
            self.lag_ref.reset(u_0)
            self.t = t
            dt = 0.0
            a, a0 = u_fwd, u_0
            self.interval.step(0.0, x, a)  # initial bounds (Eq. 26)
            self.rao.step(0.0, x, a)
        else:
            dt = t - self.t
            self.t = t
            a = self.lag_fwd.step(dt, u_fwd)
            a0 = self.lag_ref.step(dt, u_0)
            self.uio.step(dt, x)
            self.interval.step(dt, x, a)
            self.rao.step(dt, x, a)
            if self.lagaware is not None:
                lag_meas = None
                if attitude is not None and self.model.lag.active:
                    att = np.asarray(attitude, dtype=float)
                    a_exp, a_rate = a.copy(), self.lag_fwd.rate.copy()

                    def lag_meas(az):
                        acc, acc_rate = attitude_accel(att[:3], att[3:6], az)
                        return np.stack([acc - a_exp, acc_rate - a_rate], axis=1)
                self.lagaware.step(dt, x, a, lag_meas)
        e_p = x[:3] - ref.p() if ref.position is not None else np.zeros(3)
        compensating = self.ismsc.active
        flag = self.detector.update(dt, e_p, self.uio.x_tilde, self.interval.r, compensating)
        attack = flag in (ATTACK, AUD_AND_ATTACK)
        if self.cfg.compensation != "none":
            # Compensation engages on the first sample of attack evidence, before the
            # flag's persistence confirms it: F_hat is ~0 without an attack, so an early
            # start costs nothing, and every sample of delay lets the attack push the
            # vehicle.  The sliding surface starts at the previous (clean) sample, so
            # sigma holds the whole impulse the attack gave since then (Eq. 38, t0 = t_k-1).
            big = bool(np.any(np.abs(self.F_hat) > self.cfg.engage_threshold))
            evidence = self.detector.evidence or attack or big
            if evidence and not self.ismsc.active and self.detector.armed:
                self.ismsc.engage(self._v_prev, self._a0_prev)
            elif not evidence and self.ismsc.active and not self.detector.attack:
                self.ismsc.disengage()
        F_hat = self.F_hat
        if self.lagaware is not None:
            # hold until the next sample: aim at the middle of it, plus the link latency
            tau = 0.5 * dt + self.cfg.latency if self.cfg.predict != "none" else 0.0
            F_hat = self.lagaware.predict(tau, ramp=self.cfg.predict == "full")
        self.u_c = self.ismsc.step(dt, x[3:], a0, F_hat) if self.ismsc.active else np.zeros(3)
        # The forwarded setpoint changes now: the expected acceleration jumps with it.
        u_next = self._expected(x, self.forward(ref, t))
        self.lag_fwd.rebase(u_next)
        if not self.model.lag.active:
            self.interval.rebase(u_next)
            self.rao.rebase(u_next)
            if self.lagaware is not None:
                self.lagaware.rebase(u_next)
        self._v_prev, self._a0_prev = x[3:].copy(), np.asarray(a0, dtype=float).copy()
        out = Output(t, flag, self.detector.compensated, self.ismsc.active, self.F_hat.copy(),
                     self.u_c.copy(), e_p, self.uio.x_tilde.copy(), self.interval.r,
                     self.interval.upper.copy(), self.interval.lower.copy(), self.ismsc.sigma.copy(),
                     restarted)
        self.last = out
        return out
