"""The guard's configuration: what it assumes about the vehicle, the link and the threat.

One TOML file (``configs/guard.toml`` is the documented example), read once; every
value has a default that works for the paper's vehicle (Table 4), so an empty file
is valid.  All vectors are NED.  Unknown keys are errors (a typo must not silently
fall back to a default in flight software).

The keys the file sets are kept in ``GuardConfig.explicit`` ("section.key"): only
those override what a vehicle reports about itself (``vehicle_params``; the proxy
reads the parameters at connect).  The order is: a key in the file, then the
vehicle's value, then the built-in default.

    [vehicle]        kp, kv (Eq. 5), lag_wn, lag_zeta (identified response lag),
                     max_tilt_deg, az_min, az_max (what the vehicle can achieve),
                     structure, ki, kd, vel_max, accel_max_xy, jerk_max_xy,
                     accel_max_z, jerk_max_z (the
                     autopilot's controller beyond Eq. 5), att_p, acc_z_p, acc_z_i
                     (its inner loops' gains, raw), params (read them from the vehicle)
    [disturbance]    D (6x3) or its diagonal blocks D_p, D_v; lower, upper (Assumption 4)
    [telemetry]      rate and the noise of LOCAL_POSITION_NED / ATTITUDE (1 sigma)
    [detector]       eps, eps_x, tau, t_on, t_off, warmup (detector.py)
    [estimator]      kind = "lagaware" | "rao", attack_omega and the Kalman intensities
    [compensation]   mode = "none" | "estimate" | "ismsc", delivery, rho, phi, u_max, latency
    [design]         the LMI regions used by ``mavguard design``
    [signing]        key_file, state_file, state_interval, unsigned_gcs, link_ids
                     (MAVLink 2 signing of the links, proxy/linksec.py)
    [link]           gcs_address, gcs_sysid, gcs_compid, others, retrust_after,
                     vehicle_address, vehicle_sysid, rate_limit, rate_burst (proxy/policy.py)
    [envelope]       enabled, fence, center, radius, box_min, box_max, min_altitude,
                     max_altitude, max_speed, max_accel, max_rate (proxy/envelope.py)
    [filter]         mavlink-router's Allow/Block MsgId/SrcComp/SrcSys In/Out keys for the
                     vehicle endpoint (proxy/filters.py)
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Optional

import numpy as np

from .estimation.detector import DetectorConfig
from .estimation.engine import COMPENSATION, DELIVERY, EngineConfig
from .estimation.lagaware import LagAwareDesign
from .estimation.model import Envelope, ResponseLag, VehicleModel
from .estimation.validity import ModelError


class ConfigError(ValueError):
    """The configuration file is missing, malformed or inconsistent (the user's to fix)."""


def _vec(value, n: int, name: str, allow_inf: bool = False) -> list[float]:
    if isinstance(value, (int, float)):
        value = [value] * n
    try:
        out = [float(v) for v in value]
    except (TypeError, ValueError):
        raise ConfigError(f"{name} must be {n} numbers, got {value!r}") from None
    ok = (lambda v: v == v) if allow_inf else math.isfinite
    if len(out) != n or not all(ok(v) for v in out):
        raise ConfigError(f"{name} must be {n} {'numbers' if allow_inf else 'finite numbers'}, got {value!r}")
    return out


@dataclass
class VehicleSection:
    kp: list = field(default_factory=lambda: [6.0, 6.0, 6.0])
    kv: list = field(default_factory=lambda: [8.0, 8.0, 15.0])
    lag_wn: list = field(default_factory=lambda: [0.0, 0.0, 0.0])
    lag_zeta: list = field(default_factory=lambda: [0.7, 0.7, 0.7])
    limits: bool = True
    max_tilt_deg: float = 45.0
    az_min: Optional[float] = None
    az_max: float = 0.95 * 9.80665
    # the autopilot's controller structure (estimation/model.py VehicleModel): "auto" is the
    # vehicle's HEARTBEAT autopilot (PX4 -> "px4", ArduPilot -> "ardupilot", else "paper")
    structure: str = "auto"
    ki: list = field(default_factory=lambda: [0.0, 0.0, 0.0])  # velocity-loop I [1/s^2]
    kd: list = field(default_factory=lambda: [0.0, 0.0, 0.0])  # velocity-loop D [1]
    vel_max: list = field(default_factory=lambda: [math.inf, math.inf, math.inf])  # horizontal, up, down [m/s]
    accel_max_xy: float = math.inf  # [m/s^2]
    jerk_max_xy: float = math.inf  # [m/s^3]
    accel_max_z: float = math.inf  # [m/s^2] (ArduPilot WPNAV_ACCEL_Z)
    jerk_max_z: float = math.inf  # [m/s^3] (ArduPilot PSC_JERK_Z)
    att_p: Optional[list] = None  # roll, pitch angle P [rad/s per rad], as the autopilot has them
    acc_z_p: Optional[float] = None  # ArduPilot's vertical acceleration loop (PSC_ACCZ_P, _I), raw
    acc_z_i: Optional[float] = None
    params: bool = True  # read the model's parameters from the vehicle (false: this file only)
    # the model's own error on a transient (estimation/validity.py, docs/theory.md section 13):
    # d_lag, d_sat (relative), the memory tau_m of the held transient [s] (None: two time
    # constants of the lag's envelope, 2 / (zeta wn) of the slowest lagged axis; 0 without
    # lag), the vertical coupling term; 0, 0 turns the allowance off (the paper's exact model)
    lag_error: float = 0.6
    sat_error: float = 0.6
    # d_rate: the error of the acceleration's rate, relative to the rate of the lagged
    # command, held (1.1: the measured need was 1.02 over the same maneuvers; section 13)
    rate_error: float = 1.1
    lag_memory: Optional[float] = None
    coupling: bool = True
    # how the thrust follows a tilt-limited demand (model.Envelope): "vertical" (PX4,
    # ArduPilot), "project" (the paper's Eq. 2-3 vehicle), "auto": "project" for the
    # structure "paper", else "vertical"
    thrust: str = "auto"


@dataclass
class DisturbanceSection:
    D: Optional[list] = None
    D_p: list = field(default_factory=lambda: [0.2, 0.2, 0.1])
    D_v: list = field(default_factory=lambda: [0.2, 0.1, 0.1])
    lower: list = field(default_factory=lambda: [-0.8, -0.8, -0.8])
    upper: list = field(default_factory=lambda: [0.8, 0.8, 0.8])


@dataclass
class TelemetrySection:
    rate: float = 50.0
    sigma_p: float = 0.0
    sigma_v: float = 0.0
    sigma_att: float = 0.0
    sigma_rate: float = 0.0
    use_attitude: bool = True
    # estimate the position and velocity noise from the telemetry (estimation/noise.py,
    # docs/theory.md section 14); sigma_p / sigma_v above are then the floor
    estimate_noise: bool = True


@dataclass
class EstimatorSection:
    kind: str = "lagaware"
    attack_omega: float = 0.0
    q_attack: float = 1.0e4
    q_harmonic: float = 1.0e3
    q_model: float = 1.0e-2
    q_lag: float = 1.0


@dataclass
class CompensationSection:
    mode: str = "ismsc"
    delivery: str = "accel"
    rho: float = 1.0
    phi: Optional[float] = None  # None: rho / bandwidth (see sliding_bandwidth)
    u_max: float = 150.0
    latency: float = 0.0
    noise_k: float = 4.0
    accel_allowance: list = field(default_factory=lambda: [0.05, 0.05, 0.05])
    # on a vehicle whose controller structure the guard does not model (UNMODELLED): "monitor"
    # (detect and alert, never rewrite) or "compensate" (rewrite anyway)
    unmodelled: str = "monitor"


#: controller structures the guard's model does not follow closely enough to correct on:
#: ArduCopter GUIDED shapes its target (AC_PosControl) and closes velocity and vertical
#: acceleration loops with integrators that Eq. 5 alone does not have (docs/theory.md, 16).
#: Measured on the stock ArduCopter mock, ``mavguard evaluate --suite legit --flights 3
#: --vehicle arducopter``: every flight raised a false attack flag when it entered GUIDED,
#: and compensating on it drove the vehicle 36-322 m from the GCS's reference (monitor:
#: at most 8.5 m, in the position steps themselves)
UNMODELLED = frozenset(("ardupilot",))


@dataclass
class DesignSection:
    uio_alpha: float = 1.0
    uio_beta: float = 4.0
    interval_alpha: float = 1.0
    interval_beta: float = 6.0
    rao_gamma: float = 10.0
    rao_alpha: float = 1.0
    rao_radius: float = 50.0


@dataclass
class SigningSection:
    """MAVLink 2 signing (proxy/linksec.py, docs/proxy.md "Signing"); paths relative to the file."""

    key_file: Optional[str] = None  # 64 hex digits or a passphrase (MAVProxy's SHA-256)
    state_file: Optional[str] = None  # the last timestamp; default KEY_FILE.state
    state_interval: float = 10.0  # wall s between writes of the timestamp (the spec: at least 1/min)
    # unsigned GCS frames when the guard has a key: "reject" (default: dropped), or "local":
    # signed by the guard if the GCS link is reachable from this machine only
    unsigned_gcs: str = "reject"
    link_ids: list = field(default_factory=list)  # GCS signing link ids accepted; empty: any


# -- link security: who may command the vehicle, what a setpoint may ask, what passes
# (proxy/policy.py, envelope.py, filters.py; docs/security.md has each default's reason)

def _num(val, name: str, lo: float = -math.inf, strict: bool = False) -> float:
    if isinstance(val, bool) or not isinstance(val, (int, float)) or not math.isfinite(val) \
            or (val <= lo if strict else val < lo):
        rel = ">" if strict else ">="
        bound = "" if lo == -math.inf else f" {rel} {lo:g}"
        raise ConfigError(f"{name} must be a finite number{bound}, got {val!r}")
    return float(val)


def _ident(val, name: str) -> int:
    if isinstance(val, bool) or not isinstance(val, int) or not 0 <= val <= 255:
        raise ConfigError(f"{name} must be 0 (any) or a MAVLink id 1..255, got {val!r}")
    return val


def _peer_text(val, name: str) -> str:
    if not isinstance(val, str):
        raise ConfigError(f"{name} must be \"HOST:PORT\" or \"HOST\" (a string), got {val!r}")
    if val:
        host, sep, port = val.rpartition(":")
        if sep and (not host or not port.isdigit() or not 1 <= int(port) <= 65535):
            raise ConfigError(f"{name} must be \"HOST:PORT\" (port 1..65535) or \"HOST\", got {val!r}")
    return val


#: what other GCS-side peers get (proxy/policy.py)
LINK_OTHERS = ("drop", "read-only", "forward")


@dataclass
class LinkSection:
    """[link]: the trusted GCS and vehicle, what other peers get, the rate limit."""

    gcs_address: str = ""  # "HOST:PORT" or "HOST" (any port of it); "": the first peer
    gcs_sysid: int = 0  # 0: any; else only this source system is the GCS
    gcs_compid: int = 0
    others: str = "drop"  # other GCS-side peers: "drop", "read-only" (telemetry), "forward"
    retrust_after: float = 10.0  # wall s the trusted GCS must be silent before another takes over; 0 never
    vehicle_address: str = ""  # "": the udpout target, or the first sender of a listening link
    vehicle_sysid: int = 0  # 0: any system on the vehicle link
    rate_limit: float = 0.0  # bytes/s per GCS-side peer towards the vehicle; 0: off
    rate_burst: float = 0.0  # bytes; 0: one second of rate_limit

    def __post_init__(self):
        self.gcs_address = _peer_text(self.gcs_address, "link.gcs_address")
        self.vehicle_address = _peer_text(self.vehicle_address, "link.vehicle_address")
        self.gcs_sysid = _ident(self.gcs_sysid, "link.gcs_sysid")
        self.gcs_compid = _ident(self.gcs_compid, "link.gcs_compid")
        self.vehicle_sysid = _ident(self.vehicle_sysid, "link.vehicle_sysid")
        if self.others not in LINK_OTHERS:
            raise ConfigError(f"link.others must be one of {', '.join(LINK_OTHERS)}, got {self.others!r}")
        self.retrust_after = _num(self.retrust_after, "link.retrust_after", 0.0)
        self.rate_limit = _num(self.rate_limit, "link.rate_limit", 0.0)
        self.rate_burst = _num(self.rate_burst, "link.rate_burst", 0.0)
        if self.rate_burst and not self.rate_limit:
            raise ConfigError("link.rate_burst needs link.rate_limit")
        if self.rate_limit and self.rate_burst and self.rate_burst < 280:
            raise ConfigError("link.rate_burst must hold one MAVLink 2 frame (280 bytes) at least")


@dataclass
class EnvelopeSection:
    """[envelope]: what a setpoint may ask of the vehicle (local NED metres around the
    local origin; altitude = -z)."""

    enabled: bool = True
    fence: str = "cylinder"  # "cylinder" (center, radius), "box" (box_min, box_max) or "none"
    center: list = field(default_factory=lambda: [0.0, 0.0])  # x, y [m]
    radius: float = 10000.0  # [m]
    box_min: list = field(default_factory=lambda: [-10000.0, -10000.0])  # x, y [m]
    box_max: list = field(default_factory=lambda: [10000.0, 10000.0])
    min_altitude: float = -200.0  # [m] above the local origin (z <= 200)
    max_altitude: float = 10000.0  # [m]
    max_speed: float = 100.0  # norm of a velocity feed-forward [m/s]
    max_accel: float = 100.0  # norm of an acceleration feed-forward [m/s^2]
    max_rate: float = 20.0  # |yaw_rate| [rad/s]

    def __post_init__(self):
        if not isinstance(self.enabled, bool):
            raise ConfigError(f"envelope.enabled must be true or false, got {self.enabled!r}")
        if self.fence not in ("cylinder", "box", "none"):
            raise ConfigError(f"envelope.fence must be cylinder, box or none, got {self.fence!r}")
        self.center = _vec(self.center, 2, "envelope.center")
        self.box_min = _vec(self.box_min, 2, "envelope.box_min")
        self.box_max = _vec(self.box_max, 2, "envelope.box_max")
        if any(lo >= hi for lo, hi in zip(self.box_min, self.box_max)):
            raise ConfigError("envelope.box_min must be below envelope.box_max on both axes")
        self.radius = _num(self.radius, "envelope.radius", 0.0, strict=True)
        self.min_altitude = _num(self.min_altitude, "envelope.min_altitude")
        self.max_altitude = _num(self.max_altitude, "envelope.max_altitude")
        if not self.min_altitude < self.max_altitude:
            raise ConfigError("envelope.min_altitude must be below envelope.max_altitude")
        for k in ("max_speed", "max_accel", "max_rate"):
            setattr(self, k, _num(getattr(self, k), f"envelope.{k}", 0.0, strict=True))


def _id_list(val, name: str, hi: int) -> list:
    if isinstance(val, str):  # mavlink-router's form: "0,4,76"
        parts = [p.strip() for p in val.split(",") if p.strip()]
        try:
            val = [int(p) for p in parts]
        except ValueError:
            raise ConfigError(f"filter.{name} must be integers (a list or \"1,2,3\"), got {val!r}") from None
    if not isinstance(val, list) or any(isinstance(x, bool) or not isinstance(x, int) or not 0 <= x <= hi
                                        for x in val):
        raise ConfigError(f"filter.{name} must be a list of integers 0..{hi}, got {val!r}")
    return sorted(set(val))


@dataclass
class FilterSection:
    """[filter]: mavlink-router's message filters for the vehicle endpoint: ...Out
    towards the vehicle, ...In from it (proxy/filters.py)."""

    AllowMsgIdOut: list = field(default_factory=list)
    BlockMsgIdOut: list = field(default_factory=list)
    AllowSrcCompOut: list = field(default_factory=list)
    BlockSrcCompOut: list = field(default_factory=list)
    AllowSrcSysOut: list = field(default_factory=list)
    BlockSrcSysOut: list = field(default_factory=list)
    AllowMsgIdIn: list = field(default_factory=list)
    BlockMsgIdIn: list = field(default_factory=list)
    AllowSrcCompIn: list = field(default_factory=list)
    BlockSrcCompIn: list = field(default_factory=list)
    AllowSrcSysIn: list = field(default_factory=list)
    BlockSrcSysIn: list = field(default_factory=list)

    def __post_init__(self):
        for f in fields(self):
            hi = 0xFFFFFF if "MsgId" in f.name else 255
            setattr(self, f.name, _id_list(getattr(self, f.name), f.name, hi))


SECTIONS = {"vehicle": VehicleSection, "disturbance": DisturbanceSection,
            "telemetry": TelemetrySection, "detector": DetectorConfig,
            "estimator": EstimatorSection, "compensation": CompensationSection,
            "design": DesignSection, "signing": SigningSection,
            "link": LinkSection, "envelope": EnvelopeSection, "filter": FilterSection}


def _section(cls, table: dict, name: str):
    if not isinstance(table, dict):
        raise ConfigError(f"[{name}] must be a table")
    known = {f.name for f in fields(cls)}
    extra = set(table) - known
    if extra:
        raise ConfigError(f"unknown key(s) in [{name}]: {', '.join(sorted(extra))} "
                          f"(known: {', '.join(sorted(known))})")
    try:
        return cls(**table)
    except TypeError as exc:
        raise ConfigError(f"[{name}]: {exc}") from None


STRUCTURES = ("auto",) + VehicleModel.STRUCTURES


@dataclass
class GuardConfig:
    vehicle: VehicleSection = field(default_factory=VehicleSection)
    disturbance: DisturbanceSection = field(default_factory=DisturbanceSection)
    telemetry: TelemetrySection = field(default_factory=TelemetrySection)
    detector: DetectorConfig = field(default_factory=DetectorConfig)
    estimator: EstimatorSection = field(default_factory=EstimatorSection)
    compensation: CompensationSection = field(default_factory=CompensationSection)
    design: DesignSection = field(default_factory=DesignSection)
    signing: SigningSection = field(default_factory=SigningSection)
    link: LinkSection = field(default_factory=LinkSection)
    envelope: EnvelopeSection = field(default_factory=EnvelopeSection)
    filter: FilterSection = field(default_factory=FilterSection)
    source: Optional[str] = None
    #: the keys the user set ("section.key"): they override what the vehicle reports
    explicit: frozenset = frozenset()

    # -- construction ------------------------------------------------------------
    @classmethod
    def from_dict(cls, doc: dict, source: Optional[str] = None,
                  explicit: Optional[frozenset] = None) -> "GuardConfig":
        """``explicit`` None: the keys ``doc`` sets are the explicit ones."""
        extra = set(doc) - set(SECTIONS)
        if extra:
            raise ConfigError(f"unknown section(s): {', '.join(sorted(extra))} "
                              f"(known: {', '.join(SECTIONS)})")
        kw = {name: _section(c, doc.get(name, {}), name) for name, c in SECTIONS.items()}
        if explicit is None:
            explicit = frozenset(f"{name}.{k}" for name, table in doc.items() for k in table)
        cfg = cls(**kw, source=source, explicit=frozenset(explicit))
        cfg.validate()
        return cfg

    @classmethod
    def load(cls, path: Optional[str]) -> "GuardConfig":
        """A config file, or the defaults when ``path`` is None."""
        if path is None:
            return cls.from_dict({})
        p = Path(path)
        try:
            doc = tomllib.loads(p.read_text())
        except FileNotFoundError:
            raise ConfigError(f"config file {str(p)!r} does not exist") from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{p}: not valid TOML: {exc}") from None
        except OSError as exc:
            raise ConfigError(f"{p}: {exc.strerror}") from None
        return cls.from_dict(doc, str(p))

    def updated(self, section: str, **values) -> "GuardConfig":
        """A copy with some values of one section replaced (validated again); the user
        chose them (a command-line option), so they become explicit."""
        doc = self.to_dict()
        doc[section].update(values)
        return GuardConfig.from_dict(doc, self.source,
                                     self.explicit | {f"{section}.{k}" for k in values})

    def with_vehicle(self, values: dict) -> "GuardConfig":
        """A copy with [vehicle] values a vehicle reported (``vehicle_params.model_values``,
        and ``structure``); they do not become explicit.  ``ConfigError`` if they do not
        validate (a vehicle reporting a gain of 0)."""
        doc = self.to_dict()
        doc["vehicle"].update(values)
        return GuardConfig.from_dict(doc, self.source, self.explicit)

    def is_explicit(self, section: str, key: str) -> bool:
        return f"{section}.{key}" in self.explicit

    def resolved_structure(self, mav_autopilot: Optional[int] = None) -> str:
        """The controller structure in force: the file's, or for "auto" the one the
        vehicle's HEARTBEAT autopilot implies ("paper" while it is not known)."""
        s = self.vehicle.structure
        if s != "auto":
            return s
        if mav_autopilot is None:
            return "paper"
        from .vehicle_params import autopilot_name

        return autopilot_name(mav_autopilot)

    def to_dict(self) -> dict:
        out = {}
        for name in SECTIONS:
            sec = getattr(self, name)
            out[name] = {f.name: getattr(sec, f.name) for f in fields(sec)
                         if getattr(sec, f.name) is not None}
        return out

    # -- checks ------------------------------------------------------------------
    def validate(self) -> None:
        v, d, t = self.vehicle, self.disturbance, self.telemetry
        v.kp = _vec(v.kp, 3, "vehicle.kp")
        v.kv = _vec(v.kv, 3, "vehicle.kv")
        if min(v.kp) <= 0 or min(v.kv) <= 0:
            raise ConfigError("vehicle.kp and vehicle.kv must be positive (the paper's Kp = -diag(kp))")
        v.lag_wn = _vec(v.lag_wn, 3, "vehicle.lag_wn")
        v.lag_zeta = _vec(v.lag_zeta, 3, "vehicle.lag_zeta")
        if min(v.lag_wn) < 0 or min(v.lag_zeta) <= 0:
            raise ConfigError("vehicle.lag_wn must be >= 0 and vehicle.lag_zeta > 0")
        if not 0 < v.max_tilt_deg < 90:
            raise ConfigError("vehicle.max_tilt_deg must be between 0 and 90 degrees")
        if v.lag_error < 0 or v.sat_error < 0 or (v.lag_memory is not None and v.lag_memory < 0):
            raise ConfigError("vehicle.lag_error, sat_error and lag_memory must be >= 0")
        if v.thrust not in ("auto", "vertical", "project"):
            raise ConfigError(f"vehicle.thrust must be auto, vertical or project, got {v.thrust!r}")
        if v.structure not in STRUCTURES:
            raise ConfigError(f"vehicle.structure must be one of {', '.join(STRUCTURES)}, got {v.structure!r}")
        v.ki = _vec(v.ki, 3, "vehicle.ki")
        v.kd = _vec(v.kd, 3, "vehicle.kd")
        if min(v.ki) < 0 or min(v.kd) < 0:
            raise ConfigError("vehicle.ki and vehicle.kd must be >= 0")
        v.vel_max = _vec(v.vel_max, 3, "vehicle.vel_max", allow_inf=True)
        if not min(v.vel_max) > 0:
            raise ConfigError("vehicle.vel_max must be positive (inf: no limit)")
        for k in ("accel_max_xy", "jerk_max_xy", "accel_max_z", "jerk_max_z"):
            val = getattr(v, k)
            if isinstance(val, bool) or not isinstance(val, (int, float)) or not val > 0:
                raise ConfigError(f"vehicle.{k} must be a positive number (inf: no limit), got {val!r}")
            setattr(v, k, float(val))
        if v.att_p is not None:
            v.att_p = _vec(v.att_p, 2, "vehicle.att_p")
            if min(v.att_p) < 0:
                raise ConfigError("vehicle.att_p (roll, pitch) must be >= 0")
        for k in ("acc_z_p", "acc_z_i", "az_min"):
            val = getattr(v, k)
            if val is not None and (isinstance(val, bool) or not isinstance(val, (int, float))
                                    or not math.isfinite(val)):
                raise ConfigError(f"vehicle.{k} must be a finite number, got {val!r}")
        if not isinstance(v.az_max, (int, float)) or isinstance(v.az_max, bool) or not math.isfinite(v.az_max):
            raise ConfigError(f"vehicle.az_max must be a finite number, got {v.az_max!r}")
        if v.az_min is not None and not v.az_min < v.az_max:
            raise ConfigError("vehicle.az_min must be below vehicle.az_max (NED: up is negative)")
        if not isinstance(v.params, bool):
            raise ConfigError(f"vehicle.params must be true or false, got {v.params!r}")
        if d.D is not None:
            try:
                D = np.array(d.D, dtype=float)
            except (TypeError, ValueError):
                raise ConfigError("disturbance.D must be a 6x3 matrix of numbers") from None
            if D.ndim != 2 or D.shape[0] != 6:
                raise ConfigError(f"disturbance.D must have 6 rows, got shape {D.shape}")
            q = D.shape[1]
        else:
            d.D_p = _vec(d.D_p, 3, "disturbance.D_p")
            d.D_v = _vec(d.D_v, 3, "disturbance.D_v")
            q = 3
        d.lower = _vec(d.lower, q, "disturbance.lower")
        d.upper = _vec(d.upper, q, "disturbance.upper")
        if any(lo > hi for lo, hi in zip(d.lower, d.upper)):
            raise ConfigError("disturbance.lower must not exceed disturbance.upper")
        if not t.rate > 0:
            raise ConfigError("telemetry.rate must be positive")
        for k in ("sigma_p", "sigma_v", "sigma_att", "sigma_rate"):
            if getattr(t, k) < 0:
                raise ConfigError(f"telemetry.{k} must be >= 0")
        if self.estimator.kind not in ("lagaware", "rao"):
            raise ConfigError(f"estimator.kind must be 'lagaware' or 'rao', got {self.estimator.kind!r}")
        c = self.compensation
        if c.mode not in COMPENSATION:
            raise ConfigError(f"compensation.mode must be one of {', '.join(COMPENSATION)}, got {c.mode!r}")
        if c.delivery not in DELIVERY:
            raise ConfigError(f"compensation.delivery must be one of {', '.join(DELIVERY)}, got {c.delivery!r}")
        if c.rho < 0 or (c.phi is not None and c.phi <= 0) or c.u_max <= 0:
            raise ConfigError("compensation needs rho >= 0, phi > 0 and u_max > 0")
        c.accel_allowance = _vec(c.accel_allowance, 3, "compensation.accel_allowance")
        if c.unmodelled not in ("monitor", "compensate"):
            raise ConfigError(f"compensation.unmodelled must be 'monitor' or 'compensate', got {c.unmodelled!r}")
        sg = self.signing
        for k in ("key_file", "state_file"):
            if getattr(sg, k) is not None and not (isinstance(getattr(sg, k), str) and getattr(sg, k)):
                raise ConfigError(f"signing.{k} must be a file name")
        if sg.unsigned_gcs not in ("reject", "local"):
            raise ConfigError(f"signing.unsigned_gcs must be 'reject' or 'local', got {sg.unsigned_gcs!r}")
        if isinstance(sg.state_interval, bool) or not isinstance(sg.state_interval, (int, float)) \
                or not 0 < sg.state_interval <= 60:
            raise ConfigError("signing.state_interval must be 0 < s <= 60 (the spec: store it at least once a minute)")
        if not isinstance(sg.link_ids, list) or not all(
                isinstance(x, int) and not isinstance(x, bool) and 0 <= x <= 255 for x in sg.link_ids):
            raise ConfigError(f"signing.link_ids must be a list of link ids 0..255, got {sg.link_ids!r}")

    # -- what the estimation core needs -------------------------------------------
    @property
    def D(self) -> np.ndarray:
        d = self.disturbance
        if d.D is not None:
            return np.array(d.D, dtype=float)
        return np.vstack([np.diag(d.D_p), np.diag(d.D_v)])

    def vehicle_model(self) -> VehicleModel:
        """The model of [vehicle]; a structure of "auto" that no vehicle resolved yet
        (``with_vehicle``) is the paper's Eq. 5."""
        v, d = self.vehicle, self.disturbance
        return VehicleModel(kp=v.kp, kv=v.kv, D=self.D, dd_lower=d.lower, dd_upper=d.upper,
                            lag=ResponseLag(tuple(v.lag_wn), tuple(v.lag_zeta)),
                            structure=self.resolved_structure(), ki=v.ki, kd=v.kd, vel_max=v.vel_max,
                            accel_max_xy=v.accel_max_xy, jerk_max_xy=v.jerk_max_xy,
                            accel_max_z=v.accel_max_z, jerk_max_z=v.jerk_max_z)

    def vehicle_envelope(self) -> Optional[Envelope]:
        v = self.vehicle
        if not v.limits:
            return None
        thrust = v.thrust if v.thrust != "auto" else ("project" if self.resolved_structure() == "paper" else "vertical")
        return Envelope(math.radians(v.max_tilt_deg), -math.inf if v.az_min is None else v.az_min, v.az_max,
                        thrust=thrust)

    def model_error(self) -> ModelError:
        """The allowance for the model's own error (validity.py): [vehicle] lag_error,
        sat_error, lag_memory, coupling."""
        v = self.vehicle
        memory = v.lag_memory
        if memory is None:
            lagged = [(w, z) for w, z in zip(v.lag_wn, v.lag_zeta) if w > 0]
            memory = max(2.0 / (z * w) for w, z in lagged) if lagged else 0.0
        return ModelError(lag=v.lag_error, sat=v.sat_error, coupling=v.coupling, memory=memory, rate=v.rate_error)

    def lag_aware_design(self) -> LagAwareDesign:
        """The lag-aware filter's intensities.  The process intensities in the file are
        for 50 Hz telemetry; below 50 Hz they scale with (rate / 50)^4, which keeps the
        filter's bandwidth inside what the sampling can follow (measured in
        docs/theory.md, section 7: without it the filter diverges at 10 Hz on the
        paper's hybrid attack).  The noise floors keep the filter finite when the
        telemetry is noise-free."""
        t, e = self.telemetry, self.estimator
        g = 9.80665
        s = (min(t.rate, 50.0) / 50.0) ** 4
        return LagAwareDesign(sigma_p=max(t.sigma_p, 0.002), sigma_v=max(t.sigma_v, 0.005),
                              sigma_g=max(g * t.sigma_att, 0.05), sigma_gd=max(g * t.sigma_rate, 0.3),
                              q_attack=e.q_attack * s, q_harmonic=e.q_harmonic * s, q_model=e.q_model,
                              q_lag=e.q_lag)

    def sliding_bandwidth(self) -> float:
        """rho / phi, the ISMSC's linear gain inside its boundary layer [1/s].

        Sampled at the telemetry rate it must stay below rate / 2 (rho/phi dt <= 0.5),
        and the loop it closes runs through the vehicle's response lag, so it must
        also stay well below that lag's bandwidth: a quarter of the slowest lagged wn.
        """
        bw = 0.5 * self.telemetry.rate
        lagged = [w for w in self.vehicle.lag_wn if w > 0]
        if lagged:
            bw = min(bw, 0.25 * min(lagged))
        return bw

    def compensation_withheld(self) -> Optional[str]:
        """Why the guard does not compensate on this vehicle model (None: it does): its
        controller structure is one the guard does not model (``UNMODELLED``) and
        ``compensation.unmodelled`` is "monitor"."""
        s = self.vehicle.structure
        if s in UNMODELLED and self.compensation.unmodelled == "monitor":
            return f"compensation off: {s} controller not modelled, detecting only"
        return None

    def engine_config(self, gains: dict, compensation: Optional[str] = None) -> EngineConfig:
        """The estimation chain's configuration, with these LMI gains.  ``compensation``
        (default the file's mode) is "none" on a vehicle model the guard does not
        compensate on (``compensation_withheld``)."""
        t, c, e = self.telemetry, self.compensation, self.estimator
        g = dict(gains)
        model = self.vehicle_model()
        phi = c.phi if c.phi is not None else (c.rho / self.sliding_bandwidth() if c.rho > 0 else 1.0)
        mode = compensation or c.mode
        if mode != "none" and self.compensation_withheld() is not None:
            mode = "none"
        return EngineConfig(model=model, gains=g, detector=self.detector,
                            compensation=mode, estimator=e.kind,
                            lagaware=self.lag_aware_design(), attack_omega=e.attack_omega,
                            delivery=c.delivery, rho=c.rho, phi=phi, u_max=c.u_max,
                            latency=c.latency, rate=t.rate, sigma_p=t.sigma_p, sigma_v=t.sigma_v,
                            noise_k=c.noise_k, accel_allowance=np.array(c.accel_allowance),
                            envelope=self.vehicle_envelope(), model_error=self.model_error(),
                            estimate_noise=t.estimate_noise)


def config_summary(cfg: GuardConfig) -> dict[str, Any]:
    return {"source": cfg.source, **cfg.to_dict()}
