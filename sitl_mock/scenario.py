"""Scenario files: the world a flight happens in (TOML).

A scenario says what the ground station flies (trajectory and which setpoint
fields it sends), what the attacker does, which abrupt unknown disturbances (AUDs)
hit the vehicle, the telemetry noise, and the plant.  The mock vehicle, the
attacker and ``mavguard sim`` all read the same files.

Frames: values are written in the frame named by ``frame``: ``"ned"`` (MAVLink's
local frame, x north, y east, z down) or ``"enu"`` (the paper's z-up frame, x east,
y north, z up).  They are converted to NED on load, by the proper rotation
(x, y, z)_enu -> (y, x, -z)_ned, which is applied to positions, attack offsets,
AUDs and both sides of the AUD matrix D.

Example (the paper's bias sequence)::

    name = "paper-bias"
    frame = "enu"
    duration = 30.0
    plant = "rigid-body"

    [trajectory]
    kind = "circle"          # p = center + radius [sin(w t), cos(w t), 0]
    radius = 0.75
    omega = 0.6283185307179586
    center = [0.0, 0.0, 1.0]
    fields = "pva"           # what the GCS sends: "p", "pv" or "pva"
    rate = 50.0              # setpoint stream rate [Hz]

    [attack]
    kind = "bias"            # none | bias | hybrid | step | ramp (sitl_mock.attacks)
    onset = 5.0
    varpi = [0.5, 0.6, 0.0]
    delta_inf = [5.0, 5.0, 5.0]

    [[disturbance]]
    value = [0.5, 0.3, 0.4]
    start = 15.0

    [noise]
    sigma_p = 0.0
    sigma_v = 0.0
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional

from .attacks import Attack, DisturbanceSchedule, DisturbanceWindow, make_attack
from .dynamics import Params, Setpoint, Vec3

FRAMES = ("ned", "enu")
FIELDS = ("p", "pv", "pva")


class ScenarioError(ValueError):
    """A scenario file is missing, unreadable or inconsistent (the user's to fix)."""


def enu_to_ned(v) -> Vec3:
    """(x east, y north, z up) -> (x north, y east, z down)."""
    x, y, z = (float(c) for c in v)
    return (y, x, -z)


def _conv(frame: str):
    return enu_to_ned if frame == "enu" else (lambda v: tuple(float(c) for c in v))


def _conv_diag(frame: str):
    """Convert a diagonal 3x3 block given as its diagonal (R diag(d) R^T)."""
    if frame == "enu":
        return lambda d: (float(d[1]), float(d[0]), float(d[2]))
    return lambda d: tuple(float(c) for c in d)


@dataclass
class Trajectory:
    """The ground station's desired trajectory p_d(t) (NED) with its derivatives."""

    kind: str = "circle"
    radius: float = 0.75
    omega: float = math.pi / 5.0
    center: Vec3 = (0.0, 0.0, -1.0)
    phase: float = 0.0
    frame: str = "ned"
    fields: str = "pva"
    rate: float = 50.0

    def __post_init__(self):
        if self.kind not in ("circle", "hold"):
            raise ScenarioError(f"trajectory kind must be 'circle' or 'hold', got {self.kind!r}")
        if self.fields not in FIELDS:
            raise ScenarioError(f"trajectory fields must be one of {FIELDS}, got {self.fields!r}")
        if not self.rate > 0:
            raise ScenarioError("trajectory rate must be positive")

    def at(self, t: float) -> tuple[Vec3, Vec3, Vec3]:
        """(p_d, p_d', p_d'') at time t, in NED."""
        c = self.center
        if self.kind == "hold":
            return c, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
        r, w = self.radius, self.omega
        s, co = math.sin(w * t + self.phase), math.cos(w * t + self.phase)
        # The circle is drawn in the frame the file was written in, then rotated.
        p = (r * s, r * co, 0.0)
        v = (r * w * co, -r * w * s, 0.0)
        a = (-r * w * w * s, -r * w * w * co, 0.0)
        if self.frame == "enu":
            p, v, a = enu_to_ned(p), enu_to_ned(v), enu_to_ned(a)
        return (c[0] + p[0], c[1] + p[1], c[2] + p[2]), v, a

    def setpoint(self, t: float) -> Setpoint:
        """The setpoint the ground station sends at time t."""
        p, v, a = self.at(t)
        return Setpoint(p, v if "v" in self.fields else None, a if "a" in self.fields else None)


@dataclass
class NoiseSpec:
    sigma_p: float = 0.0
    sigma_v: float = 0.0
    sigma_att: float = 0.0
    seed: int = 0


@dataclass
class Scenario:
    name: str
    duration: float
    plant: str
    params: Params
    trajectory: Trajectory
    attack: Attack
    disturbances: DisturbanceSchedule
    noise: NoiseSpec
    description: str = ""
    source: Optional[str] = None
    raw: dict = field(default_factory=dict)

    def describe(self) -> dict:
        """A JSON-able summary (what a report or a JSON document records)."""
        return {"name": self.name, "source": self.source, "duration": self.duration,
                "plant": self.plant, "attack": self.attack.describe(),
                "disturbances": [{"value": list(w.value), "start": w.start,
                                  "end": None if math.isinf(w.end) else w.end}
                                 for w in self.disturbances.windows],
                "noise": {"sigma_p": self.noise.sigma_p, "sigma_v": self.noise.sigma_v,
                          "sigma_att": self.noise.sigma_att, "seed": self.noise.seed},
                "fields": self.trajectory.fields, "frame": "ned"}


def _search_dirs() -> list[Path]:
    here = Path(__file__).resolve().parent
    return [Path.cwd() / "configs" / "scenarios", here.parent / "configs" / "scenarios"]


def find_scenario(name_or_path: str) -> Path:
    """A file path, or the name of a scenario in configs/scenarios/."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        if not p.is_file():
            raise ScenarioError(f"scenario file {name_or_path!r} does not exist")
        return p
    for d in _search_dirs():
        cand = d / f"{name_or_path}.toml"
        if cand.is_file():
            return cand
    known = sorted({q.stem for d in _search_dirs() if d.is_dir() for q in d.glob("*.toml")})
    hint = f"; known scenarios: {', '.join(known)}" if known else ""
    raise ScenarioError(f"no scenario named {name_or_path!r}{hint}")


def list_scenarios() -> list[str]:
    return sorted({q.stem for d in _search_dirs() if d.is_dir() for q in d.glob("*.toml")})


_TOP = {"name", "description", "frame", "duration", "plant", "trajectory", "attack",
        "disturbance", "noise", "vehicle"}


def _check_keys(table: dict, allowed: set, where: str):
    extra = set(table) - allowed
    if extra:
        raise ScenarioError(f"unknown key(s) in {where}: {', '.join(sorted(extra))}")


def scenario_from_dict(doc: dict, source: Optional[str] = None) -> Scenario:
    _check_keys(doc, _TOP, "the scenario")
    frame = doc.get("frame", "ned")
    if frame not in FRAMES:
        raise ScenarioError(f"frame must be one of {FRAMES}, got {frame!r}")
    conv = _conv(frame)
    conv_diag = _conv_diag(frame)
    try:
        duration = float(doc.get("duration", 30.0))
    except (TypeError, ValueError):
        raise ScenarioError("duration must be a number of seconds") from None
    if not duration > 0:
        raise ScenarioError("duration must be positive")
    plant = doc.get("plant", "rigid-body")
    if plant not in ("point-mass", "rigid-body"):
        raise ScenarioError(f"plant must be 'point-mass' or 'rigid-body', got {plant!r}")
    try:
        veh = dict(doc.get("vehicle", {}))
        _check_keys(veh, {"mass", "inertia", "kp", "kv", "k_att", "k_rate", "d_p", "d_v",
                          "max_tilt_deg", "max_accel"}, "[vehicle]")
        if "d_p" in veh:
            veh["d_p"] = conv_diag(veh["d_p"])
        if "d_v" in veh:
            veh["d_v"] = conv_diag(veh["d_v"])
        for k in ("kp", "kv"):  # per world axis; k_att, k_rate, inertia are body axes
            if k in veh:
                veh[k] = conv_diag(veh[k])
        if "max_tilt_deg" in veh:
            veh["max_tilt"] = math.radians(float(veh.pop("max_tilt_deg")))
        params = Params(**veh)

        tr = dict(doc.get("trajectory", {}))
        _check_keys(tr, {"kind", "radius", "omega", "center", "phase", "fields", "rate"}, "[trajectory]")
        if "center" in tr:
            tr["center"] = conv(tr["center"])
        elif frame == "enu":
            tr["center"] = conv((0.0, 0.0, 1.0))
        traj = Trajectory(frame=frame, **tr)

        at = dict(doc.get("attack", {}))
        for k in ("delta_inf", "magnitude", "rate", "limit"):
            if k in at:
                at[k] = conv(at[k]) if k != "limit" else conv_diag(at[k])
        if "varpi" in at:
            at["varpi"] = conv_diag(at["varpi"])
        if "V" in at and frame == "enu":
            V = [list(map(float, r)) for r in at["V"]]
            if len(V) == 2 and all(len(r) == 3 for r in V):  # printed 2x3: columns are axes
                V = [list(c) for c in zip(*V)]
            if len(V) != 3:
                raise ScenarioError("attack V must be 3x2 (or the paper's printed 2x3)")
            at["V"] = [V[1], V[0], [-c for c in V[2]]]
        attack = make_attack(at)

        wins = []
        for i, w in enumerate(doc.get("disturbance", [])):
            _check_keys(w, {"value", "start", "end"}, f"[[disturbance]] #{i + 1}")
            end = w.get("end")
            wins.append(DisturbanceWindow(conv(w["value"]), float(w["start"]),
                                          math.inf if end is None else float(end)))
        nz = dict(doc.get("noise", {}))
        _check_keys(nz, {"sigma_p", "sigma_v", "sigma_att", "seed"}, "[noise]")
        noise = NoiseSpec(**{k: (int(v) if k == "seed" else float(v)) for k, v in nz.items()})
    except ScenarioError:
        raise
    except (ValueError, TypeError, KeyError) as exc:
        raise ScenarioError(f"{source or 'scenario'}: {exc}") from None
    return Scenario(name=str(doc.get("name", Path(source).stem if source else "scenario")),
                    duration=duration, plant=plant, params=params, trajectory=traj,
                    attack=attack, disturbances=DisturbanceSchedule(wins), noise=noise,
                    description=str(doc.get("description", "")), source=source, raw=doc)


def load_scenario(name_or_path: str, overrides: Optional[Callable[[dict], None]] = None) -> Scenario:
    path = find_scenario(name_or_path)
    try:
        doc = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{path}: not valid TOML: {exc}") from None
    except OSError as exc:
        raise ScenarioError(f"{path}: {exc.strerror}") from None
    if overrides is not None:
        overrides(doc)
    return scenario_from_dict(doc, str(path))
