"""In-process reproduction: a lockstep closed loop with no sockets (``mavguard sim``).

    GCS (scenario trajectory) -> guard (Engine.forward) -> attacker (Attack.tamper) -> plant
    plant -> telemetry (sample-and-hold at the telemetry rate, optional noise) -> guard (Engine.step)

The plant (sitl_mock.dynamics) steps at ``plant_rate`` (500 Hz); the guard sees a
sample every 1/rate seconds and its correction is held until the next one, as it
is on a real link.  The ground station's setpoint is re-sent every plant step
unless ``setpoint_rate`` is given (the paper's trajectory is continuous), and the
attacker tampers with each one exactly as the in-path attacker process does:
position gets delta, and velocity / acceleration get delta' / delta'' when the
setpoint carries them.

Each run is made three times, one per arm:
  none          the guard only watches (monitor mode): the undefended flight
  compensation  u_c = -F_hat (the estimate alone)
  ismsc         u_c = -rho sigma / max(|sigma|, phi) - F_hat (Eq. 39)

Metrics (Section 6.4) from attack onset, on the true state at the plant rate:
  Upsilon_p = mean |p - p_d|,  Gamma_p = std |p - p_d|  (n - 1)
  Upsilon_xi, Gamma_xi the same for |xi - xi_d|, where xi_d is the attitude that
  Eq. 3 gives for the trusted trajectory's acceleration (what a perfect tracker of
  the GCS's trajectory would fly); xi is the rigid body's attitude, or for the point
  mass the attitude Eq. 3 gives for its commanded acceleration.
"""

from __future__ import annotations

import math
import multiprocessing as mp
import time
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from sitl_mock.attacks import Hybrid, NoAttack
from sitl_mock.dynamics import Noise, Setpoint, attitude_target, make_plant
from sitl_mock.scenario import Scenario

from .config import GuardConfig
from .estimation.detector import ATTACK, AUD_AND_ATTACK, FLAG_NAMES
from .estimation.engine import Engine
from .estimation.model import Reference

ARMS = {"none": "none", "compensation": "estimate", "ismsc": "ismsc"}
NOISE = {"sigma_p": 0.02, "sigma_v": 0.05, "sigma_att": 0.005, "sigma_rate": 0.02}
DIVERGED = 50.0  # |p - p_d| beyond this ends a run as diverged [m]


def to_reference(sp: Setpoint) -> Reference:
    return Reference(sp.position, sp.velocity, sp.acceleration, sp.yaw)


def to_setpoint(ref: Reference) -> Setpoint:
    def f(a):
        return None if a is None else (float(a[0]), float(a[1]), float(a[2]))
    return Setpoint(f(ref.position), f(ref.velocity), f(ref.acceleration), ref.yaw)


def harmonic_omega(scenario: Scenario) -> float:
    """The harmonic attack's frequency, which the paper assumes known (Eq. 9: W known)."""
    att = scenario.attack
    if not isinstance(att, Hybrid):
        return 0.0
    w = np.linalg.eigvals(np.array(att.W, dtype=float))
    return float(np.max(np.abs(w.imag)))


@dataclass
class ArmResult:
    arm: str
    mae_p: float
    std_p: float
    mae_att: float
    std_att: float
    flags: list
    first_attack_flag: Optional[float]
    u_c_max: float
    diverged: Optional[float]
    false_flags_before_onset: int
    phases: list = field(default_factory=list)
    wall: float = 0.0
    engine_us: float = 0.0

    def as_dict(self) -> dict:
        return {"mae_p": self.mae_p, "std_p": self.std_p, "mae_att": self.mae_att,
                "std_att": self.std_att, "u_c_max": self.u_c_max, "diverged_at": self.diverged,
                "first_attack_flag": self.first_attack_flag,
                "false_flags_before_onset": self.false_flags_before_onset,
                "phases": self.phases, "flags": self.flags, "wall_s": self.wall,
                "engine_us_per_sample": self.engine_us}


def _stats(x: list) -> tuple[float, float]:
    if not x:
        return math.nan, math.nan
    a = np.asarray(x)
    return float(a.mean()), float(a.std(ddof=1)) if a.size > 1 else 0.0


def _events(scenario: Scenario) -> list[float]:
    ev = set(scenario.disturbances.onsets())
    if not isinstance(scenario.attack, NoAttack):
        ev.add(scenario.attack.onset)
    return sorted(t for t in ev if t < scenario.duration)


def run_arm(scenario: Scenario, guard: GuardConfig, gains: dict, arm: str, plant: Optional[str] = None,
            rate: Optional[float] = None, noise: bool = False, plant_rate: float = 500.0,
            setpoint_rate: Optional[float] = None, trace: Optional[list] = None,
            delivery: float = 0.0, told: Optional[float] = None) -> ArmResult:
    """One closed-loop flight of ``scenario`` with the guard compensating as ``arm`` says.

    ``delivery``: each setpoint the guard forwards reaches the plant that much later (a
    link's latency, in vehicle seconds, rounded to the plant's steps); ``told``: how much
    later the engine is told it is in force (default: ``delivery``, the arrival)."""
    t0w = time.perf_counter()
    rate = rate or guard.telemetry.rate
    kind = plant or scenario.plant
    dtp = 1.0 / plant_rate
    every = max(1, int(round(plant_rate / rate)))
    sp_every = 1 if setpoint_rate is None else max(1, int(round(plant_rate / setpoint_rate)))
    p0, v0, _ = scenario.trajectory.at(0.0)
    plnt = make_plant(kind, scenario.params, position=p0, velocity=v0)
    nz = NOISE if noise else {}
    meas = Noise(nz.get("sigma_p", 0.0), nz.get("sigma_v", 0.0), nz.get("sigma_att", 0.0),
                 nz.get("sigma_rate", 0.0), seed=scenario.noise.seed + 1)
    if not noise and any((scenario.noise.sigma_p, scenario.noise.sigma_v)):
        meas = Noise(scenario.noise.sigma_p, scenario.noise.sigma_v, scenario.noise.sigma_att,
                     0.0, seed=scenario.noise.seed + 1)
    ecfg = guard.engine_config(gains, compensation=ARMS[arm])
    engine = Engine(ecfg)
    use_att = guard.telemetry.use_attitude
    onset = scenario.attack.onset if not isinstance(scenario.attack, NoAttack) else math.inf
    events = _events(scenario)
    n = int(round(scenario.duration * plant_rate))
    errs_p, errs_att, ph_t = [], [], []
    flags, last, first_attack, u_max, diverged, false_flags = [], None, None, 0.0, None, 0
    eng_time, eng_n = 0.0, 0
    sp_gcs = scenario.trajectory.setpoint(0.0)
    late = int(round(delivery * plant_rate))  # plant steps from the guard to the plant
    told = late / plant_rate if told is None else told  # the arrival, as the plant has it
    in_flight: list = []  # (plant step it arrives at, setpoint), in the order sent
    for k in range(n + 1):
        t = k * dtp
        if k % sp_every == 0:
            sp_gcs = scenario.trajectory.setpoint(t)
        if k % every == 0:
            st = meas.apply(plnt.state)
            e0 = time.perf_counter()
            out = engine.step(t, st.position, st.velocity, to_reference(sp_gcs),
                              (*st.attitude, *st.rates) if use_att else None)
            eng_time += time.perf_counter() - e0
            eng_n += 1
            u_max = max(u_max, float(np.linalg.norm(out.u_c)))
            key = (out.flag, out.compensated)
            if key != last:
                flags.append({"t": round(t, 6), "flag": out.flag, "name": FLAG_NAMES[out.flag],
                              "compensated": out.compensated})
                last = key
                if out.flag != 0 and t < min(events, default=math.inf):
                    false_flags += 1
            if first_attack is None and out.flag in (ATTACK, AUD_AND_ATTACK) and t >= onset:
                first_attack = t
            if trace is not None:
                trace.append({"t": t, "flag": out.flag, "F_hat": out.F_hat.tolist(),
                              "u_c": out.u_c.tolist(), "r": out.r, "e_p": out.e_p.tolist(),
                              "x_tilde": out.x_tilde.tolist(), "p": list(plnt.state.position),
                              "p_d": list(scenario.trajectory.at(t)[0]),
                              "upper": out.upper.tolist(), "lower": out.lower.tolist(),
                              "sigma": out.sigma.tolist(),
                              "F_a": engine.model.attack_effect(to_reference(sp_gcs),
                                                                *scenario.attack.at(t)).tolist()})
        if k == n:
            break
        if k % sp_every == 0 or k % every == 0:
            # each setpoint the GCS sends passes the guard, then the attacker
            fwd_ref = engine.forward(to_reference(sp_gcs), t)
            engine.forwarded(fwd_ref, t + told)
            fwd = to_setpoint(fwd_ref)
            if late == 0:
                plnt.set_setpoint(scenario.attack.tamper(fwd, t))
            else:
                in_flight.append((k + late, fwd))
        while in_flight and in_flight[0][0] <= k:
            plnt.set_setpoint(scenario.attack.tamper(in_flight.pop(0)[1], t))
        plnt.set_disturbance(scenario.disturbances.at(t))
        plnt.step(dtp)
        s = plnt.state
        pd, _, ad = scenario.trajectory.at(t + dtp)
        err = math.dist(s.position, pd)
        if not math.isfinite(err) or err > DIVERGED:
            diverged = t + dtp
            break
        if t + dtp >= onset:
            att_d = attitude_target(ad, 0.0, scenario.params)[:2]
            att = s.attitude if kind == "rigid-body" else (*attitude_target(s.accel_command, 0.0, scenario.params)[:2], 0.0)
            e_att = math.sqrt((att[0] - att_d[0]) ** 2 + (att[1] - att_d[1]) ** 2 + _wrap(att[2]) ** 2)
            errs_p.append(err)
            errs_att.append(e_att)
            ph_t.append(t + dtp)
    mae_p, std_p = _stats(errs_p)
    mae_a, std_a = _stats(errs_att)
    if diverged is not None:
        mae_p = std_p = mae_a = std_a = math.inf
    phases = []
    if errs_p and diverged is None:
        marks = [e for e in events if e >= onset] + [scenario.duration]
        tt = np.asarray(ph_t)
        ep = np.asarray(errs_p)
        for a, b in zip(marks[:-1], marks[1:]):
            sel = (tt >= a) & (tt < b)
            if sel.any():
                phases.append({"from": a, "to": b, "mae_p": float(ep[sel].mean())})
    return ArmResult(arm, mae_p, std_p, mae_a, std_a, flags, first_attack, u_max, diverged, false_flags,
                     phases, time.perf_counter() - t0w, 1e6 * eng_time / max(eng_n, 1))


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def guard_for(scenario: Scenario, guard: GuardConfig, noise: bool, rate: Optional[float]) -> GuardConfig:
    """The guard configuration a scenario runs with: its noise and (known) attack frequency."""
    upd = {}
    if noise:
        upd.update(NOISE)
    elif scenario.noise.sigma_p or scenario.noise.sigma_v:
        upd.update(sigma_p=scenario.noise.sigma_p, sigma_v=scenario.noise.sigma_v)
    if rate:
        upd["rate"] = float(rate)
    g = guard.updated("telemetry", **upd) if upd else guard
    w = harmonic_omega(scenario)
    if w > 0 and g.estimator.attack_omega == 0.0 and g.estimator.kind == "lagaware":
        g = g.updated("estimator", attack_omega=w)
    return g


def run_scenario(scenario: Scenario, guard: GuardConfig, gains: dict, plant: Optional[str] = None,
                 rate: Optional[float] = None, noise: bool = False, arms=tuple(ARMS),
                 setpoint_rate: Optional[float] = None, jobs: int = 1) -> dict:
    """All arms of one scenario; the JSON document of ``mavguard sim --json``."""
    g = guard_for(scenario, guard, noise, rate)
    args = [(scenario, g, gains, arm, plant, rate, noise, 500.0, setpoint_rate) for arm in arms]
    if jobs > 1 and len(args) > 1:
        with mp.get_context("fork").Pool(min(jobs, len(args))) as pool:
            results = pool.starmap(run_arm, args)
    else:
        results = [run_arm(*a) for a in args]
    res = dict(zip(arms, results))
    main = res.get("ismsc") or results[-1]
    onset = None if isinstance(scenario.attack, NoAttack) else scenario.attack.onset
    doc = {
        "scenario": scenario.describe(),
        "plant": plant or scenario.plant,
        "rate": rate or g.telemetry.rate,
        "noise": NOISE if noise else None,
        "guard": {"estimator": g.estimator.kind, "attack_omega": g.estimator.attack_omega,
                  "delivery": g.compensation.delivery, "rho": g.compensation.rho,
                  "lag_wn": g.vehicle.lag_wn, "lag_zeta": g.vehicle.lag_zeta, "config": g.source},
        "flags": main.flags,
        "detection": {"onset": onset, "first_attack_flag": main.first_attack_flag,
                      "delay": None if (onset is None or main.first_attack_flag is None)
                      else main.first_attack_flag - onset},
        "metrics": {arm: r.as_dict() for arm, r in res.items()},
    }
    return doc
