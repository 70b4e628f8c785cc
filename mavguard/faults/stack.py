"""The fault stack: GCS -> [GCS relay] -> guard -> relay -> mock PX4 vehicle on the
paper's circle (no attack, no disturbance), all on loopback; guard restarts and vehicle
reboots on the same ports."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Optional, Sequence

from sitl_mock.testing import REALTIME

from .relay import RelayProcess, start_relay

__all__ = ["circle_scenario", "FaultStack", "start_fault_stack"]


def circle_scenario(work: Path, duration: float) -> Path:
    """The paper's circle (paper-bias's trajectory and vehicle) with no attack and no
    disturbance: every attack or AUD flag on it is a false alarm."""
    import tomllib

    from sitl_mock.scenario import find_scenario

    from ..testing import toml_dumps

    doc = tomllib.loads(find_scenario("paper-bias").read_text())
    doc.pop("attack", None)
    doc.pop("disturbance", None)
    doc["name"] = "circle"
    doc["description"] = "the paper's circle, no attack, no disturbance"
    doc["duration"] = float(duration)
    work.mkdir(parents=True, exist_ok=True)
    out = work / "circle.toml"
    out.write_text(toml_dumps(doc))
    return out


class FaultStack:
    """guard, vehicle-side relay, vehicle (and an optional GCS-side relay); ``stop()``
    stops them all and returns their stopped lines."""

    def __init__(self, work: Path, speed: float, mode: str, config: Optional[Path], scenario: Path,
                 lead_in, realtime: Optional[int], record: bool = True):
        self.work, self.speed, self.mode, self.config = work, speed, mode, config
        self.record = record
        self.scenario, self.lead_in, self.realtime = scenario, lead_in, realtime
        self.t0 = lead_in.t0
        self.guard = None
        self.relay: Optional[RelayProcess] = None
        self.gcs_relay: Optional[RelayProcess] = None
        self.vehicle = None
        self.guards: list = []  # every guard started: (process, mcap, tlog)
        self.vehicles: list = []
        self.summaries: list = []  # the stopped guards' summaries, in order
        self.vehicle_finals: list = []
        self.final: dict = {}

    @property
    def gcs_url(self) -> str:
        return (self.gcs_relay or self.guard).client_url

    def start_guard(self, gcs_port: int = 0, vehicle_port: int = 0, extra_args: Sequence[str] = ()):
        from ..testing import start_guard

        k = len(self.guards)
        mcap, tlog = self.work / f"guard{k}.mcap", self.work / f"guard{k}.tlog"
        if not self.record:
            mcap = tlog = None
        g = start_guard(f"udpin:127.0.0.1:{vehicle_port}", gcs=f"udpin:127.0.0.1:{gcs_port}", mode=self.mode,
                        config=self.config, record=mcap, tlog=tlog, realtime=self.realtime,
                        status_interval=1.0, extra_args=extra_args)
        self.guard = g
        self.guards.append((g, mcap, tlog))
        return g

    def stop_guard(self) -> dict:
        g = self.guard
        s = g.stop()
        self.summaries.append(s)
        self.guard = None
        return s

    def restart_guard(self) -> tuple:
        """Stop the guard and start a new one on the same two ports: (stopped wall, ready wall)."""
        gp, vp = self.guard.port, self.guard.vehicle_port
        self.stop_guard()
        w_stop = time.monotonic()
        self.start_guard(gp, vp)
        return w_stop, time.monotonic()

    def start_vehicle(self, initial_position) -> None:
        from sitl_mock.testing import start_vehicle

        # "--initial-position=N,E,D" in one word: sitl_mock.testing passes it as two, which
        # argparse takes for an option when N is negative
        pos = ",".join(repr(float(c)) for c in initial_position)
        v = start_vehicle("px4", speed=self.speed, link=f"udpout:127.0.0.1:{self.relay.port}",
                          scenario=str(self.scenario), airborne=True, extra_args=[f"--initial-position={pos}"],
                          setpoint_log=self.work / f"setpoints{len(self.vehicles)}.jsonl", realtime=self.realtime)
        self.vehicle = v
        self.vehicles.append(v)

    def reboot_vehicle(self, position) -> tuple:
        """Stop the vehicle and start a new one (clock from 0) where it was: (stopped, ready) wall."""
        self.vehicle_finals.append(self.vehicle.stop())
        w_stop = time.monotonic()
        self.start_vehicle(position)
        return w_stop, time.monotonic()

    def stop(self) -> dict:
        if self.vehicle is not None:
            self.vehicle_finals.append(self.vehicle.stop())
            self.vehicle = None
        for name in ("relay", "gcs_relay"):
            r = getattr(self, name)
            if r is not None and name not in self.final:
                self.final[name] = r.stop()
        if self.guard is not None:
            self.stop_guard()
        for g, _, _ in self.guards:  # a guard that failed to start or was replaced: stopped too
            g.stop()
        self.final["guards"] = self.summaries
        self.final["vehicles"] = self.vehicle_finals
        return self.final

    def kill(self) -> None:
        for p in [self.vehicle, self.relay, self.gcs_relay, self.guard]:
            if p is not None:
                p.kill()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop()


def start_fault_stack(work: Path, *, speed: float = 1.0, mode: str = "compensate", duration: float = 30.0,
                      gcs_relay: bool = False, account: bool = False, absorb: bool = False,
                      config_sections: Optional[dict] = None, seed: int = 0, record: bool = True,
                      realtime: Optional[int] = REALTIME) -> FaultStack:
    """GCS -> [GCS relay] -> guard -> relay -> mock PX4 vehicle (the paper's rigid body on
    the paper's circle, no attack, no AUD), all on 127.0.0.1 ephemeral ports."""
    from ..gcs import LeadIn
    from ..testing import default_t0, guard_config_for
    from sitl_mock.scenario import load_scenario

    work = Path(work)
    scenario = circle_scenario(work, duration + 5.0)
    lead = LeadIn(load_scenario(str(scenario)).trajectory, default_t0(speed))
    config = guard_config_for(str(scenario), work, **(config_sections or {}))
    st = FaultStack(work, speed, mode, config, scenario, lead, realtime, record)
    try:
        g = st.start_guard()
        st.relay = start_relay(g.vehicle_port, seed=seed, account=account, absorb=absorb,
                               dump=work / "relay-vehicle.json" if account else None, realtime=realtime)
        if gcs_relay:
            st.gcs_relay = start_relay(g.port, seed=seed + 1, account=account, absorb=absorb,
                                       dump=work / "relay-gcs.json" if account else None, realtime=realtime)
        st.start_vehicle(lead.start_position)
    except BaseException:
        st.stop()
        raise
    return st
