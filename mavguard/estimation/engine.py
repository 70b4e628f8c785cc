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

**One linear system.**  The observers, the response lags and the lag-aware filter's
prediction are all linear in the measured state y and the two commands u_fwd, u_0,
so the engine stacks their continuous-time models (uio.py, interval.py, rao.py,
model.lag_model, lagaware.axis_model) into one system X' = M X + N [y; u_fwd; u_0; 1]
and samples it exactly for each measured step (first-order hold on the inputs; the
lags feed the observers inside the system, so their outputs are not interpolated).
A step is then two matrix products plus a little scalar logic: ~30 us, small enough
to run on the daemon's forwarding thread and to replay long logs quickly.  The
standalone observer classes (uio.py, interval.py, rao.py) are the readable
reference implementations; the tests check the engine against them.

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

from .calllog import FORWARDED, RESTART, CallLog  # noqa: F401 - FORWARDED: the run() item tag, re-exported
from .detector import Detector, DetectorConfig
from .interval import IntervalObserver
from .lagaware import AxisModel, LagAwareDesign, attitude_accel, attitude_accel_many
from .linalg import expm
from .model import B, Envelope, Reference, VehicleModel, lag_model
from .rao import RAO
from .uio import UIO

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
    latency: float = 0.0  # guard -> vehicle setpoint latency to predict across [s]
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


@dataclass
class RunResult:
    """``Engine.run_log``'s outputs, one row per sample (the fields of ``Output``)."""

    t: np.ndarray
    flag: np.ndarray
    compensated: np.ndarray
    compensating: np.ndarray
    F_hat: np.ndarray
    u_c: np.ndarray
    e_p: np.ndarray
    x_tilde: np.ndarray
    r: np.ndarray
    upper: np.ndarray
    lower: np.ndarray
    sigma: np.ndarray
    restarted: np.ndarray

    @classmethod
    def empty(cls, m: int) -> "RunResult":
        z = lambda w: np.zeros((m, w))  # noqa: E731
        return cls(np.zeros(m), np.zeros(m, np.int64), np.zeros(m, bool), np.zeros(m, bool), z(3), z(3), z(3),
                   z(6), np.zeros(m), z(6), z(6), z(3), np.zeros(m, bool))

    def __len__(self) -> int:
        return int(self.t.shape[0])

    def put(self, k: int, o: Output) -> None:
        self.t[k], self.flag[k], self.compensated[k], self.compensating[k] = o.t, o.flag, o.compensated, o.compensating
        self.F_hat[k], self.u_c[k], self.e_p[k], self.x_tilde[k] = o.F_hat, o.u_c, o.e_p, o.x_tilde
        self.r[k], self.upper[k], self.lower[k], self.sigma[k], self.restarted[k] = \
            o.r, o.upper, o.lower, o.sigma, o.restarted

    def put_many(self, k0, t, flag, compensated, compensating, F_hat, u_c, e_p, x_tilde, r, upper, lower,
                 sigma) -> None:
        s = slice(k0, k0 + len(t))
        self.t[s], self.flag[s], self.compensated[s], self.compensating[s] = t, flag, compensated, compensating
        self.F_hat[s], self.u_c[s], self.e_p[s], self.x_tilde[s] = F_hat, u_c, e_p, x_tilde
        self.r[s], self.upper[s], self.lower[s], self.sigma[s] = r, upper, lower, sigma

    def output(self, k: int) -> Output:
        return Output(float(self.t[k]), int(self.flag[k]), bool(self.compensated[k]), bool(self.compensating[k]),
                      self.F_hat[k].copy(), self.u_c[k].copy(), self.e_p[k].copy(), self.x_tilde[k].copy(),
                      float(self.r[k]), self.upper[k].copy(), self.lower[k].copy(), self.sigma[k].copy(),
                      bool(self.restarted[k]))

    def outputs(self) -> list:
        return [self.output(k) for k in range(len(self))]


class _RefTable:
    """A CallLog's references as arrays for Eq. 5 on many rows, plus any Reference the
    engine already held (appended on first sight)."""

    def __init__(self, log: CallLog):
        self.log = log
        self.P, self.V, self.A = log.ref_p, log.ref_v, log.ref_a
        self._ids = {id(r): i for i, r in log._refs.items()}
        self._extra: dict[int, Reference] = {}
        self._prepare()

    def _prepare(self) -> None:
        self.has_p = ~np.isnan(self.P[:, 0])
        self.has_v = ~np.isnan(self.V[:, 0])
        self.has_a = ~np.isnan(self.A[:, 0])
        self.P0 = np.where(self.has_p[:, None], self.P, 0.0)
        self.V0 = np.where(self.has_v[:, None], self.V, 0.0)
        self.A0 = np.where(self.has_a[:, None], self.A, 0.0)

    def ref(self, i: int) -> Reference:
        r = self._extra.get(i)
        if r is None:
            r = self.log.reference(i)
            self._ids[id(r)] = i
        return r

    def index(self, ref: Optional[Reference]) -> int:
        """The row of ``ref`` (by identity), appended if it is not in the log."""
        if ref is None:
            return -1
        i = self._ids.get(id(ref))
        if i is None:
            row = lambda x: np.full((1, 3), np.nan) if x is None else np.asarray(x, float)[None, :]  # noqa: E731
            i = self.P.shape[0]
            self.P = np.vstack([self.P, row(ref.position)])
            self.V = np.vstack([self.V, row(ref.velocity)])
            self.A = np.vstack([self.A, row(ref.acceleration)])
            self._prepare()
            self._ids[id(ref)] = i
            self._extra[i] = ref
        return i

    def control(self, model: VehicleModel, X: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """``model.control`` for each (state, reference row), the same arithmetic."""
        hp = self.has_p[rows]
        out = -model.kp * (X[:, :3] - self.P0[rows]) - model.kv * (X[:, 3:] - self.V0[rows]) + self.A0[rows]
        if hp.all():
            return out
        nop = ~hp
        hv, ha = self.has_v[rows] & nop, self.has_a[rows] & nop
        if hv.any():
            out[hv] = -model.kv * (X[hv, 3:] - self.V[rows[hv]]) + self.A0[rows[hv]]
        acc = ha & ~hv
        if acc.any():
            out[acc] = self.A[rows[acc]]
        brake = nop & ~hv & ~ha
        if brake.any():
            out[brake] = -model.kv * X[brake, 3:]
        return out

    def position_error(self, X: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """e_p = p - p_d where the reference has a position, else 0 (as ``step``)."""
        hp = self.has_p[rows]
        d = X[:, :3] - self.P0[rows]
        return d if hp.all() else np.where(hp[:, None], d, 0.0)


def _take(events: list, t_mid: float, fwd):
    """The setpoint in force over a step whose middle is ``t_mid``: the last reported of
    those sent up to then (reports come in the order the setpoints were sent), and the
    rest of the queue."""
    keep = []
    for te, f in events:
        if te <= t_mid:
            fwd = f
        else:
            keep.append((te, f))
    return fwd, keep


class _System:
    """The stacked linear models, sampled exactly per step length (cached)."""

    def __init__(self):
        self.blocks: dict[str, slice] = {}
        self._M: list = []
        self._N: list = []
        self.n = 0
        self.M = self.N = None
        self._cache: dict[int, tuple] = {}

    def add(self, name: str, size: int) -> slice:
        s = slice(self.n, self.n + size)
        self.blocks[name] = s
        self.n += size
        return s

    def build(self, M: np.ndarray, N: np.ndarray) -> None:
        self.M, self.N = M, N

    def discrete(self, dt: float):
        key = int(round(dt * 1e6))
        hit = self._cache.get(key)
        if hit is not None:
            return hit
        h = key * 1e-6
        n, m = self.N.shape
        z = np.zeros((n + 2 * m, n + 2 * m))
        z[:n, :n] = self.M * h
        z[:n, n:n + m] = self.N * h
        z[n:n + m, n + m:] = np.eye(m)
        e = expm(z)
        phi, g0, g1 = e[:n, :n].copy(), e[:n, n:n + m].copy(), e[:n, n + m:].copy()
        # x1 = phi x0 + g0 w0 + g1 (w1 - w0) = phi x0 + (g0 - g1) w0 + g1 w1
        out = (phi, g0 - g1, g1)
        if len(self._cache) > 64:
            self._cache.clear()
        self._cache[key] = out
        return out


class Engine:
    def __init__(self, config: EngineConfig):
        self.cfg = config
        self.model = m = config.model
        g = config.gains
        # The reference implementations of the observers: they validate the gains
        # (Eq. 19, 21, Theorem 2, Theorem 3) and hold the models stacked below.
        self.uio = UIO(**{k: g["uio"][k] for k in ("R", "H", "L")})
        n_bar = config.noise_k * np.concatenate([np.full(3, config.sigma_p), np.full(3, config.sigma_v)])
        # The guard evaluates Eq. 5 on noisy telemetry; the vehicle on its own state:
        # the expectation is off by up to kp n_p + kv n_v.
        m_bar = config.accel_allowance + m.kp * n_bar[:3] + m.kv * n_bar[3:]
        self.interval = IntervalObserver(g["interval"]["Psi"], m.D, m.dd_lower, m.dd_upper,
                                         noise_bound=n_bar, accel_bound=m_bar)
        self.n_bar = n_bar
        self.rao = RAO(**{k: g["rao"][k] for k in ("L", "H1", "H2", "Gamma")}) if config.estimator == "rao" else None
        self.kf = None
        if config.estimator == "lagaware":
            self.kf = [AxisModel(m.lag.wn[i], m.lag.zeta[i], config.attack_omega, config.lagaware) for i in range(3)]
        self.detector = Detector(config.detector, config.sigma_p, config.rate, float(np.min(m.kp)))
        self._build()
        self.t: Optional[float] = None
        self.u_c = np.zeros(3)
        self.F_hat = np.zeros(3)
        self.last: Optional[Output] = None
        self.restarts = 0
        self.compensating = False
        self.sigma = np.zeros(3)
        self._switch = config.compensation == "ismsc" and config.rho > 0
        # d_p (the AUD's position-row part, D_p dd) from the UIO error at rest: the
        # position rows of R D dd = -(RA - L) x_tilde.  Its correction is kv (RA - L)_p x_tilde.
        self._aud_gain = (self.model.kv[:, None] * self.uio.M[:3, :]) if config.aud_compensation else None
        self._xy: dict = {}

    # -- the stacked system ---------------------------------------------------------
    def _build(self) -> None:
        m = self.model
        sysm = _System()
        s_uio = sysm.add("uio", 6)
        s_up = sysm.add("upper", 6)
        s_lo = sysm.add("lower", 6)
        lagged, Ml, Nl, Cl, Dl = lag_model(m.lag)
        nl = Ml.shape[0]
        s_lf = sysm.add("lag_fwd", nl)
        s_lr = sysm.add("lag_ref", nl)
        s_rao = sysm.add("rao", 9) if self.rao is not None else None
        s_kf = [sysm.add(f"kf{i}", ax.n) for i, ax in enumerate(self.kf)] if self.kf else []
        n = sysm.n
        ni = 13  # inputs: y (6), u_fwd (3), u_0 (3), 1
        M = np.zeros((n, n))
        N = np.zeros((n, ni))
        Y, UF, U0, ONE = slice(0, 6), slice(6, 9), slice(9, 12), slice(12, 13)
        # response lags (model.lag_model): l' = Ml l + Nl u;  a = Cl l + Dl u
        self._lagged, self._Cl, self._Dl = lagged, Cl, Dl
        M[s_lf, s_lf] = Ml
        N[s_lf, UF] = Nl
        M[s_lr, s_lr] = Ml
        N[s_lr, U0] = Nl

        def feed_a(rows: slice, Ba: np.ndarray) -> None:
            """Rows driven by Ba a, with a the forwarded command through the lag."""
            M[rows, s_lf] += Ba @ Cl
            N[rows, UF] += Ba @ Dl

        # UIO (Theorem 1): z' = (RA - L) z + ((RA - L) H + L) y
        M[s_uio, s_uio] = self.uio.M
        N[s_uio, Y] = self.uio.M @ self.uio.H + self.uio.L
        # interval observer (Theorem 2): x' = Psi x + L y + B a + w
        iv = self.interval
        for s, w in ((s_up, iv.w_upper), (s_lo, iv.w_lower)):
            M[s, s] = iv.Psi
            N[s, Y] = iv.L
            N[s, ONE] = w[:, None]
            feed_a(s, B)
        # RAO (Theorem 3): xi' = M xi + [[B], [0]] a + [[L'], [Gamma H2]] y
        if self.rao is not None:
            r = self.rao
            M[s_rao, s_rao] = r.M
            N[s_rao, Y] = np.vstack([r.L + B @ r.GH1, r.GH2])
            feed_a(s_rao, np.vstack([B, np.zeros((3, 3))]))
        # lag-aware filter, prediction part: s' = M_k s + N_k a_i
        for i, (s, ax) in enumerate(zip(s_kf, self.kf or [])):
            M[s, s] = ax.M
            e = np.zeros((1, 3))
            e[0, i] = 1.0
            feed_a(s, ax.Nvec[:, None] @ e)
        sysm.build(M, N)
        self.sys = sysm
        self.s_uio, self.s_up, self.s_lo, self.s_lf, self.s_lr = s_uio, s_up, s_lo, s_lf, s_lr
        self.s_rao, self.s_kf = s_rao, s_kf
        self.X = np.zeros(n)
        self._w = None  # the inputs at the start of the current step (after the last correction)
        self._x = None  # the state of the last sample
        self._ref_prev: Optional[Reference] = None  # the GCS's reference at the last sample
        self.fwd: Optional[Reference] = None  # the setpoint in force at the vehicle (forwarded())
        self._events: list = []  # (vehicle time, setpoint) sent since the last sample

    # -- the correction as the vehicle receives it -------------------------------
    def forward(self, ref: Reference, t: Optional[float] = None) -> Reference:
        """The setpoint to send in place of ``ref`` (unchanged when not compensating)."""
        if not self.compensating or not self.u_c.any():
            return ref
        u = self.u_c
        if self.cfg.delivery == "accel":
            # position + velocity + acceleration: both PX4 offboard and ArduPilot GUIDED
            # accept it; an absent velocity goes out as 0 (its meaning when absent).
            if ref.position is not None:
                return Reference.trusted(ref.position, ref.v(), ref.a() + u, ref.yaw)
            return ref.shifted(da=u)
        if ref.position is None:
            return ref.shifted(da=u)  # no position to offset: nothing better to do
        return ref.shifted(dp=u / self.model.kp)

    def _expected(self, x, fwd: Reference) -> np.ndarray:
        """Eq. 5 for the setpoint in force at the vehicle, less what the envelope clips.

        The vehicle executes sat(u_fwd + F_a); with the current estimate the clipped
        excess is s = (u_fwd + F_hat) - sat(u_fwd + F_hat), and the estimators are fed
        u_fwd - s so that their model saturates where the vehicle does.
        """
        u = self.model.control(x, fwd)
        env = self.cfg.envelope
        if env is None:
            return u
        net = u + self.F_hat
        clipped = env.clip(net)
        return u if clipped is net else u - (net - clipped)

    def forwarded(self, fwd: Reference, t: Optional[float] = None) -> None:
        """The setpoint the vehicle was sent (rewritten or not), at vehicle time ``t``.

        Call it for every setpoint that goes to the vehicle -- the GCS's as forwarded,
        and any the guard sends itself -- with the (estimated) vehicle time it was
        sent; ``t`` None: right after the last sample.  The observers then expect the
        vehicle to execute what it was actually sent: a correction that could not be
        delivered (fail-open, a signed frame) is not assumed delivered, and a replay
        that makes the same calls from the recording reaches the same state.

        Report them in the order they were sent.  Over the step from one sample to the
        next the setpoint in force is the last one sent before the middle of the step (a
        setpoint sent later counts from the next step on).  Until the first call the
        GCS's own reference is taken to be in force.
        """
        te = float(t) if t is not None else (self.t if self.t is not None else -math.inf)
        self._events.append((te, fwd))

    def _in_force(self, t_mid: float) -> Optional[Reference]:
        """Take the setpoints sent up to ``t_mid`` off the queue: the latest is in force."""
        if self._events:
            self.fwd, self._events = _take(self._events, t_mid, self.fwd)
        return self.fwd

    # -- one telemetry sample ----------------------------------------------------
    def restart(self) -> None:
        self.t = None
        self.u_c = np.zeros(3)
        self.F_hat = np.zeros(3)
        self.compensating = False
        self.sigma = np.zeros(3)
        self.detector.reset()
        self.restarts += 1

    def _initial_state(self, x, u_fwd, u_0) -> None:
        X = self.X = np.zeros(self.sys.n)  # a new array: earlier outputs hold views of the old one
        X[self.s_uio] = self.uio.R @ x
        X[self.s_up] = x + self.n_bar + self.interval.init_margin  # Eq. 26, C = I
        X[self.s_lo] = x - self.n_bar - self.interval.init_margin
        lf, lr = X[self.s_lf], X[self.s_lr]
        for j, i in enumerate(self._lagged):
            lf[2 * j] = u_fwd[i]
            lr[2 * j] = u_0[i]
        X[self.s_lf], X[self.s_lr] = lf, lr
        if self.s_rao is not None:
            X[self.s_rao.start:self.s_rao.start + 6] = x
        for i, (s, ax) in enumerate(zip(self.s_kf, self.kf or [])):
            st = np.zeros(ax.n)
            st[ax.idx["p"]] = x[i]
            st[ax.idx["v"]] = x[3 + i]
            X[s] = st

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
        u_0 = self.model.control(x, ref)
        X = self.X
        if self.t is None:
            fwd = self._in_force(t)
            u_fwd = self._expected(x, ref if fwd is None else fwd)
            w = np.concatenate([x, u_fwd, u_0, (1.0,)])
            self._initial_state(x, u_fwd, u_0)
            X = self.X
            dt = 0.0
        else:
            dt = t - self.t
            fwd = self._in_force(self.t + 0.5 * dt)
            # the command over the step, at both ends, for the setpoint in force
            self._w[6:9] = self._expected(self._x, self._ref_prev if fwd is None else fwd)
            u_fwd = self._expected(x, ref if fwd is None else fwd)
            w = np.concatenate([x, u_fwd, u_0, (1.0,)])
            phi, g0, g1 = self.sys.discrete(dt)
            X = self.X = phi @ X + g0 @ self._w + g1 @ w
        self.t = t
        # the forwarded command through the lag, now, and its rate
        lf = X[self.s_lf]
        a = self._Cl @ lf + self._Dl @ u_fwd
        a_rate = np.zeros(3)
        a0 = self._Cl @ X[self.s_lr] + self._Dl @ u_0
        for j, i in enumerate(self._lagged):
            a_rate[i] = lf[2 * j + 1]
        # estimates
        if self.rao is not None:
            xr = X[self.s_rao]
            F_hat = self.rao.GH1 @ (x - xr[:6]) + xr[6:]  # F_hat = Gamma H1 z_y + F_I (29)
        else:
            F_hat = self._kf_update(dt, x, a, a_rate, attitude)
        self.F_hat = F_hat
        x_tilde = self.uio.R @ x - X[self.s_uio]  # x - x_hat, x_hat = z + H x (18)
        upper, lower = X[self.s_up], X[self.s_lo]
        # r = max{max(y - n - xu), max(xl - y - n)}   (Property 4)
        r = float((np.maximum(x - upper, lower - x) - self.n_bar).max())
        e_p = x[:3] - ref.position if ref.position is not None else np.zeros(3)
        flag = self.detector.update(dt, e_p, x_tilde, r, self.compensating, F_hat)
        self._compensate(dt, x, a0, F_hat, x_tilde)
        self._w = w
        self._x = x
        self._ref_prev = ref
        out = Output(t, flag, self.detector.compensated, self.compensating, F_hat, self.u_c,
                     e_p, x_tilde, r, upper, lower, self.sigma, restarted)
        self.last = out
        return out


    # -- many samples at once (replay) ----------------------------------------------
    def run(self, items) -> list:
        """``step``, ``forwarded`` and ``restart`` for a sequence of items, in order: each
        item is a sample (t, p, v, ref, attitude), (FORWARDED, setpoint, t_sent) or None
        (a restart).  Returns the outputs of the samples: the same as calling ``step``
        for each, to floating-point round-off, much faster on long logs."""
        return self.run_log(CallLog.from_calls(items)).outputs()

    def run_log(self, log: CallLog) -> "RunResult":
        """``run`` on the array form of the calls (calllog.py), with array outputs.

        Between the events that make the chain nonlinear -- the envelope clipping, the
        step length changing, a restart -- the chain is one linear time-invariant
        recursion driven by known inputs (the samples and the setpoints in force), so a
        run of samples is computed with its inputs, commands and outputs as arrays and
        one matrix product per sample; detection and compensation, which do not feed
        back into the observers, follow on the arrays.  Anything else goes through
        ``step`` as usual, from the exact state before it.
        """
        log.check()
        m = len(log)
        res = RunResult.empty(m)
        tab = _RefTable(log)
        X6 = np.hstack([log.p, log.v]) if m else np.zeros((0, 6))
        T = log.t.tolist()
        # plain lists: the per-sample loops below index them one element at a time
        evb, evr, evt = log.ev_before.tolist(), log.ev_ref.tolist(), log.ev_t.tolist()
        lists = (T, evb, evr, evt, (~np.isnan(log.att[:, 0])).tolist() if m else [])
        e, ne = 0, len(evt)
        k, hold = 0, 0
        while True:
            while e < ne and evb[e] == k:  # the calls before sample k
                i = evr[e]
                if i == RESTART:
                    self.restart()
                else:
                    te = evt[e]
                    self.forwarded(tab.ref(i), None if te != te else te)
                e += 1
            if k >= m:
                break
            j = k
            if hold <= 0 and self.t is not None and self._w is not None:
                j, e = self._fast_log(log, tab, X6, lists, k, e, res)
                if j < m and self._fast_stopped:
                    hold = self.FAST_MIN
            if j == k:
                res.put(k, self.step(T[k], X6[k, :3], X6[k, 3:], tab.ref(int(log.ref[k])), log.attitude(k)))
                j = k + 1
                hold -= 1
            k = j
        return res

    FAST_MIN, FAST_MAX = 8, 2048
    _fast_stopped = False

    def _fast_log(self, log: CallLog, tab: "_RefTable", X6, lists, k0: int, e0: int, res) -> tuple:
        """A run of samples from ``k0`` on the linear path (the calls before ``k0`` are
        made); return the next sample index and the next call index."""
        cfg, det = self.cfg, self.detector
        self._fast_stopped = True
        if not det.armed:
            return k0, e0  # the warm-up goes sample by sample
        T, evb, evr, evt, with_att = lists
        t_prev = self.t
        dt = T[k0] - t_prev
        if not 0 < dt <= cfg.max_gap:
            return k0, e0
        key = int(round(dt * 1e6))
        att_all = log.att
        has_att = with_att[k0]
        # the steps of the run, and for each the setpoint in force over the step before
        # it (the last one sent up to its middle), as step() would take them off the queue
        ne, n_all = len(evt), len(T)
        pending = [(te, tab.index(f)) for te, f in self._events]
        fwd = -1 if self.fwd is None else tab.index(self.fwd)
        in_force, snaps = [], []
        e, k, t_last = e0, k0, t_prev
        while k < n_all and k - k0 < self.FAST_MAX:
            e1 = e
            if k > k0:
                while e1 < ne and evb[e1] == k and evr[e1] != RESTART:
                    e1 += 1
                if e1 < ne and evb[e1] == k:
                    break  # a restart before sample k: step() handles it
            tk = T[k]
            if int(round((tk - t_last) * 1e6)) != key or with_att[k] != has_att:
                break
            for q in range(e, e1):
                te = evt[q]
                pending.append((t_last if te != te else te, evr[q]))
            mid = t_last + 0.5 * (tk - t_last)  # the arithmetic of step(), to the last bit
            if pending:
                fwd, pending = _take(pending, mid, fwd)
            in_force.append(fwd)
            snaps.append((fwd, tuple(pending), e1))
            e, t_last = e1, tk
            k += 1
        m = len(in_force)
        if m < self.FAST_MIN:
            return k0, e0
        Tr = log.t[k0:k0 + m]
        Xm = X6[k0:k0 + m]
        if not np.all(np.isfinite(Xm)):
            return k0, e0
        R = log.ref[k0:k0 + m]
        F = np.array(in_force, dtype=np.int64)
        U0 = tab.control(self.model, Xm, R)
        ends = np.where(F >= 0, F, R)
        UF = tab.control(self.model, Xm, ends)  # the command at the end of each step
        Xs0 = np.vstack([self._x[None, :], Xm[:-1]])  # the state at the start of each step
        starts = np.empty(m, dtype=np.int64)
        starts[1:] = np.where(F[1:] >= 0, F[1:], R[:-1])
        starts[0] = F[0] if F[0] >= 0 else tab.index(self._ref_prev)
        UA = tab.control(self.model, Xs0, starts)  # the command at the start of each step
        W = np.empty((m, 13))
        W[:, :6], W[:, 6:9], W[:, 9:12], W[:, 12] = Xm, UF, U0, 1.0
        Wp = np.empty((m, 13))
        Wp[0] = self._w
        Wp[1:] = W[:-1]
        Wp[:, 6:9] = UA
        phi, g0, g1 = self.sys.discrete(key * 1e-6)
        Bk = Wp @ g0.T + W @ g1.T  # X_k = phi X_k-1 + Bk[k]
        Xs = np.empty((m, self.sys.n))
        if self.kf is None:
            X = self.X
            for k in range(m):
                X = phi @ X + Bk[k]
                Xs[k] = X
            xr = Xs[:, self.s_rao]
            Fh = (Xm - xr[:, :6]) @ self.rao.GH1.T + xr[:, 6:]
        else:
            Fh = self._fast_kf(phi, Bk, Xm, UF, att_all[k0:k0 + m] if has_att else None, key * 1e-6, Xs)
            if Fh is None:
                return k0, e0
        # the envelope: the first sample whose command (at the step, or after the
        # setpoints that followed it) the vehicle would clip
        stop = m
        if cfg.envelope is not None:
            Fprev = np.vstack([self.F_hat[None, :], Fh[:-1]])  # both ends use F_hat of the step before
            bad = self._clips(UF + Fprev) | self._clips(UA + Fprev)
            if bad.any():
                stop = int(np.argmax(bad))
        if stop == 0:
            return k0, e0
        if stop == m:
            self._fast_stopped = False
        m = stop
        Xm, Tr, R = Xm[:m], Tr[:m], R[:m]
        x_tilde = Xm @ self.uio.R.T - Xs[:m, self.s_uio]
        up, lo = Xs[:m, self.s_up], Xs[:m, self.s_lo]
        r = (np.maximum(Xm - up, lo - Xm) - self.n_bar).max(axis=1)
        EP = tab.position_error(Xm, R)
        a0 = Xs[:m, self.s_lr] @ self._Cl.T + U0[:m] @ self._Dl.T
        Fh = Fh[:m]
        Fpred = self._predicted_many(Xs[:m], key * 1e-6)
        flags, ev, att, ep_f = det.update_many(key * 1e-6, EP, x_tilde, r, Fh)
        comp, comp_before, uc, sig = self._compensate_many(key * 1e-6, Xm, a0, Fh, Fpred, ev, att, x_tilde)
        compd = np.asarray(att, bool) & comp_before & (ep_f <= det.thresholds["eps"])
        res.put_many(k0, Tr, flags, compd, comp, Fh, uc, EP, x_tilde, r, up, lo, sig)
        det.compensated = bool(compd[-1])
        q = m - 1
        self.X = Xs[q].copy()
        self.t, self.F_hat = float(Tr[q]), Fh[q]
        self._w, self._x, self._ref_prev = W[q].copy(), Xm[q].copy(), tab.ref(int(R[q]))
        # the setpoints the queue held after the last step: what step() would have left there
        f, pend, e_next = snaps[q]
        self.fwd = None if f < 0 else tab.ref(f)
        self._events = [(te, tab.ref(i)) for te, i in pend]
        self.last = res.output(k0 + q)
        return k0 + m, e_next

    def _clips(self, net: np.ndarray) -> np.ndarray:
        env = self.cfg.envelope
        az = net[:, 2]
        azc = np.clip(az, env.az_min, env.az_max)
        lim = (9.80665 - azc) * math.tan(env.max_tilt)
        h = np.hypot(net[:, 0], net[:, 1])
        return (azc != az) | ((h > lim) & (lim > 0))

    def _predicted_many(self, Xs: np.ndarray, dt: float) -> np.ndarray:
        """``_predicted_attack`` for each row of states."""
        if self.kf is None or self.cfg.predict == "none":
            return None  # no prediction: the estimate itself
        tau = 0.5 * dt + self.cfg.latency
        iF, iFd, ih, ihd, w = self._pred_idx
        f = Xs[:, iF] + (Xs[:, iFd] * tau if self.cfg.predict == "full" else 0.0)
        if ih is not None:
            f = f + Xs[:, ih] * np.cos(w * tau) + Xs[:, ihd] / w * np.sin(w * tau)
        return f

    def _compensate_many(self, dt, Xm, a0, Fh, Fpred, ev, att, x_tilde):
        """``_compensate`` over a run: engagement from the detector's evidence, then the
        ISMSC of each engaged stretch on the arrays (sigma by a trapezoid cumulative sum)."""
        cfg = self.cfg
        m = Xm.shape[0]
        comp = np.zeros(m, bool)
        before = np.zeros(m, bool)
        uc = np.zeros((m, 3))
        sig = np.zeros((m, 3))
        if cfg.compensation == "none":
            self._v_prev, self._a0_prev = None, None
            if m:
                self._v_prev, self._a0_prev = Xm[-1, 3:].copy(), a0[-1]
            return comp, before, uc, np.tile(self.sigma, (m, 1))
        th = cfg.engage_threshold
        big = np.any(np.abs(Fh) > th, axis=1)
        evidence = np.asarray(ev) | np.asarray(att) | big
        u_aud = x_tilde @ self._aud_gain.T if self._aud_gain is not None else None
        if u_aud is not None:
            a0 = a0 + u_aud  # the integrand of sigma: the command the guard means
        V = Xm[:, 3:]
        on = self.compensating
        starts = []  # (k, v0, a0_prev, integral) for each stretch that runs in this run
        if on:
            starts.append((0, self._v0, self._a_prev, self._int))
        for k in range(m):
            before[k] = on
            if evidence[k] and not on:
                on = True
                v0 = self._v_prev if k == 0 else V[k - 1]
                ap = self._a0_prev if k == 0 else a0[k - 1]
                starts.append((k, v0 if v0 is not None else V[k], ap if ap is not None else a0[k], np.zeros(3)))
            elif not evidence[k] and on and not att[k]:
                on = False
            comp[k] = on
        Fp = Fh if Fpred is None else Fpred
        for q, (k0, v0, ap, integral) in enumerate(starts):
            k1 = k0
            while k1 < m and comp[k1]:
                k1 += 1
            if k1 == k0:
                continue
            prev = np.vstack([ap[None, :], a0[k0:k1 - 1]])
            I = integral + np.cumsum(0.5 * dt * (prev + a0[k0:k1]), axis=0)
            S = (V[k0:k1] - v0) - I
            u = -Fp[k0:k1]
            if u_aud is not None:
                u = u + u_aud[k0:k1]
            if self._switch:
                nrm = np.maximum(np.sqrt((S * S).sum(axis=1)), cfg.phi)
                u = u - cfg.rho * S / nrm[:, None]
            un = np.sqrt((u * u).sum(axis=1))
            big_u = un > cfg.u_max
            u[big_u] *= (cfg.u_max / un[big_u])[:, None]
            uc[k0:k1], sig[k0:k1] = u, S
            if k1 == m:  # still engaged at the end of the run
                self._v0, self._int, self._a_prev = v0, I[-1], a0[k1 - 1]
        self.compensating = bool(comp[-1])
        if self.compensating:
            self.u_c, self.sigma = uc[-1], sig[-1]
        else:
            self.u_c, self.sigma = np.zeros(3), np.zeros(3)
            sig[~comp] = 0.0
        self._v_prev, self._a0_prev = V[-1].copy(), a0[-1]
        return comp, before, uc, np.where(comp[:, None], sig, 0.0)

    def _fast_kf(self, phi, Bk, Xm, U0, att, dt, Xs):
        """The lag-aware filter on the linear path: the vertical axis and the lags first
        (they depend on nothing else), then the attitude-derived measurements, then
        the whole system with the measurement updates folded into the recursion."""
        n = self.sys.n
        sz = self.s_kf[2]
        pre = np.zeros(n, bool)
        pre[self.s_lf] = True
        pre[sz] = True
        if np.any(phi[np.ix_(pre, ~pre)]):
            return None  # the vertical filter or the lags depend on other states
        m = Xm.shape[0]
        idx = np.flatnonzero(pre)
        phi_p = phi[np.ix_(idx, idx)]
        Bp = Bk[:, idx]
        loc = {j: q for q, j in enumerate(idx)}
        zsl = np.array([loc[j] for j in range(sz.start, sz.stop)])
        kz = self.kf[2]
        Kz, Cz = kz.steady_gain(dt, 2)
        Pp = np.empty((m, idx.size))
        Xp = self.X[idx]
        Yz = Xm[:, [2, 5]]
        # the vertical update folded in: X+ = Apost (phi X + b) + Kbar y
        Ap = np.eye(idx.size)
        Ap[np.ix_(zsl, zsl)] -= Kz @ Cz
        Kp_ = np.zeros((idx.size, 2))
        Kp_[zsl] = Kz
        phi_pf = Ap @ phi_p
        Cp = Bp @ Ap.T + Yz @ Kp_.T
        for k in range(m):
            Xp = phi_pf @ Xp + Cp[k]
            Pp[k] = Xp
        kzi = kz.idx
        Fz = Pp[:, zsl[kzi["F"]]] + (Pp[:, zsl[kzi["h"]]] if "h" in kzi else 0.0)
        lf = Pp[:, [loc[j] for j in range(self.s_lf.start, self.s_lf.stop)]]
        A = lf @ self._Cl.T + U0 @ self._Dl.T  # the forwarded command through the lag
        A_rate = np.zeros((m, 3))
        for j, i in enumerate(self._lagged):
            A_rate[:, i] = lf[:, 2 * j + 1]
        kx, ky = self.kf[0], self.kf[1]
        use_att = att is not None and kx.lagged and ky.lagged
        if use_att:
            acc, acc_rate = attitude_accel_many(att, A[:, 2] + Fz)
            Z = np.empty((m, 8))
            Z[:, 0], Z[:, 1], Z[:, 4], Z[:, 5] = Xm[:, 0], Xm[:, 3], Xm[:, 1], Xm[:, 4]
            Z[:, 2], Z[:, 3] = acc[:, 0] - A[:, 0], acc_rate[:, 0] - A_rate[:, 0]
            Z[:, 6], Z[:, 7] = acc[:, 1] - A[:, 1], acc_rate[:, 1] - A_rate[:, 1]
            K, C = self._xy_gain(dt, 4)
        else:
            Z = Xm[:, [0, 3, 1, 4]]
            K, C = self._xy_gain(dt, 2)
        # fold the updates: X+ = Apost (phi X + b) + Kbar z
        sxy = slice(self.s_kf[0].start, self.s_kf[1].stop)
        Apost = np.eye(n)
        Apost[sxy, sxy] -= K @ C
        Apost[sz, sz] -= Kz @ Cz
        Kbar_xy = np.zeros((n, K.shape[1]))
        Kbar_xy[sxy] = K
        Kbar_z = np.zeros((n, 2))
        Kbar_z[sz] = Kz
        phi_f = Apost @ phi
        Ck = Bk @ Apost.T + Z @ Kbar_xy.T + Yz @ Kbar_z.T
        X = self.X
        for k in range(m):
            X = phi_f @ X + Ck[k]
            Xs[k] = X
        F = np.empty((m, 3))
        for i in (0, 1):
            st, ki = Xs[:, self.s_kf[i]], self.kf[i].idx
            F[:, i] = st[:, ki["F"]] + (st[:, ki["h"]] if "h" in ki else 0.0)
        F[:, 2] = Xs[:, sz][:, kzi["F"]] + (Xs[:, sz][:, kzi["h"]] if "h" in kzi else 0.0)
        return F

    def _kf_update(self, dt, x, a, a_rate, attitude) -> np.ndarray:
        """Measurement update of the lag-aware filter (steady-state gain for this step
        length), the vertical axis first: the attitude gives the horizontal
        acceleration only once the thrust, i.e. the vertical acceleration, is known."""
        X = self.X
        kx, ky, kz = self.kf
        sz = self.s_kf[2]
        if dt > 0:
            K, C = kz.steady_gain(dt, 2)
            st = X[sz]
            X[sz] = st + K @ (np.array((x[2], x[5])) - C @ st)
        st = X[sz]
        Fz = st[kz.idx["F"]] + (st[kz.idx["h"]] if "h" in kz.idx else 0.0)
        if dt > 0:
            z = [x[0], x[3], x[1], x[4]]
            rows = 2
            if attitude is not None and kx.lagged and ky.lagged:
                acc, acc_rate = attitude_accel(attitude[:3], attitude[3:6], a[2] + Fz)
                g, gd = acc - a, acc_rate - a_rate
                z = [x[0], x[3], g[0], gd[0], x[1], x[4], g[1], gd[1]]
                rows = 4
            K, C = self._xy_gain(dt, rows)
            sxy = slice(self.s_kf[0].start, self.s_kf[1].stop)
            st = X[sxy]
            X[sxy] = st + K @ (np.array(z) - C @ st)
        F = np.empty(3)
        for i in (0, 1):
            st, k = X[self.s_kf[i]], self.kf[i].idx
            F[i] = st[k["F"]] + (st[k["h"]] if "h" in k else 0.0)
        F[2] = Fz
        return F

    def _xy_gain(self, dt: float, rows: int):
        """The x and y gains stacked block-diagonally (one product for both axes)."""
        key = (int(round(dt * 1e6)), rows)
        hit = self._xy.get(key)
        if hit is None:
            kx, ky = self.kf[0], self.kf[1]
            rx = rows if kx.lagged else 2
            ry = rows if ky.lagged else 2
            (Kx, Cx), (Ky, Cy) = kx.steady_gain(dt, rx), ky.steady_gain(dt, ry)
            K = np.zeros((kx.n + ky.n, rx + ry))
            C = np.zeros((rx + ry, kx.n + ky.n))
            K[:kx.n, :rx], K[kx.n:, rx:] = Kx, Ky
            C[:rx, :kx.n], C[rx:, kx.n:] = Cx, Cy
            hit = (K, C)
            if len(self._xy) > 64:
                self._xy.clear()
            self._xy[key] = hit
        return hit

    def _predicted_attack(self, dt: float) -> np.ndarray:
        """F_hat held until the next sample: aim at the middle of it, plus the latency."""
        if self.kf is None or self.cfg.predict == "none":
            return self.F_hat
        tau = 0.5 * dt + self.cfg.latency
        X = self.X
        iF, iFd, ih, ihd, w = self._pred_idx
        f = X[iF] + (X[iFd] * tau if self.cfg.predict == "full" else 0.0)
        if ih is not None:
            f = f + X[ih] * np.cos(w * tau) + X[ihd] / w * np.sin(w * tau)
        return f

    @property
    def _pred_idx(self):
        idx = getattr(self, "_pred_idx_cache", None)
        if idx is None:
            s, ax = self.s_kf, self.kf
            iF = np.array([s[i].start + ax[i].idx["F"] for i in range(3)])
            iFd = np.array([s[i].start + ax[i].idx["Fd"] for i in range(3)])
            ih = ihd = None
            w = ax[0].omega
            if "h" in ax[0].idx:
                ih = np.array([s[i].start + ax[i].idx["h"] for i in range(3)])
                ihd = np.array([s[i].start + ax[i].idx["hd"] for i in range(3)])
            idx = self._pred_idx_cache = (iF, iFd, ih, ihd, w)
        return idx

    def _compensate(self, dt: float, x, a0, F_hat, x_tilde) -> None:
        """Engagement and the integral sliding mode controller (Pan et al., Eq. 37-39).

        Error system (37), e = x - x_d, A_bar = [[0, I], [Kp, Kv]]:
            e' = A_bar e + B (F_a + u_c) + D dd
        Sliding variable (38), W = (B'B)^-1 B' = [0, I]:
            sigma = W e(t) - W e(t0) - W int_t0^t A_bar e
        W e - W int A_bar e = e_v - int (Kp e_p + Kv e_v) = v - v_d - int (u_0 - a_d), so
            sigma = (v - v(t0)) - int_t0^t u_0
        whenever the reference is consistent (a_d = v_d'); this form needs only the
        measured velocity and the guard's u_0, and stays right for position-only or
        position+velocity setpoints (the paper's form would count the missing
        feed-forward as an attack).  sigma' = F_a + u_c + W D dd.
        Control (39) with a boundary layer phi against chattering:
            u_c = -rho (W B)^-1 sigma / max(|sigma|, phi) - F_hat
        Inside the layer the switching term is the linear feedback -(rho/phi) sigma
        (config.sliding_bandwidth chooses rho/phi).  ``estimate`` drops the switching
        term (u_c = -F_hat); |u_c| is limited to u_max.
        """
        cfg, det = self.cfg, self.detector
        if cfg.compensation == "none":
            return
        # Compensation engages on the first sample of attack evidence, before the
        # flag's persistence confirms it: F_hat is ~0 without an attack, so an early
        # start costs nothing, and every sample of delay lets the attack push the
        # vehicle.  The sliding surface starts at the previous (clean) sample, so
        # sigma holds the whole impulse the attack gave since then (Eq. 38, t0 = t_k-1).
        th = cfg.engage_threshold
        big = abs(F_hat[0]) > th[0] or abs(F_hat[1]) > th[1] or abs(F_hat[2]) > th[2]
        evidence = det.evidence or det.attack or big
        v = x[3:]
        # the command the guard means the vehicle to follow: the GCS's, plus the AUD
        # correction (integrated into sigma with it, so the ISMSC does not undo it)
        u_aud = self._aud_gain @ x_tilde if self._aud_gain is not None else None
        g = a0 if u_aud is None else a0 + u_aud
        if evidence and not self.compensating and det.armed:
            self.compensating = True
            self._v0 = self._v_prev if self._v_prev is not None else v
            self._int = np.zeros(3)
            self._a_prev = self._a0_prev if self._a0_prev is not None else g
        elif not evidence and self.compensating and not det.attack:
            self.compensating = False
            self.u_c = np.zeros(3)
            self.sigma = np.zeros(3)
        if self.compensating:
            # sigma = (v - v(t0)) - int u_0, trapezoid over the measured step   (38)
            self._int = self._int + 0.5 * dt * (self._a_prev + g)
            self._a_prev = g
            self.sigma = (v - self._v0) - self._int
            u = -self._predicted_attack(dt)
            if u_aud is not None:
                u = u + u_aud
            if self._switch:
                # -rho (WB)^-1 sigma / max(|sigma|, phi)   (39), WB = I
                sg = self.sigma
                u = u - cfg.rho * sg / max(math.sqrt(sg[0] * sg[0] + sg[1] * sg[1] + sg[2] * sg[2]), cfg.phi)
            nrm = math.sqrt(u[0] * u[0] + u[1] * u[1] + u[2] * u[2])
            if nrm > cfg.u_max:
                u = u * (cfg.u_max / nrm)
            self.u_c = u
        self._v_prev, self._a0_prev = v, g

    _v_prev = None
    _a0_prev = None
