"""The estimation chain for one vehicle, stepped on the vehicle's clock.

    engine = Engine(config)                 # config: EngineConfig (GuardConfig.engine_config)
    out = engine.step(t, p, v, ref)         # each telemetry sample (LOCAL_POSITION_NED)
    fwd = engine.forward(ref, t)            # each setpoint the GCS sends

Per sample, with x = [p; v] and the trusted reference ``ref`` (what the GCS sent,
as the vehicle interprets it):

1. the acceleration the vehicle should be achieving with what the guard forwarded,
   a = Lag(u(x, forwarded)), and with what the GCS sent, a_0 = Lag(u(x, ref)) (Eq. 5,
   Eq. 12; Lag is the identity unless a response lag is configured);
2. the UIO (Theorem 1), the interval observer (Theorem 2) and the attack estimator
   (the RAO of Theorem 3, or the lag-aware filter) advance over the measured step;
3. the detector (Eq. 28, repaired) gives the flag;
4. once there is attack evidence, compensation engages: u_c = -F_hat ("estimate") or
   the ISMSC of Eq. 39 ("ismsc"); it disengages when the evidence clears.

**One linear system.**  The observers, the response lags and the lag-aware filter
are stacked into one system sampled exactly for each measured step (system.py).
A step is then a few matrix products plus a little scalar logic, small enough to
run on the daemon's forwarding thread.  The standalone observer classes (uio.py,
interval.py, rao.py) are the readable reference implementations; the tests check
the engine against them.

**One engine, two evaluations.**  ``step`` evaluates the chain's equations
(equations.py, model.control, Envelope.excess, lagaware.attitude_accel,
Detector.conditions, Compensator.apply) on one sample; ``run_log`` (batch.py)
evaluates the same functions on runs of samples as arrays, and the same state
machines (Detector.decide, Compensator.engage) one sample at a time.  The two agree
to the round-off of reassociated products (docs/theory.md).

The correction reaches the vehicle through ``forward``: as acceleration feed-forward
(``delivery = "accel"``: a_sp += u_c, position and velocity as the GCS sent them, an
absent velocity sent as 0, which is what PX4 and ArduPilot assume when it is absent)
or as the equivalent position offset (``delivery = "offset"``: p_sp += u_c / kp, for
autopilots that ignore acceleration feed-forward).  ``forward`` does not change the
engine's state, so the chain depends only on the sequence of ``step`` calls: a
replay that makes the same calls reaches the same flags and estimates.

Irregular steps are normal (telemetry jitters and drops samples).  A step that goes
backwards or is longer than ``max_gap`` restarts the chain: a reboot (time_boot_ms
went back) or a telemetry outage the observers cannot bridge.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from .batch import run_log
from .calllog import FORWARDED, CallLog, in_force_or, take  # noqa: F401 - FORWARDED: the run() item tag, re-exported
from .delivery import over
from .compensation import Compensator
from .detector import Detector, DetectorConfig
from .equations import engage_force, interval_residual, kf_predicted, lag_output
from .interval import IntervalObserver
from .lagaware import AxisModel, LagAwareDesign
from .model import ControlTerms, Envelope, Reference, VehicleModel, control, position_error
from .outputs import Output, RunResult  # noqa: F401 - re-exported: Engine's results
from . import responses
from .rao import RAO
from .system import OUT, StackedSystem
from .uio import UIO
from .noise import NoiseEstimate
from .velloop import VelocityLoop
from .validity import ModelError, Widening, coupling, held, shrink, transient

COMPENSATION = ("none", "estimate", "ismsc")
DELIVERY = ("accel", "offset")
ESTIMATORS = ("rao", "lagaware")


@dataclass
class EngineConfig:
    model: VehicleModel
    gains: dict  # {"uio": {R, H, L}, "interval": {Psi}, "rao": {L, H1, H2, Gamma}} (gains.py)
    detector: DetectorConfig = field(default_factory=DetectorConfig)
    compensation: str = "ismsc"
    estimator: str = "rao"  # "rao" (Theorem 3) or "lagaware" (lagaware.py)
    lagaware: LagAwareDesign = field(default_factory=LagAwareDesign)
    attack_omega: float = 0.0  # known harmonic attack frequency for the lag-aware filter
    delivery: str = "accel"
    rho: float = 2.0  # ISMSC modulation gain [m/s^2]
    phi: float = 0.2  # ISMSC boundary layer [m/s]
    u_max: float = 40.0  # limit on |u_c| [m/s^2]
    latency: float = 0.0  # a setpoint is in force at the vehicle this long after its report's time [s]
    predict: str = "full"  # extrapolate the lag-aware estimate across the hold: full | harmonic | none
    # While compensating, also cancel the AUD's component outside span(B), which the
    # UIO measures (its error settles at -(RA - L)^-1 R D dd): a velocity-setpoint shift
    # of -D_p dd, delivered as the equivalent acceleration kv (RA - L)_p x_tilde.
    aud_compensation: bool = True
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
    # the model's own error on a transient (validity.py, docs/theory.md section 13);
    # the default, all zero, is the paper's exact model
    model_error: ModelError = field(default_factory=ModelError)
    # estimate the telemetry's noise from the telemetry (noise.py, docs/theory.md section
    # 14): the thresholds follow max(configured, estimated); off: the configured noise only
    estimate_noise: bool = False

    def __post_init__(self):
        if self.compensation not in COMPENSATION:
            raise ValueError(f"compensation must be one of {COMPENSATION}, got {self.compensation!r}")
        if self.delivery not in DELIVERY:
            raise ValueError(f"delivery must be one of {DELIVERY}, got {self.delivery!r}")
        if self.estimator not in ESTIMATORS:
            raise ValueError(f"estimator must be one of {ESTIMATORS}, got {self.estimator!r}")
        if self.predict not in ("full", "harmonic", "none"):
            raise ValueError(f"predict must be full, harmonic or none, got {self.predict!r}")
        self.accel_allowance = np.asarray(self.accel_allowance, dtype=float).reshape(3)
        if self.engage_threshold is None:
            Dv = np.abs(self.model.D[3:])
            bound = Dv @ np.maximum(np.abs(self.model.dd_lower), np.abs(self.model.dd_upper))
            self.engage_threshold = 3.0 * (bound + self.accel_allowance) + 0.5
        self.engage_threshold = np.asarray(self.engage_threshold, dtype=float).reshape(3)


_ONE = np.ones(1)  # the constant input of the stacked system
_F, _XT, _EX, _G, _UA = (OUT[k] for k in ("F_hat", "x_tilde", "excess", "g", "u_aud"))


class Engine:
    FAST_MIN, FAST_MAX = 8, 2048  # the batch path's runs (batch.py)

    def __init__(self, config: EngineConfig):
        m = config.model
        env = config.envelope
        if m.structure == "px4" and env is not None and env.thrust == "vertical" and env.xy_margin is None:
            # PX4's thrust saturation with its horizontal margin (PositionControl::_velocityControl;
            # model.Envelope.xy_margin, docs/theory.md section 15)
            from dataclasses import replace
            config = replace(config, envelope=replace(env, xy_margin=m.thr_xy_margin))
        self.cfg = config
        self.model = m
        g = config.gains
        # The reference implementations of the observers: they validate the gains
        # (Eq. 19, 21, Theorem 2, Theorem 3) and hold the models stacked below.
        self.uio = UIO(**{k: g["uio"][k] for k in ("R", "H", "L")})
        n_bar = config.noise_k * np.concatenate([np.full(3, config.sigma_p), np.full(3, config.sigma_v)])
        # The guard evaluates Eq. 5 on noisy telemetry; the vehicle on its own state:
        # the expectation is off by up to kp n_p + kv n_v.
        m_bar = config.accel_allowance + m.kp * n_bar[:3] + m.kv * n_bar[3:]
        # with PX4's velocity loop, its D term on the noisy velocity too (section 15)
        loop = VelocityLoop.of(m, m.kd_lp)
        self._kd_noise = np.zeros(3) if loop is None else loop.noise_gain(1.0 / config.rate)
        m_bar = m_bar + self._kd_noise * n_bar[3:]
        self.interval = IntervalObserver(g["interval"]["Psi"], m.D, m.dd_lower, m.dd_upper,
                                         noise_bound=n_bar, accel_bound=m_bar)
        self.n_bar = n_bar
        self.rao = RAO(**{k: g["rao"][k] for k in ("L", "H1", "H2", "Gamma")}) if config.estimator == "rao" else None
        self.kf = None
        if config.estimator == "lagaware":
            self.kf = [AxisModel(m.lag.wn[i], m.lag.zeta[i], config.attack_omega, config.lagaware) for i in range(3)]
        self.detector = Detector(config.detector, config.sigma_p, config.rate, float(np.min(m.kp)))
        self._noise_S = None  # F_hat's filtered response to the telemetry's noise (noise_f), made on demand
        self.sys = StackedSystem(m, self.uio, self.interval, self.rao, self.kf)
        self.terms = ControlTerms(m.kp, m.kv)
        # the autopilot's velocity loop beyond Eq. 5 (PX4: I, D and the velocity limits;
        # velloop.py, section 15), or None: Eq. 5 alone
        self.loop = loop
        self.comp = Compensator(config.compensation, config.rho, config.phi, config.u_max)
        self._engages = config.compensation != "none"
        self._engage_at = tuple(config.engage_threshold.tolist())
        # d_p (the AUD's position-row part, D_p dd) from the UIO error at rest: the
        # position rows of R D dd = -(RA - L) x_tilde.  Its correction is kv (RA - L)_p x_tilde.
        self._aud_gainT = (np.ascontiguousarray((m.kv[:, None] * self.uio.M[:3, :]).T)
                           if config.aud_compensation else None)
        self.sys.output_map(self._aud_gainT, self._engages)
        # the allowance for the model's own error (validity.py): the interval bounds'
        # widening Delta and the bound nu on F_hat's spurious part
        self.err = config.model_error if (config.model_error.active or config.estimate_noise) else None
        self.noise = NoiseEstimate(config.rate) if config.estimate_noise else None
        if self.noise is not None:
            self.detector.ready = False  # until the first estimate of the noise
        self._n_now = self.n_bar.copy()  # the noise bound in force (configured, or estimated: section 14)
        self._w_noise = np.zeros(9)  # the widening's input for the noise beyond the configured
        self.sigma_in_force = (config.sigma_p, config.sigma_v)
        if self.err is not None:
            self.widening = Widening(self.interval.Psi)
            self._H = spurious_taps(config)  # |h| (13.3), taps x input axis x output axis
            self._HT = np.ascontiguousarray(self._H.reshape(-1, 3))  # rows: tap-major, then the 6 inputs
        self.t: Optional[float] = None
        self.F_hat = np.zeros(3)
        self.last: Optional[Output] = None
        self.restarts = 0
        self.X = np.zeros(self.sys.n)
        self._w = None  # the inputs at the start of the current step (after the last correction)
        self._x = None  # the state of the last sample
        self._ref_prev: Optional[Reference] = None  # the GCS's reference at the last sample
        self._terms_prev = None  # and its terms of Eq. 5
        self.fwd: Optional[Reference] = None  # the setpoint in force at the vehicle (forwarded())
        self._loop_t: Optional[float] = None  # the velocity loop's last sample (step or coast)
        # the setpoints as the vehicle's loop gets them, by arrival (15.3a): the one in force
        # at its last sample and those sent since
        self._loop_ref: Optional[Reference] = None
        self._loop_events: list = []
        self._trk = None  # (t, v, v'_f) of the last sample ``track`` saw
        self._seed_vd = None  # v'_f to start the loop with after ``resync``
        self._events: list = []  # (vehicle time, setpoint) sent since the last sample
        self._reset_validity()
        if config.sigma_p > 0 or config.sigma_v > 0:
            self.detector.set_noise(config.sigma_p, self.noise_f(config.sigma_p, config.sigma_v))
            if self._engages:
                self._set_engage(config.sigma_p, config.sigma_v)

    def _reset_validity(self) -> None:
        self._delta = np.zeros(6)  # the interval bounds' widening (13.2)
        self._hist = None  # mu at the last samples, newest first, for the bound nu on F_hat's spurious part (13.3)
        self._mu = None  # the allowance (13.1) at the last sample
        self._peak = None  # the transient's size, held (validity.held)
        self._peak_rate = None  # and the size of its rate
        self.F_ev = np.zeros(3)  # F_hat less what the model's error explains: the evidence

    @property
    def compensating(self) -> bool:
        return self.comp.on

    @property
    def u_c(self) -> np.ndarray:
        return self.comp.u_c

    @property
    def sigma(self) -> np.ndarray:
        return self.comp.sigma

    # -- the correction as the vehicle receives it -------------------------------
    def forward(self, ref: Reference, t: Optional[float] = None) -> Reference:
        """The setpoint to send in place of ``ref`` (unchanged when not compensating)."""
        if not self.comp.on or not self.comp.u_c.any():
            return ref
        u = self.comp.u_c
        if self.cfg.delivery == "accel":
            # position + velocity + acceleration: both PX4 offboard and ArduPilot GUIDED
            # accept it; an absent velocity goes out as 0 (its meaning when absent).
            if ref.position is not None:
                return Reference.trusted(ref.position, ref.v(), ref.a() + u, ref.yaw)
            return ref.shifted(da=u)
        if ref.position is None:
            return ref.shifted(da=u)  # no position to offset: nothing better to do
        return ref.shifted(dp=u / self.model.kp)

    def _command(self, x, terms, c) -> np.ndarray:
        """The command of the setpoint ``terms`` at state ``x``: Eq. 5, plus the velocity
        loop's terms (15.1) where the vehicle has one (``c``: its state at the sample)."""
        u = control(x, terms)
        if c is None:
            return u
        lim = self.loop.limit(x, terms)
        return self.loop.executed(u + c if lim is None else u + c + lim)

    def _expected(self, x, terms, c=None) -> np.ndarray:
        """Eq. 5 for the setpoint in force at the vehicle (with the velocity loop's terms,
        ``_command``), less what the envelope clips.

        The vehicle executes sat(u_fwd + F_a); with the current estimate the clipped
        excess is s = (u_fwd + F_hat) - sat(u_fwd + F_hat), and the estimators are fed
        u_fwd - s so that their model saturates where the vehicle does.
        """
        u = self._command(x, terms, c)
        env = self.cfg.envelope
        if env is None:
            return u
        # the estimate as evidence (less what the model's error explains, 13.3), or the
        # whole estimate once there is attack evidence or the compensation acts on it: then
        # the attack is established and the vehicle executes sat(u_fwd + F_a), so that is
        # what must saturate (discounted, the model clipped a vehicle under a steady bias
        # attack that was not clipped)
        det = self.detector
        net = u + (self.F_hat if (self.comp.on or det.evidence or det.attack) else self.F_ev)
        e = self._excess = env.excess(net)
        # the vertical thrust clamp alone, for PX4's vertical anti-windup (velloop.anti_windup)
        self._clamp_z = net[2] - min(max(net[2], env.az_min), env.az_max)
        return u if e is None else u - e

    def forwarded(self, fwd: Reference, t: Optional[float] = None) -> None:
        """The setpoint the vehicle was sent (rewritten or not), at vehicle time ``t``.

        Call it for every setpoint that goes to the vehicle -- the GCS's as forwarded,
        and any the guard sends itself -- with the (estimated) vehicle time it was
        sent; ``t`` None: right after the last sample.  The observers then expect the
        vehicle to execute what it was actually sent: a correction that could not be
        delivered (fail-open, a signed frame) is not assumed delivered, and a replay
        that makes the same calls from the recording reaches the same state.

        Report them in the order they were sent.  A setpoint is in force at the vehicle
        from ``t`` plus the configured latency until the next one arrives; over a step in
        which it changed, the observers take the commands of the setpoints in force,
        weighted by the part of the step each was (delivery.py, docs/theory.md 17).
        Until the first call the GCS's own reference is taken to be in force.
        """
        te = float(t) if t is not None else (self.t if self.t is not None else -math.inf)
        self._events.append((te, fwd))
        if self.loop is not None:
            self._loop_events.append((te, fwd))

    def _in_force(self, t: float) -> Optional[Reference]:
        """Take the setpoints in force at the vehicle by ``t`` off the queue (sent up to
        ``t`` less the latency): the latest is in force."""
        if self._events:
            self.fwd, self._events = take(self._events, t - self.cfg.latency, self.fwd, self.cfg.max_gap)
        return self.fwd

    def _in_force_over(self, t0: float, t1: float) -> tuple:
        """The setpoints in force over the step (t0, t1] with their parts of it (delivery.over)."""
        if not self._events:
            return ((1.0, self.fwd),)
        segs, self.fwd, self._events = over(self._events, t0, t1, self.fwd, self.cfg.latency, self.cfg.max_gap)
        return segs

    def _expected_over(self, x, segs, gcs, c=None) -> np.ndarray:
        """``_expected`` over a step whose setpoint changed within it: the mean of the
        commands of the setpoints in force, weighted by their parts of the step
        (delivery.py); ``gcs`` the terms of the GCS's own setpoint, for a part before the
        first report.  The last segment is evaluated last (its envelope state stays)."""
        of = self.terms.of
        if len(segs) == 1:
            f = segs[0][1]
            return self._expected(x, gcs if f is None else of(f), c)
        u = None
        for w, f in segs:
            uf = w * self._expected(x, gcs if f is None else of(f), c)
            u = uf if u is None else u + uf
        return u

    # -- one telemetry sample ----------------------------------------------------
    def restart(self) -> None:
        self.t = None
        self.F_hat = np.zeros(3)
        self._reset_validity()
        if self.noise is not None:
            self.noise.forget_samples()  # the estimate stays: the same sensors
            if self._w_noise.any():
                self._delta = self.widening.jump(self._w_noise)  # and so does its widening
        self.comp.reset()
        self.detector.reset()
        self.restarts += 1

    def step(self, t: float, p, v, ref: Reference, attitude=None) -> Output:
        """One telemetry sample.  ``attitude``: optional (roll, pitch, yaw, p, q, r) at t
        (ATTITUDE, extrapolated to t), which the lag-aware estimator uses."""
        x = np.array([p[0], p[1], p[2], v[0], v[1], v[2]], dtype=float)
        if not math.isfinite(x[0] + x[1] + x[2] + x[3] + x[4] + x[5]):
            raise ValueError("telemetry state is not finite")
        restarted = False
        if self.t is not None and (t <= self.t or t - self.t > self.cfg.max_gap):
            if t == self.t and self.last is not None:
                return self.last  # a duplicate sample
            self.restart()
            restarted = True
        rt = self.terms.of(ref)
        loop = self.loop
        if self.t is None:
            fwd = self._in_force(t)
            ft = rt if fwd is None else self.terms.of(fwd)
            c = None if loop is None else self._loop_resume(t, x, ft)
        else:
            dt = t - self.t
            segs = self._in_force_over(self.t, t)
            fwd = self.fwd
            ft = None if fwd is None else self.terms.of(fwd)
            c0 = None if loop is None else loop.c
            c = None if loop is None else self._loop_resume(t, x, in_force_or(ft, rt))
        self._loop_t = t
        u_0 = self._command(x, rt, c)  # what the GCS's setpoint commands   (5), (15.1)
        env = self.cfg.envelope
        s_0 = None if env is None else env.excess(u_0)
        if s_0 is not None:
            u_0 = u_0 - s_0  # as the vehicle can follow it: the lag and the ISMSC take what it flies
        if self.t is None:
            u_fwd = self._expected(x, ft, c)
            w = np.concatenate((x, u_fwd, u_0, _ONE))
            X = self.X = self.sys.initial(x, u_fwd, u_0)
            dt = 0.0
        else:
            # the command over the step, at both ends, for the setpoint in force
            w0 = self._w
            w0[6:9] = self._expected_over(self._x, segs, self._terms_prev, c0)
            self._excess, self._clamp_z = None, 0.0
            tf = in_force_or(ft, rt)
            u_fwd = self._expected_over(x, segs, rt, c)
            if loop is not None:
                # PX4's anti-windup acts on the setpoint its loop has at the sample, which
                # may have arrived after the step's middle (15.3a)
                lt = loop.terms_last
                if lt is not None and lt is not tf:
                    self._clamp_z = 0.0
                    loop.anti_windup(dt, self._expected(x, lt, c), self._clamp_z)
                else:
                    loop.anti_windup(dt, u_fwd, self._clamp_z)
            w = np.concatenate((x, u_fwd, u_0, _ONE))
            X = self.X = self.sys.advance(self.X, dt, w0, w, attitude)
        self.t = t
        Y = self.sys.outputs(X, w)
        self.F_hat = F_hat = Y[_F]
        up, lo = X[self.sys.s_up], X[self.sys.s_lo]
        if self.err is None:
            self.F_ev = F_hat
        else:
            # the model's own error bound (13.1) widens the bounds (13.2) and discounts F_hat (13.3)
            frozen = self.detector.evidence or self.detector.attack
            # under attack evidence the allowance may not grow: the vehicle displaced by the
            # attack makes the GCS's command a transient, which must not explain the attack
            # away (13.4)
            mu, self._peak = self.allowance(X, u_0, s_0, dt, self._peak if dt > 0 else None, frozen)
            mu = mu + self._w_noise[:3]  # the noise's share of the expectation's error (kp dn_p + kv dn_v)
            if dt > 0:
                q = self._w_noise[3:]
                self._delta = self.widening.step(self._delta, dt, np.concatenate((self._mu, q)),
                                                 np.concatenate((mu, q)))
                self._hist[1:] = self._hist[:-1]
            else:
                self._hist = np.zeros((self._H.shape[0], 6))
            self._hist[0, :3] = mu
            rate, self._peak_rate = self.rate_allowance(X, dt, self._peak_rate if dt > 0 else None, frozen)
            self._hist[0, 3:] = rate
            self._mu = mu
            d = self._delta
            Y[_EX] -= np.concatenate((d, d))
            up, lo = up + d, lo - d
            # nu_j = sum_l sum_i |h_l,i,j| mu_k-l,i   (13.3)
            self.F_ev = shrink(F_hat, self._hist.reshape(-1) @ self._HT)
        self._w, self._x, self._ref_prev, self._terms_prev = w, x, ref, rt
        e_p = position_error(x, rt)
        flag, compd, on, x_tilde, r, u_c, sigma = self.conclude(dt, dt, x, X, Y, e_p, self.F_ev)
        out = Output(t, flag, compd, on, F_hat, u_c, e_p, x_tilde, r, up, lo, sigma, restarted)
        nz = self.noise
        if nz is not None:
            nz.push(t, x)
            if nz.due(t) and nz.update(t):  # the noise in force changed (noise.py's rule)
                self.set_noise(*nz.held)
        self.last = out
        return out

    def _loop_resume(self, t: float, x: np.ndarray, terms) -> np.ndarray:
        """The velocity loop at the first sample after a (re)start: continued from its
        last sample (a step or a ``coast``) when that is at most max_gap before, else
        started again (``VelocityLoop.start``: the integrator kept)."""
        lt = self._loop_t
        if lt is not None and 0.0 < t - lt <= self.cfg.max_gap:
            start, changes = self._loop_changes(lt, t)
            return self.loop.step(t - lt, x, terms if start is None else start, changes)
        start, _ = self._loop_changes(t, t)  # every setpoint arrived by now: the latest is in force
        c = self.loop.start(x, terms if start is None else start)
        if self._seed_vd is not None:  # resync: the vehicle's D term as tracked
            loop = self.loop
            loop.vd, self._seed_vd = self._seed_vd, None
            c = loop.c = (loop.I - loop.kd * loop.vd) * loop.on_last
        return c

    def _loop_changes(self, t0: float, t: float) -> tuple:
        """The setpoints the vehicle's loop flew between its samples at ``t0`` and ``t``:
        the terms of the one in force at ``t0`` (None: no setpoint reported yet) and the
        changes within the step as (fraction of the step, terms), in order.  A setpoint
        reaches the vehicle when it was sent (its report's time) plus the configured
        latency; PX4 integrates its error from then on (15.3a), where the observers take
        the one sent before the middle of the step for the whole step."""
        ref0, keep, changes, last = self._loop_ref, [], [], None
        lat, h = self.cfg.latency, t - t0
        late = t + self.cfg.max_gap
        of = self.terms.of
        for te, f in self._loop_events:  # in the order sent
            ta = te + lat
            if ta <= t0 and not changes:
                ref0 = f
            elif ta < t:
                changes.append((max((ta - t0) / h, 0.0), of(f)))
                last = f
            elif ta <= late:
                keep.append((te, f))
        self._loop_events = keep
        self._loop_ref = last if changes else ref0
        return (None if ref0 is None else of(ref0)), changes

    def track(self, t: float, p, v) -> None:
        """A sample while the estimator waits (the vehicle may fly what the guard does not
        see): only the state and v'_f (15.2) follow it, for ``resync``."""
        if self.loop is not None:
            self._trk = self.loop.tracked(self._trk, t, p, v, self.cfg.max_gap)

    def resync(self, t_e: float, vel_sp, acc_sp, ref: Reference, t: float, p, v) -> Optional[np.ndarray]:
        """The velocity loop from the vehicle's report (POSITION_TARGET_LOCAL_NED, NaN where
        absent) of its run at ``t_e`` on ``ref``, before the sample (``t``, ``p``, ``v``):
        I by (15.7) (``VelocityLoop.from_report``), the report the loop's own sample, run on
        by the next ``step`` (15.3a).  Returns I (None: no loop)."""
        loop = self.loop
        if loop is None:
            return None
        a_ff = np.zeros(3) if ref.acceleration is None else ref.acceleration
        I, x_e, vd_e, t_s, vd = loop.from_report(self._trk, t_e, vel_sp, acc_sp, a_ff, t, p, v, self.cfg.max_gap)
        start, _ = self._loop_changes(t_s, t_s)  # the setpoint in force at the report, by arrival
        loop.I = I
        loop.start(x_e, self.terms.of(ref) if start is None else start)
        loop.vd = vd_e
        loop.c = (loop.I - loop.kd * loop.vd) * loop.on_last
        self._loop_t = t_s if t_s < t else None
        self._seed_vd = None if t_s < t else vd
        return loop.I

    def coast(self, t: float, p, v) -> None:
        """A telemetry sample while the estimator is paused and the vehicle still flies
        the setpoint in force (the GCS's stream stopped, detect.py): only the vehicle's
        velocity loop follows it, whose integrator keeps integrating on the vehicle
        (section 15).  Without a loop, nothing."""
        if self.loop is None:
            return
        x = np.array([p[0], p[1], p[2], v[0], v[1], v[2]], dtype=float)
        if not math.isfinite(x[0] + x[1] + x[2] + x[3] + x[4] + x[5]):
            return
        lt = self._loop_t
        if lt is not None and t <= lt:
            return
        fwd = self._in_force(t)
        ref = fwd if fwd is not None else self._ref_prev
        if ref is None:
            return
        self._loop_resume(t, x, self.terms.of(ref))
        self._loop_t = t

    def allowance(self, X, u_0, s_0, dt, peak, frozen: bool = False):
        """mu of (13.1) for one sample or rows, and the transient's size held
        (``validity.held`` from ``peak``, the last sample's; None at a start): the GCS's
        command u_0 as the vehicle can follow it, the same through the lag (the stacked
        system's lag_ref states) and what the envelope clipped of it (``s_0``, None:
        nothing); ``frozen``: under attack evidence (13.4, ``validity.held``)."""
        a0 = lag_output(X[..., self.sys.s_lr], u_0, self.sys.ClT, self.sys.DlT)
        P = held(self.err, dt, peak, transient(self.err, u_0, a0, s_0), frozen)
        return P + coupling(self.err, u_0, a0), P

    def set_noise(self, sigma_p: float, sigma_v: float) -> None:
        """The telemetry noise in force: max(configured, ``sigma_*``), the estimate's held
        value (``NoiseEstimate.held``: it changes only when the estimate has moved, section
        14).  The noise
        bound n_bar(t) = noise_k sigma widens the interval bounds by what exceeds the
        configured one: its share of the expectation's error kp dn_p + kv dn_v (through B)
        and |L| dn (the observer's output injection), through the widening's own system;
        a rise is taken at once at its steady value, -Psi^-1 Bw dw.  The detector's
        thresholds follow (Detector.set_noise)."""
        cfg = self.cfg
        sp, sv = max(cfg.sigma_p, sigma_p), max(cfg.sigma_v, sigma_v)
        n_now = cfg.noise_k * np.concatenate([np.full(3, sp), np.full(3, sv)])
        dn = n_now - self.n_bar
        m = self.model
        w = np.concatenate([m.kp * dn[:3] + (m.kv + self._kd_noise) * dn[3:], np.abs(self.interval.L) @ dn])
        step = w - self._w_noise
        if np.all(step >= 0) and step.any():
            self._delta = self._delta + self.widening.jump(step)
        self._w_noise, self._n_now = w, n_now
        self.sigma_in_force = (sp, sv)
        self.detector.set_noise(sp, self.noise_f(sp, sv))
        if self._engages:
            self._set_engage(sp, sv)
        self.detector.ready = True

    def prepare(self) -> None:
        """Compute now what the first ``set_noise`` needs (``noise_response``, a pulse
        experiment of 20-50 ms, cached per configuration), so that a caller can build an
        engine off its hot thread (``proxy.detect.Estimators.background``)."""
        if self._noise_S is None:
            self._noise_S = noise_response(self.cfg)

    def noise_f(self, sigma_p: float, sigma_v: float) -> float:
        """What white telemetry noise of std ``sigma_p`` (position) and ``sigma_v``
        (velocity) on every axis puts into the detector's filtered |F_hat|: 5 times the
        root of the sum of its axes' variances (for three equal axes the 5 sqrt(3) times
        the std of the module doc of detector.py, the rule of its other thresholds).
        F_hat is linear in the telemetry, so its noise is the noise times its response
        to a one-sample error of the measured position or velocity
        (``noise_response``: the whole configured chain, the command the guard evaluates
        on the noisy state, PX4's emulated D term and integrator included), low-passed
        like F_hat in the detector: std_j = sqrt(sigma_p^2 S_p,j + sigma_v^2 S_v,j) with
        S the sums of the squared filtered responses (docs/theory.md 7, "F_hat's noise")."""
        if sigma_p <= 0 and sigma_v <= 0:
            return 0.0
        return 5.0 * math.sqrt(float(np.sum(self._noise_var(sigma_p, sigma_v))))

    def _noise_var(self, sigma_p: float, sigma_v: float) -> np.ndarray:
        """The variance per axis of the filtered F_hat under white telemetry noise
        (``noise_f``)."""
        self.prepare()
        Sp, Sv = self._noise_S
        return sigma_p * sigma_p * Sp + sigma_v * sigma_v * Sv

    def _set_engage(self, sigma_p: float, sigma_v: float) -> None:
        """The engagement's per-axis threshold on F_ev: the configured one, never below 5
        times the std the telemetry's noise alone gives the filtered F_hat on that axis
        (``noise_f``): a noise excursion is no attack evidence, and engaging on it rewrites
        legitimate setpoints."""
        base = self.cfg.engage_threshold
        if sigma_p <= 0 and sigma_v <= 0:
            self._engage_at = tuple(base.tolist())
            return
        self._engage_at = tuple(np.maximum(base, 5.0 * np.sqrt(self._noise_var(sigma_p, sigma_v))).tolist())

    def rate_allowance(self, X, dt, peak, frozen: bool = False):
        """The bound on the error of the acceleration's rate, and its held size: d_rate
        times the rate of the GCS's command through the lag (its lag states' second
        component), held like the transient (``validity.held``), on the lagged horizontal
        axes, whose rate ATTITUDE's body rates measure (13.3)."""
        x = np.zeros(X.shape[:-1] + (3,))
        lr = X[..., self.sys.s_lr]
        for j, i in enumerate(self.sys.lagged):
            x[..., i] = np.abs(lr[..., 2 * j + 1])
        P = held(self.err, dt, peak, x, frozen)
        return self.err.rate * P, P

    def conclude(self, dt: float, dts, x, X, Y, e_p, F_ev) -> tuple:
        """The detector and the compensation after the stacked system has advanced (X the
        states, Y its outputs, ``StackedSystem.outputs``): one sample (1-D arrays; ``dts``
        its step length) or rows (a run of steps of length ``dt``; ``dts`` the list of
        the measured step lengths).  Returns the flags, compensated, compensating,
        x_tilde, r, u_c and sigma (one, or rows).  ``F_ev``: F_hat less what the model's
        error explains, the evidence the detector and the engagement read."""
        det, comp = self.detector, self.comp
        F_hat, x_tilde = Y[..., _F], Y[..., _XT]
        r = interval_residual(Y[..., _EX], self._n_now)  # Property 4
        one = x.ndim == 1
        if one:
            r = float(r)
        conds = det.conditions(dt, e_p, x_tilde, r, F_ev)
        if not self._engages:
            if one:
                return det.decide(dt, *conds, False), det.compensated, False, x_tilde, r, comp.u_c, comp.sigma
            flags, compd = [], []
            for k, c in enumerate(zip(*conds)):
                flags.append(det.decide(dts[k], *c, False))
                compd.append(det.compensated)
            m = len(flags)
            return flags, compd, [False] * m, x_tilde, r, np.zeros((m, 3)), np.zeros((m, 3))
        # g: the command the guard means the vehicle to follow, the GCS's through the lag
        # plus the AUD correction u_aud (integrated into sigma with it, so the ISMSC does
        # not undo it)
        g, u_aud = Y[..., _G], (Y[..., _UA] if self._aud_gainT is not None else None)
        big = engage_force(F_ev, self._engage_at)
        if one:
            flag, compd, on, start = self.decide(dt, *conds, big)
            F_pred = self.predicted(X, F_hat, dt) if on else None
            u_c, sigma = comp.apply(dt, x[3:], g, F_pred, u_aud, on, start)
            return flag, compd, on, x_tilde, r, u_c, sigma
        flags, compd, on, start = zip(*[self.decide(dts[k], *c) for k, c in enumerate(zip(*conds, big))])
        DT = np.array(dts)[:, None]
        u_c, sigma = comp.apply(DT, x[:, 3:], g, self.predicted(X, F_hat, DT), u_aud, on, start)
        return list(flags), list(compd), list(on), x_tilde, r, u_c, sigma

    def decide(self, dt: float, evidence: bool, uio: bool, track: bool, near: bool, big: bool) -> tuple:
        """The state machines for one sample: the detector's verdict, then the engagement
        of the compensation (on the first sample of evidence: attack evidence, the attack
        flag, or |F_hat| beyond the engage threshold).  (flag, compensated, on, started)"""
        det, comp = self.detector, self.comp
        flag = det.decide(dt, evidence, uio, track, near, comp.on)
        start = comp.engage(det.evidence or det.attack or big, det.attack, det.armed)
        return flag, det.compensated, comp.on, start

    def predicted(self, X, F_hat, dt):
        """F_hat held until the next sample: aim at the middle of it (the lag-aware
        filter's model carries it there; the RAO's estimate is held).  Not across the
        delivery latency too: that overshoots (docs/theory.md 17)."""
        if self.kf is None or self.cfg.predict == "none":
            return F_hat
        return kf_predicted(X, self.sys.pred_idx, 0.5 * dt, self.cfg.predict == "full")

    # -- many samples at once (replay) ----------------------------------------------
    def run(self, items) -> list:
        """``step``, ``forwarded`` and ``restart`` for a sequence of items, in order: each
        item is a sample (t, p, v, ref, attitude), (FORWARDED, setpoint, t_sent) or None
        (a restart).  Returns the outputs of the samples: the same as calling ``step``
        for each, to floating-point round-off, much faster on long logs."""
        return self.run_log(CallLog.from_calls(items)).outputs()

    def run_log(self, log: CallLog) -> RunResult:
        """``run`` on the array form of the calls (calllog.py), with array outputs: the
        batch path (batch.py)."""
        return run_log(self, log)


def spurious_response(config: EngineConfig, seconds: float = 4.0, channel: str = "accel") -> np.ndarray:
    """h of (13.3) for ``config`` (``responses.spurious_response``)."""
    return responses.spurious_response(Engine, config, seconds, channel)


def noise_response(config: EngineConfig, seconds: float = 4.0) -> tuple:
    """(S_p, S_v) of the detector-filtered F_hat for ``config`` (``responses.noise_response``)."""
    return responses.noise_response(Engine, config, seconds)


def spurious_taps(config: EngineConfig, tail: float = 1e-3) -> np.ndarray:
    """|h| cut to its taps for ``config`` (``responses.spurious_taps``)."""
    return responses.spurious_taps(Engine, config, tail)
