"""The translational model of Pan et al. (Eq. 16) and the vehicle's position controller (Eq. 5).

Frame: MAVLink local NED (z down, gravity +z), SI units, accelerations throughout
(the paper's F_a is written as a force in Eq. 7 but enters the model as F_a/m; here
it is an acceleration from the start).  The paper writes z up; ``frames`` converts.

    x = [p; v] in R^6,    x' = A x + B (u_0 + u_c + F_a) + D dd,    y = C x
    A = [[0, I3], [0, 0]] (6x6),  B = [[0], [I3]] (6x3),  C = I6,  D (6x3).

C = I6: LOCAL_POSITION_NED carries both position and velocity, and every observer
needs velocity (docs/theory.md, section 2).

The position controller is Eq. 5 with positive gains kp, kv (the paper's
Kp = -diag(kp), Kv = -diag(kv), e_p = p - p_d):

    u = -kp (p - p_sp) - kv (v - v_sp) + a_sp,

with PX4's meaning of absent fields (see ``Reference``).  ``ResponseLag`` models the
vehicle's achieved acceleration as a lagged copy of the commanded one: a point
mass has none; a multirotor's attitude loop puts a second-order lag on x and y.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from .linalg import Scalar, ShapeError, as_matrix, as_vector, columns

I3 = np.eye(3)
Z3 = np.zeros((3, 3))
A = np.block([[Z3, I3], [Z3, Z3]])
B = np.vstack([Z3, I3])
C = np.eye(6)


def _opt_vec(value, name: str) -> Optional[np.ndarray]:
    if value is None:
        return None
    return as_vector(value, 3, name)


@dataclass(frozen=True)
class Reference:
    """A setpoint as the vehicle interprets it: each field present (array) or absent (None).

    PX4 offboard semantics, which ArduPilot GUIDED shares for the combinations it
    accepts: with a position, an absent velocity or acceleration is a zero
    feed-forward; without a position the velocity loop runs alone; with only an
    acceleration the vehicle follows it open loop; with nothing it brakes.
    """

    position: Optional[np.ndarray] = None
    velocity: Optional[np.ndarray] = None
    acceleration: Optional[np.ndarray] = None
    yaw: Optional[float] = None

    def __post_init__(self):
        object.__setattr__(self, "position", _opt_vec(self.position, "position"))
        object.__setattr__(self, "velocity", _opt_vec(self.velocity, "velocity"))
        object.__setattr__(self, "acceleration", _opt_vec(self.acceleration, "acceleration"))

    @classmethod
    def trusted(cls, position, velocity, acceleration, yaw=None) -> "Reference":
        """Construct without validation from float 3-arrays (or None) the caller has
        already checked: the guard builds one per forwarded setpoint, on the hot path."""
        obj = object.__new__(cls)
        d = obj.__dict__  # the fields a frozen dataclass keeps, set as its __setattr__ would (2.5x faster)
        d["position"] = position
        d["velocity"] = velocity
        d["acceleration"] = acceleration
        d["yaw"] = yaw
        return obj

    def p(self) -> np.ndarray:
        return self.position if self.position is not None else np.zeros(3)

    def v(self) -> np.ndarray:
        return self.velocity if self.velocity is not None else np.zeros(3)

    def a(self) -> np.ndarray:
        return self.acceleration if self.acceleration is not None else np.zeros(3)

    @property
    def has_position(self) -> bool:
        return self.position is not None

    def shifted(self, dp=None, dv=None, da=None) -> "Reference":
        """The same setpoint with offsets added; an offset on an absent field makes it present."""
        pos = self.position if dp is None else self.p() + dp
        vel = self.velocity if dv is None else self.v() + dv
        acc = self.acceleration if da is None else self.a() + da
        return Reference.trusted(pos, vel, acc, self.yaw)


@dataclass(frozen=True)
class ResponseLag:
    """Achieved acceleration as a second-order lag of the commanded one, per axis.

        a'' = wn^2 (u - a) - 2 zeta wn a'

    ``wn`` of 0 (or None) on an axis means no lag there (a = u).  Identified from a
    step response of the vehicle's closed loop (``mavguard design --identify``),
    never guessed: underestimating the lag is the dangerous side.
    """

    wn: tuple = (0.0, 0.0, 0.0)
    zeta: tuple = (0.7, 0.7, 0.7)

    def __post_init__(self):
        wn = as_vector([0.0 if w is None else w for w in np.atleast_1d(self.wn)], 3, "lag wn")
        zeta = as_vector(self.zeta, 3, "lag zeta")
        if np.any(wn < 0) or np.any(zeta <= 0):
            raise ShapeError("lag wn must be >= 0 and zeta > 0")
        object.__setattr__(self, "wn", tuple(float(w) for w in wn))
        object.__setattr__(self, "zeta", tuple(float(z) for z in zeta))

    @property
    def active(self) -> bool:
        return any(w > 0 for w in self.wn)


@dataclass
class VehicleModel:
    """Everything the guard assumes about the vehicle (from configuration)."""

    kp: np.ndarray = field(default_factory=lambda: np.array([6.0, 6.0, 6.0]))
    kv: np.ndarray = field(default_factory=lambda: np.array([8.0, 8.0, 15.0]))
    # The paper's D = [0.2, 0.2, 0.1, 0.1, 0.2, 0.1]^T read as [diag(0.2, 0.2, 0.1);
    # diag(0.1, 0.2, 0.1)] in its z-up frame, rotated to NED (x and y swap).
    D: np.ndarray = field(default_factory=lambda: np.vstack([np.diag([0.2, 0.2, 0.1]),
                                                             np.diag([0.2, 0.1, 0.1])]))
    dd_lower: np.ndarray = field(default_factory=lambda: np.full(3, -0.8))
    dd_upper: np.ndarray = field(default_factory=lambda: np.full(3, 0.8))
    lag: ResponseLag = field(default_factory=ResponseLag)
    # The autopilot's controller structure beyond Eq. 5 (docs/theory.md, section 13):
    # "paper" (Eq. 5 alone), "px4" (PositionControl: P to a limited velocity setpoint,
    # velocity PID) or "ardupilot" (AC_PosControl: shaped target, sqrt controller, PID).
    structure: str = "paper"
    ki: np.ndarray = field(default_factory=lambda: np.zeros(3))  # velocity-loop integral gain [1/s^2]
    kd: np.ndarray = field(default_factory=lambda: np.zeros(3))  # velocity-loop derivative gain [1]
    kd_lp: float = 5.0  # the derivative's low-pass cutoff [Hz] (PX4 MPC_VELD_LP; velloop.py)
    vel_max: np.ndarray = field(default_factory=lambda: np.full(3, np.inf))  # (horizontal, up, down) [m/s]
    # PX4's horizontal thrust margin as a share of the maximum thrust, MPC_THR_XY_MARG /
    # MPC_THR_MAX (PX4's defaults 0.3 / 1; not read from the vehicle yet, like kd_lp): the
    # envelope's thrust saturation for the structure "px4" (Envelope.xy_margin)
    thr_xy_margin: float = 0.3
    accel_max_xy: float = np.inf  # horizontal acceleration limit of the shaping (ArduPilot) [m/s^2]
    jerk_max_xy: float = np.inf  # horizontal jerk limit of the shaping (ArduPilot) [m/s^3]
    accel_max_z: float = np.inf  # vertical acceleration limit of the shaping (ArduPilot WPNAV_ACCEL_Z) [m/s^2]
    jerk_max_z: float = np.inf  # vertical jerk limit of the shaping (ArduPilot PSC_JERK_Z) [m/s^3]

    STRUCTURES = ("paper", "px4", "ardupilot")

    def __post_init__(self):
        self.kp = as_vector(self.kp, 3, "kp")
        self.kv = as_vector(self.kv, 3, "kv")
        if self.structure not in self.STRUCTURES:
            raise ShapeError(f"structure must be one of {', '.join(self.STRUCTURES)}, got {self.structure!r}")
        self.ki = as_vector(self.ki, 3, "ki")
        self.kd = as_vector(self.kd, 3, "kd")
        self.vel_max = np.asarray(self.vel_max, dtype=float).reshape(3)
        if np.any(self.ki < 0) or np.any(self.kd < 0) or np.any(~(self.vel_max > 0)) or not self.kd_lp >= 0:
            raise ShapeError("ki and kd must be >= 0, vel_max > 0 and kd_lp >= 0")
        if not 0.0 <= self.thr_xy_margin <= 1.0:
            raise ShapeError("thr_xy_margin must be in [0, 1]")
        if np.any(self.kp <= 0) or np.any(self.kv <= 0):
            raise ShapeError("kp and kv must be positive (the paper's Kp = -diag(kp), Kv = -diag(kv))")
        self.D = as_matrix(self.D, (6, None), "D")
        q = self.D.shape[1]
        self.dd_lower = as_vector(self.dd_lower, q, "dd_lower")
        self.dd_upper = as_vector(self.dd_upper, q, "dd_upper")
        if np.any(self.dd_lower > self.dd_upper):
            raise ShapeError("dd_lower must not exceed dd_upper")
        if not isinstance(self.lag, ResponseLag):
            self.lag = ResponseLag(**dict(self.lag))

    @property
    def K(self) -> np.ndarray:
        """State feedback of Eq. 5 (3x6): u = K (x - x_sp) + a_sp."""
        return np.hstack([-np.diag(self.kp), -np.diag(self.kv)])

    @property
    def A_bar(self) -> np.ndarray:
        """Closed-loop error matrix of Eq. 37: [[0, I], [Kp, Kv]] with Kp = -diag(kp)."""
        return A + B @ self.K

    def control(self, x: np.ndarray, ref: Reference) -> np.ndarray:
        """Eq. 5: the acceleration the vehicle commands for state ``x`` tracking ``ref``."""
        t = self.__dict__.get("_terms")
        if t is None or t.kp is not self.kp or t.kv is not self.kv:
            t = self._terms = ControlTerms(self.kp, self.kv)
        return control(x, t.of(ref))

    def attack_effect(self, ref: Reference, dp, dv=None, da=None) -> np.ndarray:
        """F_a (an acceleration) produced by tampering ``ref`` by (dp, dv, da).

        Eq. 7 with consistent signs: tampering p_d by delta changes Eq. 5's demand by
        -Kp delta - Kv delta' + delta'' = kp delta + kv delta' + delta''
        (the paper prints +Kp delta + Kv delta' + delta'', which has the wrong sign
        for its own Kp < 0).  Only fields the setpoint carries are tampered.
        """
        out = np.zeros(3)
        if ref.position is not None:
            out += self.kp * np.asarray(dp, float)
        if dv is not None and ref.velocity is not None:
            out += self.kv * np.asarray(dv, float)
        if da is not None and ref.acceleration is not None:
            out += np.asarray(da, float)
        return out


def lag_model(lag: ResponseLag):
    """The response lag as a linear system: l' = M l + N u, achieved a = C l + D u.

    Per lagged axis i two states [a_i; a_i']:  a_i'' = wn^2 (u_i - a_i) - 2 zeta wn a_i';
    an axis without lag passes u through (D_ii = 1).  Returns (axes, M, N, C, D) with
    ``axes`` the lagged axis indices.
    """
    axes = [i for i in range(3) if lag.wn[i] > 0]
    k = len(axes)
    M = np.zeros((2 * k, 2 * k))
    N = np.zeros((2 * k, 3))
    C = np.zeros((3, 2 * k))
    D = np.eye(3)
    for j, i in enumerate(axes):
        wn, z = lag.wn[i], lag.zeta[i]
        M[2 * j, 2 * j + 1] = 1.0
        M[2 * j + 1, 2 * j] = -wn * wn
        M[2 * j + 1, 2 * j + 1] = -2.0 * z * wn
        N[2 * j + 1, i] = wn * wn
        C[i, 2 * j] = 1.0
        D[i, i] = 0.0
    return axes, M, N, C, D


def feedback(kp, kv, has_p, has_v, has_a):
    """Which loops of Eq. 5 run for a setpoint with these fields (bool arrays), as the
    gains that multiply p - p_sp and v - v_sp: PX4's meaning of absent fields (see
    ``Reference``).  With a position both loops run (an absent velocity is 0); with a
    velocity alone the velocity loop; with an acceleration alone neither (open loop);
    with nothing the velocity loop on 0 (brake)."""
    kp_on = has_p
    kv_on = has_p | has_v | ~has_a
    return np.where(kp_on, -kp, 0.0), np.where(kv_on, kv, 0.0)


_ZERO3 = np.zeros(3)
_ZERO3.flags.writeable = False


class ControlTerms:
    """Eq. 5's terms for each setpoint: (-kp or 0, p_sp or 0, kv or 0, v_sp or 0, a_sp or 0,
    1 or 0 for "has a position"), for one Reference (``of``) or for a table of them
    (``rows``), so that ``control`` evaluates Eq. 5 with one formula on one sample or on
    many.  The gains come from ``feedback`` for the eight field combinations."""

    def __init__(self, kp, kv):
        self.kp, self.kv = kp, kv
        combo = np.arange(8)[:, None]  # 4 has_p + 2 has_v + has_a
        self.nkp, self.kvm = feedback(np.asarray(kp, float), np.asarray(kv, float),
                                      (combo & 4) > 0, (combo & 2) > 0, (combo & 1) > 0)
        self.nkp.flags.writeable = self.kvm.flags.writeable = False

    def of(self, ref: "Reference") -> tuple:
        p, v, a = ref.position, ref.velocity, ref.acceleration
        c = (4 if p is not None else 0) + (2 if v is not None else 0) + (1 if a is not None else 0)
        return (self.nkp[c], _ZERO3 if p is None else p, self.kvm[c], _ZERO3 if v is None else v,
                _ZERO3 if a is None else a, 0.0 if p is None else 1.0)

    def rows(self, P: np.ndarray, V: np.ndarray, A: np.ndarray) -> tuple:
        """The terms of a table of setpoints (r x 3 each, rows of NaN where absent)."""
        hp, hv, ha = ~np.isnan(P[:, 0]), ~np.isnan(V[:, 0]), ~np.isnan(A[:, 0])
        c = 4 * hp + 2 * hv + ha
        z = lambda X, h: np.where(h[:, None], X, 0.0)  # noqa: E731
        return self.nkp[c], z(P, hp), self.kvm[c], z(V, hv), z(A, ha), hp.astype(float)[:, None]


def control(x: np.ndarray, terms: tuple) -> np.ndarray:
    """Eq. 5 for one state (6,) or rows of states (m, 6) and their setpoints' terms
    (``ControlTerms``): u = -kp (p - p_sp) - kv (v - v_sp) + a_sp, with the loops the
    setpoint's fields select (``feedback``)."""
    nkp, p_sp, kv, v_sp, a_sp = terms[:5]
    # u = -kp (p - p_sp) - kv (v - v_sp) + a_sp   (5)
    return nkp * (x[..., :3] - p_sp) - kv * (x[..., 3:] - v_sp) + a_sp


def position_error(x: np.ndarray, terms: tuple) -> np.ndarray:
    """e_p = p - p_sp where the setpoint has a position, else 0 (Eq. 28's tracking error)."""
    return (x[..., :3] - terms[1]) * terms[5]


@dataclass(frozen=True)
class Envelope:
    """What the vehicle can achieve: the autopilot's tilt limit and its thrust range.

    PX4 (MPC_TILTMAX_AIR) and ArduPilot (ANGLE_MAX) scale the horizontal demand
    down to fit the tilt limit, keeping the vertical one; the thrust cannot go below
    a floor (``az_max``, NED: the most downward acceleration) nor above the motors'
    maximum (``az_min``).  The estimators use it so that a command the vehicle cannot
    follow is not read as more attack (integrator wind-up through saturation).
    """

    max_tilt: float = np.radians(45.0)  # [rad]
    az_min: float = -np.inf  # [m/s^2], NED (up is negative)
    az_max: float = 0.95 * 9.80665
    # How the thrust follows a tilt-limited demand: "vertical" keeps the vertical demand
    # (PX4 ControlMath::limitTilt then thrust_z / cos(tilt); ArduPilot likewise), "project"
    # projects the whole demand on the limited body axis (the paper's Eq. 2-3 vehicle,
    # f = F~ . R e3, which climbs when the tilt limit cuts).
    thrust: str = "vertical"
    # PX4's thrust saturation after the tilt limit (PositionControl::_velocityControl,
    # "Prioritize vertical control while keeping a horizontal margin" and "Saturate thrust
    # in horizontal direction"): the collective thrust is at most MPC_THR_MAX, the vertical
    # part gives way only down to what leaves min(|T_xy|, MPC_THR_XY_MARG) for the
    # horizontal, and the horizontal gets what is left.  ``xy_margin`` is that margin as a
    # share of the maximum thrust (MPC_THR_XY_MARG / MPC_THR_MAX); None: no such rule (the
    # vertical clamp and the tilt limit alone, the paper's vehicle and ArduPilot).
    xy_margin: Optional[float] = None

    def clip(self, a: np.ndarray, gravity: float = 9.80665) -> np.ndarray:
        """``a`` itself when the vehicle can follow it, else a clipped copy."""
        e = self.excess(a, gravity)
        return a if e is None or not e.any() else a - e

    def excess(self, net: np.ndarray, gravity: float = 9.80665) -> np.ndarray:
        """What the vehicle cannot follow of the command ``net``, net - sat(net): on one
        command (3,) or on rows (m, 3); zero where the vehicle follows it exactly, and
        None for one command it follows (the engine's clip test, and the correction it
        feeds its estimators).

        The vertical demand is clamped to [az_min, az_max]; the horizontal one is scaled
        down to the tilt limit, |a_h| <= (g - a_z) tan(max_tilt), keeping its direction.
        """
        xp, (ax, ay, az) = columns(net)
        azc = xp.minimum(xp.maximum(az, self.az_min), self.az_max)
        lim = (gravity - azc) * self.tan_tilt
        h = xp.hypot(ax, ay)
        tilt = (h > lim) & (lim > 0)
        if self.xy_margin is not None and self.thrust == "vertical" and math.isfinite(self.az_min):
            return self._thrust_excess(xp, ax, ay, az, h, gravity)
        if xp is Scalar and not tilt and azc == az:
            return None
        s = xp.where(tilt, lim, 1.0) / xp.where(tilt, h, 1.0)  # lim / h where the limit cuts, else 1
        if self.thrust != "project":
            return xp.stack([ax - ax * s, ay - ay * s, az - azc])
        # the paper's vehicle: specific force f = g e3 - a, its direction n limited to the
        # tilt (horizontal part scaled by s), the thrust f . n along n: a = g e3 - (f . n) n
        fz = gravity - azc
        nx, ny, nz = -ax * s, -ay * s, fz
        nn = xp.sqrt(nx * nx + ny * ny + nz * nz)
        nx, ny, nz = nx / nn, ny / nn, nz / nn
        fn = -ax * nx - ay * ny + fz * nz
        # where the tilt limit does not cut, the vehicle follows the demand (less the
        # vertical clamp) exactly: zeros, not the formula's round-off (the batch path
        # ends a run at any nonzero excess)
        return xp.stack([xp.where(tilt, ax + fn * nx, 0.0), xp.where(tilt, ay + fn * ny, 0.0),
                         xp.where(tilt, az - (gravity - fn * nz), az - azc)])

    def _thrust_excess(self, xp, ax, ay, az, h, gravity: float):
        """``excess`` with PX4's thrust vector and its saturation (``xy_margin``), in specific
        force (thrust / mass, m/s^2: PX4's normalised thrust times g / MPC_THR_HOVER).  The
        command ``net`` is what the vehicle produces of the demand a_sp unsaturated
        ((15.4): a_h (g - a_z) / g, a_z), so the vertical f_z = g - a_z and the tilt's
        tangent |a_sp,h| / g = h / f_z.  PositionControl::_accelerationControl limits the
        tilt (ControlMath::limitTilt, tan(theta) <= tan(MPC_TILTMAX_AIR)) and makes the
        collective f = max(f_z / cos(theta), F_min) along it, F_min = g - az_max (MPC_THR_MIN);
        PositionControl::_velocityControl then, with F = g - az_min (MPC_THR_MAX) and the
        margin M = xy_margin F,

            f_z <- min(f cos(theta), sqrt(F^2 - min(f sin(theta), M)^2))   (vertical first)
            f_h <- min(f sin(theta), sqrt(max(F^2 - f_z^2, 0)))             (what is left)

        (NED: a_z = g - f_z; the horizontal goes along a_sp,h, which is ``net``'s horizontal
        direction, reversed where a_z > g: (15.4) scales it by f_z / g)."""
        F, Fmin = gravity - self.az_min, gravity - self.az_max
        M = self.xy_margin * F
        fz = gravity - az
        afz = xp.maximum(fz, -fz)
        some = afz > 1e-12
        t = xp.where(some, xp.minimum(h / xp.where(some, afz, 1.0), self.tan_tilt), 0.0)
        sec = xp.sqrt(1.0 + t * t)
        f = xp.maximum(xp.maximum(fz, 0.0) * sec, Fmin)  # the collective, at least MPC_THR_MIN
        fz1 = f / sec
        hl = fz1 * t
        m = xp.minimum(hl, M)
        fz2 = xp.minimum(fz1, xp.sqrt(F * F - m * m))
        hl2 = xp.minimum(hl, xp.sqrt(xp.maximum(F * F - fz2 * fz2, 0.0)))
        az2 = gravity - fz2
        if xp is Scalar:
            if hl2 == h and az2 == az and fz >= 0.0:
                return None
            s = hl2 / h if h > 0.0 else 1.0
        else:
            s = xp.where(h > 0.0, hl2 / xp.where(h > 0.0, h, 1.0), 1.0)
        s = xp.where(fz < 0.0, -s, s)
        return xp.stack([ax - ax * s, ay - ay * s, az - az2])

    @property
    def tan_tilt(self) -> float:
        t = self.__dict__.get("_tan")
        if t is None:
            t = math.tan(self.max_tilt)
            object.__setattr__(self, "_tan", t)
        return t
