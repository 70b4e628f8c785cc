"""Write a tlog of a simulated flight: a test and benchmark input for ``mavguard replay``.

The flight is the lockstep closed loop of ``mavguard sim`` (the sitl_mock plant, the
attacker of the scenario between guard and plant), recorded the way ``mavguard proxy
--tlog`` records a guarded link: every telemetry frame the vehicle sends (link 0),
every setpoint as forwarded to the vehicle (link 3) and the GCS's original of each
rewritten setpoint just before it (link 1).  The vehicle streams HEARTBEAT (1 Hz,
PX4 OFFBOARD, armed), SYS_STATUS (1 Hz), LOCAL_POSITION_NED and ATTITUDE (``rate``)
on its own clock; the GCS streams SET_POSITION_TARGET_LOCAL_NED at ``rate`` and its
HEARTBEAT at 1 Hz.

``messy`` options make the log look like real ones: a reboot, a telemetry gap,
MAVLink 1 frames mixed in, a second vehicle, a GCS that never sends local setpoints.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Optional

import numpy as np
from pymavlink.dialects.v20 import common as mav2

from sitl_mock.dynamics import Noise, make_plant
from sitl_mock.scenario import load_scenario

from ..config import GuardConfig
from ..estimation.engine import Engine
from ..estimation.gains import load_gains
from ..paths import shipped
from ..recording import TlogWriter
from ..sim import guard_for, to_reference, to_setpoint


@dataclass
class SynthOptions:
    scenario: str = "paper-bias"
    duration: Optional[float] = None  # vehicle seconds (default: the scenario's)
    rate: float = 50.0
    setpoint_rate: Optional[float] = None  # the GCS's setpoints [Hz] (default: the telemetry rate)
    compensate: bool = True
    plant: Optional[str] = None
    t0_wall: float = 1.7e9  # wall clock of the first record [s]
    reboot_at: Optional[float] = None  # vehicle time at which time_boot_ms restarts from 0
    gap: Optional[tuple] = None  # (start, end) vehicle seconds without telemetry
    mavlink1_every: int = 0  # every N-th telemetry frame as MAVLink 1
    second_vehicle: bool = False  # a second sysid hovering (its own heartbeats and telemetry)
    global_setpoints_only: bool = False  # the GCS sends POSITION_TARGET_GLOBAL_INT, no local setpoints


def write_flight_tlog(path: str, opts: SynthOptions, guard=None, gains=None) -> dict:
    """Fly the scenario in lockstep and write its tlog; return what the live engine said."""
    os.environ.setdefault("MAVLINK20", "1")
    sc = load_scenario(opts.scenario)
    duration = opts.duration or sc.duration
    kind = opts.plant or sc.plant
    if guard is None:
        guard = GuardConfig.load(str(shipped("guard-point-mass.toml" if kind == "point-mass" else "guard.toml")))
    gains = gains or load_gains(shipped("gains/default.json"))
    g = guard_for(sc, guard, False, opts.rate)
    engine = Engine(g.engine_config(gains, compensation=g.compensation.mode if opts.compensate else "none"))
    plant_rate = 500.0
    dtp = 1.0 / plant_rate
    every = int(round(plant_rate / opts.rate))
    sp_every = int(round(plant_rate / (opts.setpoint_rate or opts.rate)))
    if sp_every % every:
        raise ValueError("setpoint_rate must divide the telemetry rate")
    p0, v0, _ = sc.trajectory.at(0.0)
    plant = make_plant(kind, sc.params, position=p0, velocity=v0)
    noise = Noise(sc.noise.sigma_p, sc.noise.sigma_v, sc.noise.sigma_att, 0.0, seed=sc.noise.seed + 1)
    veh = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
    veh1 = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
    veh2 = mav2.MAVLink(None, srcSystem=2, srcComponent=1)
    gcs = mav2.MAVLink(None, srcSystem=255, srcComponent=190)
    out = {"flags": [], "F_hat": [], "t": []}
    n = int(round(duration * plant_rate))
    boot0 = 0.0
    tel = 0
    custom = (6 << 16)  # PX4 OFFBOARD
    base = 1 | 128 | 8 | 16  # custom mode, armed, guided, stabilised
    with TlogWriter(path) as tl:
        def put(msg, t_wall, link, v1=False, mav=None):
            m = mav or veh
            buf = msg.pack(m, force_mavlink1=v1)
            m.seq = (m.seq + 1) % 256
            tl.write(bytes(buf), (int(t_wall * 1e6) & ~3) | link)

        fwd = None
        last = None
        for k in range(n + 1):
            t = k * dtp
            wall = opts.t0_wall + t
            if opts.reboot_at is not None and t >= opts.reboot_at and boot0 == 0.0:
                boot0 = t
            tb = int(round((t - boot0) * 1000))
            in_gap = opts.gap is not None and opts.gap[0] <= t < opts.gap[1]
            sp = sc.trajectory.setpoint(t)
            if k % every == 0:
                if k % int(plant_rate) == 0:
                    put(mav2.MAVLink_heartbeat_message(2, 12, base, custom, 4, 3), wall, 0)
                    put(mav2.MAVLink_sys_status_message(0, 0, 0, 500, 12000, -1, 80, 0, 0, 0, 0, 0, 0),
                        wall, 0)
                    put(mav2.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3), wall, 3, mav=gcs)
                    if opts.second_vehicle:
                        put(mav2.MAVLink_heartbeat_message(2, 12, base, custom, 4, 3), wall, 0, mav=veh2)
                st = noise.apply(plant.state)
                if not in_gap:
                    tel += 1
                    v1 = bool(opts.mavlink1_every) and tel % opts.mavlink1_every == 0
                    m = veh1 if v1 else veh
                    put(mav2.MAVLink_local_position_ned_message(tb, *st.position, *st.velocity), wall, 0,
                        v1, m)
                    put(mav2.MAVLink_attitude_message(tb, *st.attitude, *st.rates), wall + 1e-4, 0, v1, m)
                    if opts.second_vehicle:
                        put(mav2.MAVLink_local_position_ned_message(tb, 3.0, 3.0, -2.0, 0, 0, 0), wall, 0,
                            mav=veh2)
                    o = engine.step(t, st.position, st.velocity, to_reference(sp), (*st.attitude, *st.rates))
                    key = (o.flag, o.compensated)
                    if key != last:
                        out["flags"].append({"t": t, "flag": o.flag, "compensated": o.compensated})
                        last = key
                    out["t"].append(t)
                    out["F_hat"].append(o.F_hat.copy())
                if k % sp_every == 0:
                    # the GCS's setpoint, as the guard forwards it
                    ref = to_reference(sp)
                    fwd_ref = engine.forward(ref, t)
                    engine.forwarded(fwd_ref, t)
                    fwd = to_setpoint(fwd_ref)
                    wall_sp = wall + 5e-4
                    if opts.global_setpoints_only:
                        put(mav2.MAVLink_position_target_global_int_message(tb, 6, 0b110111111000, 0, 0, 10.0,
                                                                            0, 0, 0, 0, 0, 0, 0, 0), wall_sp, 3,
                            mav=gcs)
                    else:
                        orig = _setpoint(mav2, tb, sp)
                        new = _setpoint(mav2, tb, fwd)
                        if fwd_ref is not ref:
                            ob = orig.pack(gcs)
                            tl.write(bytes(ob), (int(wall_sp * 1e6) & ~3) | 1)
                            nb = new.pack(gcs)
                            tl.write(bytes(nb), (int(wall_sp * 1e6) & ~3) | 3)
                        else:
                            ob = orig.pack(gcs)
                            tl.write(bytes(ob), (int(wall_sp * 1e6) & ~3) | 3)
                        gcs.seq = (gcs.seq + 1) % 256
            if k == n:
                break
            plant.set_setpoint(sc.attack.tamper(fwd, t))
            plant.set_disturbance(sc.disturbances.at(t))
            plant.step(dtp)
    out["F_hat"] = np.array(out["F_hat"])
    out["t"] = np.array(out["t"])
    return out


def _setpoint(mav2, tb: int, sp):
    """SET_POSITION_TARGET_LOCAL_NED for a sitl_mock Setpoint (absent fields masked)."""
    mask = 0b110000000000  # yaw, yaw rate ignored
    p = sp.position or (0.0, 0.0, 0.0)
    v = sp.velocity or (0.0, 0.0, 0.0)
    a = sp.acceleration or (0.0, 0.0, 0.0)
    if sp.position is None:
        mask |= 0b111
    if sp.velocity is None:
        mask |= 0b111000
    if sp.acceleration is None:
        mask |= 0b111000000
    return mav2.MAVLink_set_position_target_local_ned_message(tb, 1, 1, 1, mask, *p, *v, *a, 0.0, 0.0)
