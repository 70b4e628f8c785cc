"""Start the mock vehicle and the attacker as processes, for tests (yours and ours).

Process helpers (no pytest needed)::

    from sitl_mock.testing import start_vehicle, start_attacker, MavClient

    with start_vehicle("px4", speed=5) as veh:          # VehicleProcess
        with start_attacker(veh.client_url, attack={"kind": "bias", "onset": 2.0}) as atk:
            client = MavClient(atk.client_url)           # pymavlink over UDP
            ...
    # leaving the block stops the process (SIGTERM, then SIGKILL) by its pid

Each process binds free loopback ports (``udpin:127.0.0.1:0``) and prints one JSON
ready line; ``start_*`` waits for it, so no test races or guesses a port.  The
handles know their URLs: ``veh.client_url`` is ``udpout:127.0.0.1:PORT`` (pymavlink,
MAVProxy, the attacker's --downstream), ``veh.mavsdk_url`` is
``udpout://127.0.0.1:PORT`` (MAVSDK).  ``stop()`` returns the process's final
``stopped`` line (its counters) as a dict.

Pytest fixtures: the installed package's pytest plugin (``mavguard.pytest_plugin``)
provides them, so a test only names them (importing them from here works too)::

    def test_x(sitl_vehicle, sitl_attacker):
        veh = sitl_vehicle("ardupilot", speed=5, airborne=True)
        atk = sitl_attacker(veh.client_url, attack={"kind": "step", "magnitude": [1, 0, 0]})

``sitl_vehicle`` / ``sitl_attacker`` are factories taking the same arguments as
``start_vehicle`` / ``start_attacker``; every process they started is stopped at the
end of the test, pass or fail.
"""

from __future__ import annotations

import json
import math
import os
import queue
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any, Callable, Iterable, Optional, Sequence, Union

os.environ.setdefault("MAVLINK20", "1")

_PKG_PARENT = str(Path(__file__).resolve().parent.parent)
DEFAULT_DURATION = 900.0  # every process is bounded even if a test forgets to stop it


class SitlProcessError(RuntimeError):
    """A mock process did not start, or died; carries its stderr."""


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = _PKG_PARENT + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env["PYTHONUNBUFFERED"] = "1"
    env.setdefault("MAVLINK20", "1")
    return env


def output_of(f) -> str:
    """What a process wrote so far to the temporary file ``f``."""
    try:
        f.flush()
        f.seek(0)
        return f.read().decode(errors="replace")
    except ValueError:  # closed
        return ""


class ChildProcess:
    """A process these helpers started in its own session (``self.proc``): its pid, and a
    stop by its process group (SIGTERM, SIGKILL after a timeout)."""

    proc: subprocess.Popen

    @property
    def pid(self) -> int:
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc.poll() is None

    def _signal(self, sig: int) -> None:
        try:
            os.killpg(self.proc.pid, sig)
        except ProcessLookupError:
            pass

    def _terminate(self, timeout: float) -> None:
        if self.proc.poll() is None:
            self._signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.kill()

    def kill(self) -> None:
        if self.proc.poll() is None:
            self._signal(signal.SIGKILL)
            self.proc.wait(timeout=10)

    def stop(self, timeout: float = 10.0):
        self._terminate(timeout)

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


#: the real-time priority (SCHED_RR) of the processes these helpers start, where the system
#: allows it (root): the vehicle and the attacker are the world under test, and at --speed 5
#: a 20 ms scheduling delay on a busy machine is 100 ms of vehicle time, which no vehicle or
#: relay does.  None: normal priority.  (mavguard has the same for its guard, in
#: ``mavguard.sched``; sitl_mock keeps its own few lines: it never imports mavguard.)
REALTIME = 10


def set_realtime(pid: int, priority: int) -> bool:
    """SCHED_RR at ``priority`` for process ``pid``; False where the system refuses it."""
    try:
        os.sched_setscheduler(pid, os.SCHED_RR, os.sched_param(priority))
        return True
    except (AttributeError, OSError):
        return False


class SitlProcess(ChildProcess):
    """A running ``sitl-mock`` program: its pid, ready line, and a clean stop.

    ``listen`` names the ready-line field with the URL clients send to; ``port``,
    ``client_url`` and ``mavsdk_url`` follow from it."""

    program = "?"
    listen = "?"

    def __init__(self, argv: Sequence[str], ready_timeout: float = 20.0, realtime: Optional[int] = REALTIME):
        self.argv = list(argv)
        self._stderr = tempfile.TemporaryFile(mode="w+b")
        self.proc = subprocess.Popen(self.argv, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                     stderr=self._stderr, env=_env(), start_new_session=True)
        self.realtime = realtime is not None and set_realtime(self.proc.pid, realtime)
        self._lines: "queue.Queue[Optional[str]]" = queue.Queue()
        self._reader = threading.Thread(target=self._read_stdout, daemon=True)
        self._reader.start()
        self.final: Optional[dict] = None
        self.ready = self._wait_ready(ready_timeout)

    def _read_stdout(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self._lines.put(line.decode(errors="replace"))
        self._lines.put(None)

    def _wait_ready(self, timeout: float) -> dict:
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                self.kill()
                raise SitlProcessError(f"{self.program} gave no ready line in {timeout:.0f} s: "
                                       f"{self.stderr_text()[-2000:]}")
            try:
                line = self._lines.get(timeout=min(left, 0.5))
            except queue.Empty:
                continue
            if line is None:
                self.proc.wait(timeout=5)
                raise SitlProcessError(f"{self.program} exited with status {self.proc.returncode} before "
                                       f"it was ready: {self.stderr_text()[-2000:].strip()}")
            try:
                event = json.loads(line)
            except ValueError:
                continue
            if event.get("event") == "ready":
                return event

    @property
    def port(self) -> int:
        return _port(self.ready[self.listen])

    @property
    def client_url(self) -> str:
        """Where a client sends to reach this process (pymavlink/MAVProxy form)."""
        return f"udpout:127.0.0.1:{self.port}"

    @property
    def mavsdk_url(self) -> str:
        return f"udpout://127.0.0.1:{self.port}"

    def stderr_text(self) -> str:
        return output_of(self._stderr)

    def stop(self, timeout: float = 10.0) -> Optional[dict]:
        """SIGTERM (SIGKILL after ``timeout``); returns the final 'stopped' event or None."""
        self._terminate(timeout)
        self._reader.join(timeout=5)
        while self.final is None:
            try:
                line = self._lines.get_nowait()
            except queue.Empty:
                break
            if line is None:
                break
            try:
                event = json.loads(line)
            except ValueError:
                continue
            if event.get("event") == "stopped":
                self.final = event
        return self.final


def _port(url: str) -> int:
    return int(url.rsplit(":", 1)[1])


class VehicleProcess(SitlProcess):
    """``client_url``: where a client sends to reach this vehicle."""

    program = "sitl-mock vehicle"
    listen = "link"

    @property
    def link(self) -> str:
        return self.ready["link"]


class AttackerProcess(SitlProcess):
    """``client_url``: where the ground side (mavguard, a client) sends to go through it."""

    program = "sitl-mock attacker"
    listen = "upstream"

    @property
    def upstream(self) -> str:
        return self.ready["upstream"]


def _csv(v: Iterable[float]) -> str:
    return ",".join(repr(float(c)) for c in v)


def vehicle_argv(autopilot: str = "px4", *, speed: float = 1.0, link: str = "udpin:127.0.0.1:0",
                 airborne: bool = False, initial_position: Optional[Sequence[float]] = None,
                 scenario: Optional[str] = None, seed: Optional[int] = 0, duration: float = DEFAULT_DURATION,
                 signing_key: Optional[str] = None, setpoint_log: Optional[Union[str, Path]] = None,
                 params: Optional[dict] = None, mode: Optional[str] = None, plant: Optional[str] = None,
                 extra_args: Sequence[str] = ()) -> list[str]:
    argv = [sys.executable, "-m", "sitl_mock", "vehicle", "--link", link, "--autopilot", autopilot,
            "--speed", repr(float(speed)), "--duration", repr(float(duration))]
    if plant is not None:
        argv += ["--plant", plant]
    if seed is not None:
        argv += ["--seed", str(int(seed))]
    if airborne:
        argv.append("--airborne")
    if initial_position is not None:
        argv += [f"--initial-position={_csv(initial_position)}"]  # one word: a value may start with "-"
    if scenario is not None:
        argv += ["--scenario", str(scenario)]
    if signing_key is not None:
        argv += ["--signing-key", signing_key]
    if setpoint_log is not None:
        argv += ["--setpoint-log", str(setpoint_log)]
    if mode is not None:
        argv += ["--mode", mode]
    for k, v in (params or {}).items():
        argv += ["--param", f"{k}={v}"]
    return argv + list(extra_args)


def start_vehicle(autopilot: str = "px4", *, ready_timeout: float = 20.0, realtime: Optional[int] = REALTIME,
                  **kwargs) -> VehicleProcess:
    """Start ``sitl-mock vehicle`` on a free loopback port; returns once it is ready.

    Keyword arguments: speed, link, airborne, initial_position (NED), scenario, seed,
    duration (vehicle seconds), signing_key (hex), setpoint_log (path), params
    ({NAME: value}), mode, plant ("paper", "px4", "arducopter", ...; default: the
    scenario's, else the face's stock vehicle), extra_args (more CLI flags).
    """
    return VehicleProcess(vehicle_argv(autopilot, **kwargs), ready_timeout, realtime)


def attacker_argv(downstream: str, *, upstream: str = "udpin:127.0.0.1:0",
                  attack: Optional[dict] = None, scenario: Optional[str] = None,
                  log: Optional[Union[str, Path]] = None, duration: float = DEFAULT_DURATION,
                  signing_key: Optional[str] = None, speed_hint: Optional[float] = None,
                  extra_args: Sequence[str] = ()) -> list[str]:
    argv = [sys.executable, "-m", "sitl_mock", "attacker", "--upstream", upstream,
            "--downstream", downstream, "--duration", repr(float(duration))]
    if scenario is not None:
        argv += ["--scenario", str(scenario)]
    if attack:
        a = dict(attack)
        if "kind" in a:
            argv += ["--attack", a.pop("kind")]
        for key in ("onset", "until"):
            if key in a:
                argv += [f"--{key}", repr(float(a.pop(key)))]
        for key in ("varpi", "delta_inf", "magnitude", "rate", "limit", "phi0"):
            if key in a:
                argv += ["--" + key.replace("_", "-"), _csv(a.pop(key))]
        for key in ("W", "V"):
            if key in a:
                argv += ["--" + key, ";".join(_csv(r) for r in a.pop(key))]
        if a:
            raise ValueError(f"unknown attack parameters: {', '.join(a)}")
    if log is not None:
        argv += ["--log", str(log)]
    if signing_key is not None:
        argv += ["--signing-key", signing_key]
    if speed_hint is not None:
        argv += ["--speed-hint", repr(float(speed_hint))]
    return argv + list(extra_args)


def start_attacker(downstream: str, *, ready_timeout: float = 20.0, realtime: Optional[int] = REALTIME,
                   **kwargs) -> AttackerProcess:
    """Start ``sitl-mock attacker`` relaying to ``downstream`` (e.g. ``veh.client_url``).

    Keyword arguments: upstream, attack (a dict as in a scenario's [attack] table, NED),
    scenario, log (JSONL path), duration (wall seconds), signing_key, speed_hint,
    extra_args.
    """
    return AttackerProcess(attacker_argv(downstream, **kwargs), ready_timeout, realtime)


# --------------------------------------------------------------------------------------
# A small pymavlink client
# --------------------------------------------------------------------------------------

class MavClient:
    """A ground-station end over UDP built on pymavlink's mavutil (MAVLink 2).

    ``url`` is a pymavlink URL, normally ``veh.client_url``.  It sends a HEARTBEAT at
    once so that a ``udpin`` vehicle learns its address.  All waits are bounded.
    """

    def __init__(self, url: str, source_system: int = 255, source_component: int = 190,
                 target_system: int = 1, target_component: int = 1, signing_key: Optional[bytes] = None):
        from pymavlink import mavutil

        self.mavutil = mavutil
        self.conn = mavutil.mavlink_connection(url, source_system=source_system,
                                               source_component=source_component, dialect="ardupilotmega")
        self.mav = self.conn.mav
        self.target_system = target_system
        self.target_component = target_component
        if signing_key is not None:
            self.conn.setup_signing(signing_key, sign_outgoing=True)
        self.heartbeat()

    def heartbeat(self) -> None:
        m = self.mavutil.mavlink
        self.mav.heartbeat_send(m.MAV_TYPE_GCS, m.MAV_AUTOPILOT_INVALID, 0, 0, 0)

    def recv(self, types: Union[str, Sequence[str], None] = None, timeout: float = 5.0,
             condition: Optional[Callable[[Any], bool]] = None):
        """The next message of ``types`` (satisfying ``condition``) or None at timeout."""
        deadline = time.monotonic() + timeout
        if isinstance(types, str):
            types = [types]
        next_hb = time.monotonic() + 1.0
        while True:
            now = time.monotonic()
            if now >= deadline:
                return None
            if now >= next_hb:
                self.heartbeat()
                next_hb = now + 1.0
            m = self.conn.recv_match(type=types, blocking=True, timeout=min(0.1, deadline - now))
            if m is None or m.get_type() == "BAD_DATA":
                continue
            if condition is None or condition(m):
                return m

    def collect(self, types: Union[str, Sequence[str]], seconds: float) -> list:
        """Every message of ``types`` received for ``seconds`` of wall time."""
        out = []
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            m = self.recv(types, timeout=max(0.0, end - time.monotonic()))
            if m is not None:
                out.append(m)
        return out

    def command(self, command: int, *params: float, timeout: float = 3.0, retries: int = 3) -> Optional[int]:
        """COMMAND_LONG with NaN for unused params; returns the ACK result or None."""
        p = list(params) + [math.nan] * (7 - len(params))
        for attempt in range(retries):
            self.mav.command_long_send(self.target_system, self.target_component, command, attempt, *p)
            ack = self.recv("COMMAND_ACK", timeout=timeout / retries, condition=lambda a: a.command == command)
            if ack is not None:
                return ack.result
        return None

    def set_message_interval(self, msgid: int, hz: float) -> Optional[int]:
        return self.command(self.mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msgid,
                            1e6 / hz if hz > 0 else -1)

    def setpoint(self, position=None, velocity=None, acceleration=None, yaw: Optional[float] = None,
                 frame: Optional[int] = None, time_boot_ms: int = 0, type_mask: Optional[int] = None) -> None:
        """SET_POSITION_TARGET_LOCAL_NED with the type_mask for the fields given."""
        # imported here, as mavutil is: importing sitl_mock.testing loads no pymavlink
        from .mavconst import ACC_BITS, POS_BITS, VEL_BITS, YAW_BIT, YAW_RATE_BIT

        m = self.mavutil.mavlink
        mask = 0
        if position is None:
            mask |= POS_BITS
        if velocity is None:
            mask |= VEL_BITS
        if acceleration is None:
            mask |= ACC_BITS
        if yaw is None:
            mask |= YAW_BIT
        mask |= YAW_RATE_BIT
        p = position or (0.0, 0.0, 0.0)
        v = velocity or (0.0, 0.0, 0.0)
        a = acceleration or (0.0, 0.0, 0.0)
        self.mav.set_position_target_local_ned_send(
            time_boot_ms, self.target_system, self.target_component,
            m.MAV_FRAME_LOCAL_NED if frame is None else frame, mask if type_mask is None else type_mask,
            *p, *v, *a, 0.0 if yaw is None else yaw, 0.0)

    def close(self) -> None:
        self.conn.close()


def wait_until(predicate: Callable[[], Any], timeout: float, interval: float = 0.05, what: str = "condition"):
    """Poll ``predicate`` until it returns a true value; AssertionError at ``timeout``."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() >= deadline:
            raise AssertionError(f"timed out after {timeout:.1f} s waiting for {what}")
        time.sleep(interval)


# --------------------------------------------------------------------------------------
# pytest fixtures
# --------------------------------------------------------------------------------------

try:
    import pytest
except ImportError:  # the process helpers work without pytest
    pytest = None

def stopping_factory(start: Callable):
    """The body of a factory fixture: yields ``start`` wrapped so that every process it
    starts is stopped (last first) when the test ends, pass or fail."""
    started: list = []

    def factory(*args, **kwargs):
        proc = start(*args, **kwargs)
        started.append(proc)
        return proc

    try:
        yield factory
    finally:
        for proc in reversed(started):
            proc.stop()


if pytest is not None:

    @pytest.fixture
    def sitl_vehicle():
        """Factory: ``sitl_vehicle(autopilot, **start_vehicle kwargs) -> VehicleProcess``."""
        yield from stopping_factory(start_vehicle)

    @pytest.fixture
    def sitl_attacker():
        """Factory: ``sitl_attacker(downstream, **start_attacker kwargs) -> AttackerProcess``."""
        yield from stopping_factory(start_attacker)
