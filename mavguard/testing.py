"""Start the guard, the mock vehicle and the attacker on free loopback ports, for tests.

Process helpers (no pytest needed)::

    from mavguard.testing import start_stack, fly_scenario

    with start_stack(scenario="paper-bias", speed=5, mode="compensate", work_dir=tmp) as stack:
        result = fly_scenario(stack)           # the scripted GCS flies the circle
    print(result["metrics"]["mae_p"], result["flags"])

``start_stack`` starts, on ``127.0.0.1`` with ephemeral ports, the guard
(``mavguard proxy``), the in-path attacker (``sitl-mock attacker``, unless
``attack=None`` and no scenario) and the mock vehicle (``sitl-mock vehicle``), wired

    your GCS --> guard.client_url --> guard --> attacker --> vehicle

The vehicle is started *last* (the guard and the attacker listen on their vehicle
side and learn it when it first sends), so the vehicle clock starts at 0 when the
rest is ready and a scenario's schedule holds whatever the start-up time.  Scenario
times are the paper's: the GCS flies the circle from vehicle time ``t0`` on
(``gcs.LeadIn``), so the attack and AUD schedules are moved by ``t0`` (a shifted copy
of the scenario file in ``work_dir``).  ``start_guard`` alone wraps any vehicle URL.

Handles: ``GuardProcess`` (``.ready``, ``.client_url`` / ``.mavsdk_url`` for a GCS,
``.stop()`` -> the guard's summary line), ``Stack`` (``.guard``, ``.attacker``,
``.vehicle``, ``.lead_in``, ``.onset``, ``.stop()``).  Every process is stopped by pid
(SIGTERM, SIGKILL after 10 s) when the block or the fixture ends, pass or fail.

MAVProxy as a forwarder in the path (installed apart: ``MAVPROXY_RECIPE``)::

    with start_mavproxy(stack.gcs_url, out=f"udpout:127.0.0.1:{gcs_port}", tlog=tmp / "flight.tlog",
                        work_dir=tmp) as mavproxy:
        ...                                    # a GCS listening on gcs_port flies through it
    # stopped (process group, SIGTERM then SIGKILL): its tlog is complete

Pytest fixtures: once mavguard is installed, its pytest plugin (``mavguard.pytest_plugin``,
the ``pytest11`` entry point ``mavguard``) gives every test these and sitl_mock's
``sitl_vehicle`` and ``sitl_attacker``: a test only names them (importing them from
here works too)::

    from mavguard.testing import fly_scenario

    def test_guard(mavguard_stack, tmp_path):
        stack = mavguard_stack(scenario="paper-bias", speed=5, mode="compensate", work_dir=tmp_path)
        result = fly_scenario(stack)
        assert result["detection"]["delay"] < 1.0

``mavguard_stack(**start_stack kwargs)`` and ``mavguard_proxy(vehicle_url, **start_guard
kwargs)`` are factories; everything they started is stopped at teardown.
"""

from __future__ import annotations

import copy
import importlib.util
import json
import math
import os
import subprocess
import sys
import tempfile
import tomllib
from pathlib import Path
from typing import Optional, Sequence, Union

from sitl_mock.testing import (
    DEFAULT_DURATION,
    ChildProcess,
    SitlProcess,
    SitlProcessError,
    output_of,
    set_realtime,
    start_attacker,
    start_vehicle,
    stopping_factory,
)
from sitl_mock.attacks import NoAttack
from sitl_mock.scenario import find_scenario, load_scenario

from . import paths, sched
from .config import GuardConfig
from .gcs import LeadIn, ScriptedGcs, tracking_metrics
from .sim import harmonic_omega

__all__ = [
    "GuardProcess", "Stack", "SitlProcessError", "guard_argv", "start_guard", "start_stack",
    "fly_scenario", "shifted_scenario", "guard_config_for", "toml_dumps", "flag_sequence",
    "replay_against_live", "transitions",
    "DEFAULT_RAMP", "default_t0", "MavproxyProcess", "MAVPROXY_RECIPE", "mavproxy_argv", "start_mavproxy",
]

DEFAULT_RAMP = 2.0  # vehicle seconds of smooth lead-in onto the circle
#: the real-time priority of the stacks' processes (``start_stack``), where the system allows it
REALTIME = 10
_MAIN = "import sys; from mavguard.cli import main; sys.exit(main(sys.argv[1:]))"


def default_t0(speed: float) -> float:
    """Vehicle time at which the circle starts: the lead-in plus ~0.6 wall s to take OFFBOARD."""
    return round(DEFAULT_RAMP + max(1.0, 0.6 * speed), 3)


# --------------------------------------------------------------------------------------
# the guard as a process
# --------------------------------------------------------------------------------------

class GuardProcess(SitlProcess):
    """``client_url``: where a GCS sends to reach the vehicle through the guard."""

    program = "mavguard proxy"
    listen = "gcs"

    @property
    def gcs_url(self) -> str:
        return self.ready["gcs"]

    @property
    def vehicle_url(self) -> str:
        return self.ready["vehicle"]

    @property
    def vehicle_port(self) -> int:
        return int(self.vehicle_url.rsplit(":", 1)[1])


def guard_argv(vehicle: str, *, gcs: str = "udpin:127.0.0.1:0", mode: str = "monitor",
               config: Optional[Union[str, Path]] = None, gains: Optional[Union[str, Path]] = None,
               record: Optional[Union[str, Path]] = None, tlog: Optional[Union[str, Path]] = None,
               signing_key: Optional[str] = None, delivery: Optional[str] = None,
               duration: Optional[float] = DEFAULT_DURATION, status_interval: float = 1.0,
               realtime: Optional[int] = None, extra_args: Sequence[str] = ()) -> list[str]:
    argv = [sys.executable, "-c", _MAIN, "proxy", "--gcs", gcs, "--vehicle", vehicle, "--mode", mode,
            "--status-interval", repr(float(status_interval))]
    if realtime is not None:
        argv += ["--realtime", str(int(realtime))]
    for flag, val in (("--config", config), ("--gains", gains), ("--record", record), ("--tlog", tlog),
                      ("--signing-key", signing_key), ("--delivery", delivery)):
        if val is not None:
            argv += [flag, str(val)]
    if duration is not None:
        argv += ["--duration", repr(float(duration))]
    return argv + list(extra_args)


def start_guard(vehicle: str, *, ready_timeout: float = 30.0, **kwargs) -> GuardProcess:
    """Start ``mavguard proxy`` towards ``vehicle`` (a URL); returns once it is ready.

    Keyword arguments: gcs (default ``udpin:127.0.0.1:0``), mode, config, gains, record,
    tlog, signing_key (hex), delivery, duration (wall s), status_interval, extra_args.
    """
    return GuardProcess(guard_argv(vehicle, **kwargs), ready_timeout)


# --------------------------------------------------------------------------------------
# scenario files
# --------------------------------------------------------------------------------------

def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if hasattr(v, "tolist"):
        return _toml_value(v.tolist())
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def toml_dumps(doc: dict) -> str:
    """A small TOML writer for configuration-shaped documents (tables, arrays of tables)."""
    lines, tables, arrays = [], [], []
    for k, v in doc.items():
        if v is None:
            continue
        if isinstance(v, dict):
            tables.append((k, v))
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            arrays.append((k, v))
        else:
            lines.append(f"{k} = {_toml_value(v)}")
    for k, t in tables:
        lines += ["", f"[{k}]"] + [f"{kk} = {_toml_value(vv)}" for kk, vv in t.items() if vv is not None]
    for k, arr in arrays:
        for t in arr:
            lines += ["", f"[[{k}]]"] + [f"{kk} = {_toml_value(vv)}" for kk, vv in t.items() if vv is not None]
    return "\n".join(lines) + "\n"


def shifted_scenario(name: str, t0: float, out_dir: Union[str, Path]) -> Path:
    """A copy of scenario ``name`` with its attack and AUD schedule moved by ``t0`` seconds."""
    src = find_scenario(name)
    doc = tomllib.loads(src.read_text())
    doc = copy.deepcopy(doc)
    doc["name"] = f"{doc.get('name', src.stem)}+{t0:g}s"
    doc["description"] = f"{doc.get('description', '')} (schedule moved by {t0:g} s)"
    doc["duration"] = float(doc.get("duration", 30.0)) + t0
    at = doc.get("attack")
    if at and at.get("kind", "none") != "none":
        at["onset"] = float(at.get("onset", 5.0)) + t0
        if "until" in at:
            at["until"] = float(at["until"]) + t0
    for w in doc.get("disturbance", []):
        w["start"] = float(w["start"]) + t0
        if "end" in w:
            w["end"] = float(w["end"]) + t0
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    out = Path(out_dir) / f"{src.stem}-t0-{t0:g}.toml"
    out.write_text(toml_dumps(doc))
    return out


def guard_config_for(scenario_name: str, out_dir: Union[str, Path], base: Optional[str] = None,
                     **sections) -> Optional[Path]:
    """A guard config for a scenario: the shipped one, plus what the paper assumes known
    (a harmonic attack's frequency, Eq. 9's W), plus ``sections`` ({"telemetry": {...}}).
    None when the shipped config needs no change."""
    path = base or (str(paths.shipped(paths.DEFAULT_GUARD)) if paths.shipped(paths.DEFAULT_GUARD) else None)
    cfg = GuardConfig.load(path)
    sc = load_scenario(scenario_name)
    w = harmonic_omega(sc)
    changed = False
    if w > 0 and cfg.estimator.kind == "lagaware" and cfg.estimator.attack_omega == 0.0:
        cfg = cfg.updated("estimator", attack_omega=w)
        changed = True
    for sec, vals in sections.items():
        cfg = cfg.updated(sec, **vals)
        changed = True
    if not changed and base is None:
        return None
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    out = Path(out_dir) / f"guard-{Path(sc.source).stem}.toml"
    out.write_text("# written by mavguard.testing.guard_config_for\n" + toml_dumps(cfg.to_dict()))
    return out


# --------------------------------------------------------------------------------------
# the stack
# --------------------------------------------------------------------------------------

class Stack:
    """guard + attacker + vehicle, started by ``start_stack``; ``stop()`` stops all three."""

    def __init__(self):
        self.guard: Optional[GuardProcess] = None
        self.attacker = None
        self.vehicle = None
        self.scenario = None  # sitl_mock Scenario (unshifted: the paper's times)
        self.scenario_file: Optional[Path] = None
        self.lead_in = None
        self.t0 = 0.0
        self.speed = 1.0
        self.realtime: Optional[int] = None
        self.mode = "monitor"
        self.autopilot = "px4"
        self.attack_log: Optional[Path] = None
        self.record: Optional[Path] = None
        self.tlog: Optional[Path] = None
        self.final: dict = {}

    def _ground_end(self):
        """Where the ground side connects: the guard, else the attacker, else the vehicle."""
        for p in (self.guard, self.attacker, self.vehicle):
            if p is not None:
                return p
        raise RuntimeError("the stack runs no process")

    @property
    def gcs_url(self) -> str:
        return self._ground_end().client_url

    @property
    def mavsdk_url(self) -> str:
        return self._ground_end().mavsdk_url

    @property
    def onset(self) -> Optional[float]:
        """Vehicle time of the attack onset (None: no attack)."""
        if self.scenario is None or isinstance(self.scenario.attack, NoAttack):
            return None
        return self.scenario.attack.onset + self.t0

    @property
    def marks(self) -> list:
        """Vehicle times of the scenario's events (attack onset, AUD starts)."""
        if self.scenario is None:
            return []
        ev = [w.start + self.t0 for w in self.scenario.disturbances.windows]
        if self.onset is not None:
            ev.append(self.onset)
        return sorted(ev)

    @property
    def t_end(self) -> float:
        return self.t0 + (self.scenario.duration if self.scenario is not None else 30.0)

    def processes(self) -> list:
        return [p for p in (self.guard, self.attacker, self.vehicle) if p is not None]

    def stop(self) -> dict:
        """Stop vehicle, attacker, guard (that order); the guard's summary is ``final["guard"]``."""
        for name, p in (("vehicle", self.vehicle), ("attacker", self.attacker), ("guard", self.guard)):
            if p is not None and name not in self.final:
                self.final[name] = p.stop()
        return self.final

    def kill(self) -> None:
        for p in self.processes():
            p.kill()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop()


def start_stack(*, scenario: Optional[str] = "paper-bias", autopilot: str = "px4", speed: float = 5.0,
                mode: str = "monitor", attacker: bool = True, attack: Optional[dict] = None,
                work_dir: Union[str, Path] = ".", t0: Optional[float] = None, ramp: float = DEFAULT_RAMP,
                record: Optional[Union[str, Path]] = None, tlog: Optional[Union[str, Path]] = None,
                config: Optional[Union[str, Path]] = None, signing_key: Optional[str] = None,
                delivery: Optional[str] = None, guard_args: Sequence[str] = (),
                vehicle_kwargs: Optional[dict] = None, attacker_kwargs: Optional[dict] = None,
                guard: bool = True, realtime: Optional[int] = REALTIME) -> Stack:
    """Start guard, attacker and vehicle for ``scenario`` (see the module docstring).

    ``attack`` replaces the scenario's attack (a dict as in a scenario's [attack] table,
    times in the paper's frame, i.e. before the ``t0`` shift); ``attacker=False`` wires
    the guard straight to the vehicle; ``guard=False`` leaves the guard out (the GCS
    then talks to the attacker: ``stack.gcs_url`` is the attacker's upstream).

    ``realtime``: the guard, the attacker, the vehicle and (in ``fly_scenario``) the GCS run
    at this real-time priority where the system allows it (root), None: normal priority.
    The vehicle, the link and the ground station are the world the guard sits in: on a
    busy machine at ``speed`` 5 a process of them descheduled for 2 ms wall is 10 ms of
    vehicle time, which no real vehicle or radio does (``mavguard.sched``).
    """
    work = Path(work_dir)
    work.mkdir(parents=True, exist_ok=True)
    st = Stack()
    st.speed, st.mode, st.autopilot = float(speed), mode, autopilot
    st.realtime = realtime
    st.t0 = default_t0(speed) if t0 is None else float(t0)
    if scenario is not None:
        st.scenario = load_scenario(scenario)
        st.scenario_file = shifted_scenario(scenario, st.t0, work)
        st.lead_in = LeadIn(st.scenario.trajectory, st.t0, ramp)
        if config is None:
            config = guard_config_for(scenario, work)
    try:
        vkw = dict(vehicle_kwargs or {})
        akw = dict(attacker_kwargs or {})
        if guard:
            st.record = Path(record) if record else None
            st.tlog = Path(tlog) if tlog else None
            st.guard = start_guard("udpin:127.0.0.1:0", mode=mode, config=config, record=record, tlog=tlog,
                                   signing_key=signing_key, delivery=delivery, extra_args=guard_args,
                                   realtime=realtime)
            upstream = f"udpout:127.0.0.1:{st.guard.vehicle_port}"
        else:
            upstream = "udpin:127.0.0.1:0"
        downstream_url = None
        if attacker:
            if attack is not None:
                a = dict(attack)
                if a.get("kind", "none") != "none":
                    a["onset"] = float(a.get("onset", 5.0)) + st.t0
                    if "until" in a:
                        a["until"] = float(a["until"]) + st.t0
                akw.setdefault("attack", a)
            elif st.scenario_file is not None:
                akw.setdefault("scenario", str(st.scenario_file))
            st.attack_log = Path(akw.setdefault("log", work / "attack.jsonl"))
            akw.setdefault("speed_hint", speed)
            st.attacker = start_attacker("udpin:127.0.0.1:0", upstream=upstream, realtime=realtime, **akw)
            downstream_url = f"udpout:127.0.0.1:{int(st.attacker.ready['downstream'].rsplit(':', 1)[1])}"
        elif guard:
            downstream_url = f"udpout:127.0.0.1:{st.guard.vehicle_port}"
        if st.scenario_file is not None:
            vkw.setdefault("scenario", str(st.scenario_file))
        if st.lead_in is not None:
            vkw.setdefault("airborne", True)
            vkw.setdefault("initial_position", st.lead_in.start_position)
        if signing_key is not None:
            vkw.setdefault("signing_key", signing_key)
        if "scenario" not in vkw:
            vkw.setdefault("plant", "paper")  # the paper's vehicle (a scenario names its own plant)
        if downstream_url is None:
            st.vehicle = start_vehicle(autopilot, speed=speed, realtime=realtime, **vkw)
        else:
            st.vehicle = start_vehicle(autopilot, speed=speed, link=downstream_url, realtime=realtime, **vkw)
    except BaseException:
        st.stop()
        raise
    if not guard:
        st.guard = None
    return st


def flag_sequence(flags: list) -> list:
    """The distinct successive flag values of a transition list (compensated sub-states merged)."""
    out = []
    for f in flags:
        if not out or out[-1] != f["flag"]:
            out.append(f["flag"])
    return out


def replay_against_live(mcap: Union[str, Path], recording: Union[str, Path, None] = None) -> dict:
    """Replay a guard's recording (``recording``: its MCAP or tlog; default the MCAP) with
    the configuration the MCAP's metadata names, and line it up with what the live guard
    recorded in the MCAP: {"live": [(t, flag, compensated)], "replay": [...], "live_F_hat",
    "replay_F_hat" (arrays), "mode"}.  A test asserts the transitions and F_hat."""
    import numpy as np

    from mavguard.config import GuardConfig
    from mavguard.estimation.gains import load_gains
    from mavguard.paths import shipped
    from mavguard.recording import iter_mcap_records
    from mavguard.replay.run import replay
    from mavguard.replay.source import mcap_metadata

    flags, fh = [], []
    for topic, _, doc in iter_mcap_records(mcap, topics=["/guard/flag", "/guard/estimate"]):
        if topic == "/guard/flag":
            flags.append((doc["t_vehicle"], doc["flag"], doc["compensated"]))
        else:
            fh.append((doc["t_vehicle"], doc["F_hat"]))
    meta = mcap_metadata(str(mcap))["mavguard"]
    cfg = GuardConfig.from_dict(json.loads(meta["config_toml"]))
    gains = load_gains(shipped("gains/default.json"))
    configs = {"monitor": cfg.engine_config(gains, compensation="none"),
               "compensate": cfg.engine_config(gains, compensation=cfg.compensation.mode)}
    rep = replay(str(recording or mcap), lambda m: configs[m])
    tr = next(iter(rep.vehicles.values())).track if rep.vehicles else None
    got = [] if tr is None else list(zip(tr.t.tolist(), tr.flag.tolist(), tr.compensated.tolist()))
    return {"live": flags, "replay": got, "mode": rep.mode,
            "live_F_hat": np.array([f for _, f in fh]).reshape(-1, 3),
            "replay_F_hat": np.zeros((0, 3)) if tr is None else np.asarray(tr.F_hat)}


def transitions(seq: list) -> list:
    """(t, flag, compensated) where (flag, compensated) changes."""
    out, last = [], None
    for t, f, c in seq:
        if (f, c) != last:
            out.append((t, f, c))
            last = (f, c)
    return out


def fly_scenario(stack: Stack, *, stop_after: bool = True, stop=None, gcs_kwargs: Optional[dict] = None) -> dict:
    """Fly ``stack``'s scenario with the scripted GCS; stop the stack; return the results.

    Result keys: ``flags`` (the guard's transitions, vehicle time ``t`` and paper time
    ``tau``), ``sequence`` (distinct flags), ``detection`` (onset, first attack flag,
    delay, false flags before the first scheduled event), ``metrics`` (Upsilon_p,
    Gamma_p from onset on the telemetry, per phase), ``statustext`` (what the GCS got),
    ``guard`` (its summary line), ``gcs`` (the flight log summary), ``log`` (FlightLog).
    """
    if stack.lead_in is None:
        raise ValueError("the stack has no scenario to fly")
    gkw = {"speed_hint": stack.speed, **(gcs_kwargs or {})}
    rt = getattr(stack, "realtime", None) is not None and sched.realtime(stack.realtime) is None
    try:
        with ScriptedGcs(stack.gcs_url, **gkw) as gcs:
            log = gcs.fly(stack.lead_in.at, stack.t_end, stop=stop)
    finally:
        if rt:
            sched.normal()
    final = stack.stop() if stop_after else {}
    return flight_result(stack, log, final.get("guard"))


def flight_result(stack: Stack, log, guard_summary: Optional[dict]) -> dict:
    lead = stack.lead_in
    flags = []
    if guard_summary:
        flags = [dict(f, tau=round(f["t"] - stack.t0, 4)) for f in guard_summary.get("flags", [])]
    onset = stack.onset
    first_event = min(stack.marks, default=math.inf)
    first_attack = next((f["t"] for f in flags if f["flag"] in (1, 3) and onset is not None
                         and f["t"] >= onset), None)
    false_flags = [f for f in flags if f["flag"] != 0 and f["t"] < first_event]
    start = onset if onset is not None else stack.t0
    metrics = tracking_metrics(log.samples, lambda t: lead.at(t)[0], start, stack.t_end,
                               [m for m in stack.marks if m > start])
    return {
        "scenario": None if stack.scenario is None else stack.scenario.name,
        "mode": stack.mode, "speed": stack.speed, "t0": stack.t0, "autopilot": stack.autopilot,
        "onset": onset, "marks": stack.marks,
        "flags": flags, "sequence": flag_sequence(flags),
        "detection": {"onset": onset, "first_attack_flag": first_attack,
                      "delay": None if first_attack is None or onset is None else first_attack - onset,
                      "false_flags_before_first_event": len(false_flags)},
        "metrics": metrics,
        "statustext": [list(s) for s in log.statustext],
        "gcs": log.as_dict(), "guard": guard_summary, "log": log,
    }


# --------------------------------------------------------------------------------------
# MAVProxy as a forwarder
# --------------------------------------------------------------------------------------

MAVPROXY_RECIPE = ("pip install --no-deps 'mavproxy==1.8.75' && pip install pyserial "
                   "(headless MAVProxy; its declared dependencies are GUI packages it does not need)")


def mavproxy_argv(master: str, *, out: Union[str, Sequence[str]] = (),
                  tlog: Optional[Union[str, Path]] = None, extra_args: Sequence[str] = ()) -> list[str]:
    """MAVProxy headless, no modules: it forwards ``master`` <-> each ``out`` and, with
    ``tlog``, writes what it forwards there (and the master's raw bytes to ``tlog``.raw);
    without ``tlog`` it saves nothing (``--no-state``)."""
    outs = [out] if isinstance(out, str) else list(out)
    argv = [sys.executable, "-m", "MAVProxy.mavproxy", f"--master={master}",
            *(f"--out={o}" for o in outs), "--daemon", "--non-interactive", "--default-modules="]
    argv += [f"--logfile={Path(tlog).resolve()}"] if tlog is not None else ["--no-state"]
    return argv + list(extra_args)


class MavproxyProcess(ChildProcess):
    """MAVProxy started by ``start_mavproxy``: ``.pid``, ``.alive()``, ``.output()``, ``.stop()``.

    It runs in its own session with ``work_dir`` as its working directory and HOME, so
    the state it keeps under HOME (``.mavproxy/``) lands there and no start-up script
    of the user's (``~/.mavinit.scr``) changes what it does.
    """

    def __init__(self, argv: Sequence[str], work_dir: Union[str, Path], tlog: Optional[Path] = None,
                 realtime: Optional[int] = REALTIME):
        self.argv = list(argv)
        self.tlog = tlog
        self.returncode: Optional[int] = None
        self._out = tempfile.TemporaryFile(mode="w+b")
        env = dict(os.environ, HOME=str(Path(work_dir).resolve()), PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen(self.argv, cwd=work_dir, env=env, stdin=subprocess.DEVNULL,
                                     stdout=self._out, stderr=subprocess.STDOUT, start_new_session=True)
        if realtime:
            # as the mock world's processes: a CPU-bound job beside the test must not stall
            # the forwarder in the middle of the flight (a loaded suite saw the GCS's setpoints
            # stop for over a second, and the replayed guard paused for it)
            set_realtime(self.proc.pid, realtime)

    def output(self) -> str:
        """What it printed (stdout and stderr) so far."""
        return output_of(self._out)

    def stop(self, timeout: float = 10.0) -> Optional[int]:
        """SIGTERM to its process group (it then flushes and closes its logs), SIGKILL after
        ``timeout``; returns its exit status (MAVProxy 1.8.75 exits 1 after a clean stop)."""
        self._terminate(timeout)
        self.returncode = self.proc.returncode
        return self.returncode


def start_mavproxy(master: str, *, out: Union[str, Sequence[str]], work_dir: Union[str, Path],
                   tlog: Optional[Union[str, Path]] = None, extra_args: Sequence[str] = (),
                   realtime: Optional[int] = REALTIME) -> MavproxyProcess:
    """Start MAVProxy as a forwarder between ``master`` (e.g. ``stack.gcs_url``) and ``out``
    (e.g. ``udpout:127.0.0.1:PORT`` of a GCS listening there); returns at once (a GCS knows
    it is up when the vehicle's frames reach it).  Raises ``ModuleNotFoundError`` naming
    ``MAVPROXY_RECIPE`` if MAVProxy is not installed."""
    if importlib.util.find_spec("MAVProxy") is None:
        raise ModuleNotFoundError(f"MAVProxy is not installed; {MAVPROXY_RECIPE}", name="MAVProxy")
    work = Path(work_dir)
    work.mkdir(parents=True, exist_ok=True)
    return MavproxyProcess(mavproxy_argv(master, out=out, tlog=tlog, extra_args=extra_args), work,
                           None if tlog is None else Path(tlog), realtime)


# --------------------------------------------------------------------------------------
# pytest fixtures
# --------------------------------------------------------------------------------------

try:
    import pytest
except ImportError:  # the helpers work without pytest
    pytest = None

if pytest is not None:

    @pytest.fixture
    def mavguard_stack():
        """Factory: ``mavguard_stack(**start_stack kwargs) -> Stack``; stopped at teardown."""
        yield from stopping_factory(start_stack)

    @pytest.fixture
    def mavguard_proxy():
        """Factory: ``mavguard_proxy(vehicle_url, **start_guard kwargs) -> GuardProcess``."""
        yield from stopping_factory(start_guard)
