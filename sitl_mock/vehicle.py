"""The mock vehicle: its MAVLink behaviour on top of the plant (``dynamics``).

Two layers, as in h11:

* ``Vehicle`` is sans-I/O.  ``receive(datagram)`` feeds it the bytes of one UDP
  datagram, ``step()`` advances the plant by one 2 ms step of the vehicle clock and
  emits whatever telemetry falls due, ``take_outbox()`` hands back the datagrams to
  send.  Tests drive it with byte strings.
* ``serve.serve()`` is the I/O loop: one ``links.Link``, wall time mapped onto the
  vehicle clock by ``speed``.

This module holds the vehicle's state, the clock, the stream schedule, the flight
logic (modes, arming, takeoff/land/RTL, ground contact) and the control setpoint.
Around it: ``codec`` (the wire), ``faces`` (what differs between PX4 and ArduPilot:
the HEARTBEAT identity and mode numbering, parameter names and encoding, the stream
configuration), ``params`` (the parameter table), ``commands`` (the answers to
setpoints, commands and parameter requests, with each face's rules) and ``telemetry``
(the messages sent).  ``docs/sitl_mock.md`` lists the behaviour each face models and
where it departs from the real autopilot.

Vehicle clock: starts at 0 at boot and advances in integer steps of ``STEP_US``; every
timestamp sent (time_boot_ms, time_usec) is on it, and streams are sampled exactly on
it, at multiples of their interval.  Telemetry noise (``dynamics.Noise``) is applied to
the reported states only; the controller always uses the true state.  The noise of
the sample at vehicle time t depends only on (seed, t), so it does not change with
which streams a client asked for or when.

This module never imports mavguard: it is the other side of the wire.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, field
from typing import Callable, Optional

from pymavlink.dialects.v20 import ardupilotmega as M

from .attacks import DisturbanceSchedule
from .codec import Decoder, Encoder
from .commands import Commands
from .controller import available_controllers
from .dynamics import GRAVITY, HOLD, VEHICLES, Noise, Params, Setpoint, State, Vec3, make_plant
from .faces import FACES, ArduPilotFace, Face, Px4Face
from .params import ParamTable
from .ramp import Ramp
from .telemetry import Telemetry

STEP_US = 2000  # plant step: 500 Hz on the vehicle clock
SLOW_TICK_STEPS = 5  # mode logic, timeouts and moving targets at 100 Hz


@dataclass
class VehicleConfig:
    autopilot: str = "px4"
    sysid: int = 1
    compid: int = 1
    plant: Optional[str] = None  # see VEHICLES; None: the face's stock vehicle (default_plant)
    params: Params = field(default_factory=Params)
    disturbances: DisturbanceSchedule = field(default_factory=DisturbanceSchedule)
    sigma_p: float = 0.0
    sigma_v: float = 0.0
    sigma_att: float = 0.0
    seed: int = 0
    airborne: bool = False
    initial_position: Optional[Vec3] = None  # NED; default (0,0,0) on the ground, (0,0,-5) airborne
    initial_yaw: float = 0.0
    ground_z: Optional[float] = 0.0  # NED z of the ground plane; None: no ground (the paper's plant)
    speed: float = 1.0  # only used to keep HEARTBEAT >= 1 Hz of wall time when slowed down
    signing_key: Optional[bytes] = None
    param_overrides: dict = field(default_factory=dict)
    home_lat: float = 47.397742  # PX4 SITL's default home (Zurich)
    home_lon: float = 8.545594
    home_alt: float = 488.0  # AMSL [m]
    setpoint_log: Optional[Callable[[dict], None]] = None
    initial_mode: Optional[str] = None  # a face mode name; default per face and start

    def __post_init__(self):
        if self.autopilot not in FACES:
            raise ValueError(f"autopilot must be one of {', '.join(FACES)}, got {self.autopilot!r}")
        for name in ("sysid", "compid"):
            v = getattr(self, name)
            if not 1 <= int(v) <= 255:
                raise ValueError(f"{name} must be 1..255, got {v}")
        if not self.speed > 0:
            raise ValueError("speed must be positive")
        if self.plant is None:
            self.plant = default_plant(self.autopilot)
        if self.plant not in VEHICLES:
            raise ValueError(f"plant must be one of {', '.join(VEHICLES)}, got {self.plant!r}")


# The stock vehicle of each face: its autopilot's own controller (sitl_mock.px4,
# sitl_mock.arducopter) on that controller's airframe.
STOCK_PLANTS = {"px4": "px4", "ardupilot": "arducopter"}


def default_plant(autopilot: str) -> str:
    """The plant a face flies by default: its stock controller, else the paper's."""
    stock = STOCK_PLANTS.get(autopilot)
    return stock if stock in available_controllers() else "paper"


class _Stream:
    __slots__ = ("interval_us", "next_us")

    def __init__(self, interval_us: int, now_us: int):
        self.interval_us = interval_us
        self.next_us = _align(now_us + 1, interval_us)  # the first sample after now


def _align(now_us: int, interval_us: int) -> int:
    """The next multiple of the interval at or after now (streams sample on the clock)."""
    if interval_us <= 0:
        return 1 << 62
    return -(-now_us // interval_us) * interval_us


# --------------------------------------------------------------------------------------
# The vehicle
# --------------------------------------------------------------------------------------

class Vehicle(Commands, Telemetry):
    """A sans-I/O MAVLink vehicle: bytes in, ``step()``, bytes out.

    Its message handlers (``commands.Commands``) and message builders
    (``telemetry.Telemetry``) are mixins in modules of their own.
    """

    def __init__(self, config: VehicleConfig):
        self.config = config
        self.face: Face = FACES[config.autopilot](self)
        self.sysid, self.compid = int(config.sysid), int(config.compid)
        self.decoder = Decoder(config.signing_key)
        self.encoder = Encoder(self.sysid, self.compid, config.signing_key)
        self.t_us = 0
        self.steps = 0
        self.outbox: list[bytes] = []
        self.counters = {"commands": 0, "commands_unsupported": 0,
                         "setpoints": 0, "setpoints_rejected": 0, "setpoints_ignored": 0,
                         "params_unknown": 0, "messages_ignored": 0, "not_for_us": 0,
                         "tx_messages": 0, "clock_slips": 0, "diverged": 0}
        prm = config.params
        self.model_params = prm
        ground = config.ground_z
        airborne = config.airborne or ground is None  # without a ground the vehicle can only hover
        if config.initial_position is not None:
            p0 = tuple(float(c) for c in config.initial_position)
        elif airborne:
            p0 = (0.0, 0.0, (ground if ground is not None else 0.0) - 5.0)
        else:
            p0 = (0.0, 0.0, ground if ground is not None else 0.0)
        if ground is not None and p0[2] > ground + 1e-9:
            raise ValueError(f"initial position z={p0[2]} is below the ground (z={ground}); NED z is down")
        self.ground_z = ground
        self.plant = make_plant(config.plant, prm, position=p0, yaw=config.initial_yaw)
        self.model_params = self.plant.params  # the body's (a stock plant has its own airframe)
        # the flight controller whose parameters the face serves (None: the paper's gains)
        ctl = getattr(self.plant, "controller", None)
        self.controller = ctl if ctl is not None and ctl.PARAMS else None
        self.disturbances = config.disturbances
        self._dd: Vec3 = (0.0, 0.0, 0.0)
        if not airborne and abs(p0[2] - ground) > 1e-6:
            raise ValueError(f"a start on the ground needs z = {ground} (the ground); use --airborne to start in the air")
        self.on_ground = not airborne
        self.airborne_start = airborne
        self.home: Vec3 = (p0[0], p0[1], ground if ground is not None else 0.0)
        self.armed = airborne
        self.has_flown = airborne
        self.armed_at = 0.0
        self.landed_since: Optional[float] = 0.0 if self.on_ground else None
        # parameters
        self.params = ParamTable(self.face.bytewise_params)
        self.face.setup_params(self.params, prm, self.sysid, self.compid)
        for name, value in config.param_overrides.items():
            if name not in self.params:
                raise ValueError(f"unknown parameter {name!r} for the {self.face.name} face")
            self.params.set(name, value)
        # streams
        self._interval_override: dict[int, int] = {}
        self._streams: dict[int, _Stream] = {}
        self._next_due = 1 << 62
        self.update_stream_rates()
        # modes and setpoints
        self.mode = config.initial_mode or self.face.initial_mode()
        if self.mode not in self.face.MODES:
            raise ValueError(f"unknown initial mode {self.mode!r} for the {self.face.name} face; "
                             f"choose one of {', '.join(self.face.MODES)}")
        self.external: Optional[Setpoint] = None  # the last accepted offboard/guided setpoint
        self.external_kind = "none"
        self.last_external_t: Optional[float] = None  # vehicle time of the last valid setpoint
        self.hold_position: Vec3 = p0
        self.hold_yaw: Optional[float] = None
        self.ramp: Optional[Ramp] = None
        self.rtl_phase = ""
        self.takeoff_goal: Optional[Vec3] = None
        self._stopped_by_timeout = False
        # PX4: the offboard-loss fallback in force, the user's intended mode still OFFBOARD
        # (failsafe framework: the mode fallback clears when the offboard signal is back)
        self._offboard_fallback: Optional[str] = None
        self._enter_mode(self.mode, announce=False)
        if self.face.behaviour(self.mode) == "external":
            self.last_external_t = 0.0  # booted in OFFBOARD: setpoints due within COM_OF_LOSS_T
        self._sp_cache: Optional[Setpoint] = None
        self._noise_cache: tuple[int, Optional[State]] = (-1, None)
        self._boot_wall = time.time()
        self._send(self._build(M.MAVLINK_MSG_ID_HEARTBEAT))  # announce at boot, then at 1 Hz
        self.statustext("%s mock ready" % ("PX4" if self.face.name == "px4" else "ArduCopter"),
                        M.MAV_SEVERITY_INFO)

    # ----------------------------------------------------------------------------------
    # time and state
    # ----------------------------------------------------------------------------------
    @property
    def t(self) -> float:
        return self.t_us * 1e-6

    @property
    def true_state(self) -> State:
        s = self.plant.state
        if self.on_ground:
            p = s.position
            return State((p[0], p[1], self.ground_z), (0.0, 0.0, 0.0), (0.0, 0.0, s.attitude[2]),
                         (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), s.attitude_target, 0.0, (0.0, 0.0, 0.0))
        return s

    def reported_state(self) -> State:
        """The state as telemetry reports it (noise per vehicle-time sample)."""
        k, cached = self._noise_cache
        if k == self.t_us and cached is not None:
            return cached
        s = self.true_state
        c = self.config
        if c.sigma_p or c.sigma_v or c.sigma_att:
            s = Noise(c.sigma_p, c.sigma_v, c.sigma_att, seed=(c.seed * 1_000_003 + self.t_us // STEP_US)).apply(s)
        self._noise_cache = (self.t_us, s)
        return s

    @property
    def yaw(self) -> float:
        return self.plant.state.attitude[2]

    def update_gains(self) -> None:
        kp, kv = self.face.gains(self.params)
        self.model_params.kp = kp
        self.model_params.kv = kv

    def update_stream_rates(self) -> None:
        if isinstance(self.face, ArduPilotFace):
            rates = self.face.group_rates(self.params)
        else:
            rates = dict(self.face.default_streams)
        hb = int(1e6 * min(1.0, self.config.speed))
        wanted: dict[int, int] = {M.MAVLINK_MSG_ID_HEARTBEAT: hb}
        for mid, hz in rates.items():
            wanted[mid] = int(round(1e6 / hz)) if hz > 0 else 0
        wanted.update(self._interval_override)
        for mid, iv in wanted.items():
            iv = max(STEP_US, iv) if iv > 0 else 0
            st = self._streams.get(mid)
            if iv <= 0:
                self._streams.pop(mid, None)
            elif st is None or st.interval_us != iv:
                self._streams[mid] = _Stream(iv, self.t_us)
        for mid in list(self._streams):
            if mid not in wanted:
                del self._streams[mid]
        self._next_due = min((s.next_us for s in self._streams.values()), default=1 << 62)

    def stream_interval_us(self, msgid: int) -> int:
        st = self._streams.get(msgid)
        return st.interval_us if st else -1

    # ----------------------------------------------------------------------------------
    # stepping
    # ----------------------------------------------------------------------------------
    def step(self) -> None:
        """Advance the vehicle clock by one step (STEP_US) and emit due telemetry."""
        if self.steps % SLOW_TICK_STEPS == 0:
            self._slow_tick()
        t = self.t
        dd = self.disturbances.at(t) if self.disturbances.windows else (0.0, 0.0, 0.0)
        if dd != self._dd:
            self._dd = dd
            self.plant.set_disturbance(dd)
        sp = self._control_setpoint()
        if sp is not self._sp_cache:
            self.plant.set_setpoint(sp)
            self._sp_cache = sp
        dt = STEP_US * 1e-6
        if self.on_ground:
            if self.armed:
                p = self.plant.state.position
                a = self.plant.demand_at_rest(sp, (p[0], p[1], self.ground_z), dt)
                if a[2] < -0.2:
                    self._lift_off()
        if not self.on_ground:
            self.plant.step(dt)
            z = self.plant.state.position[2]
            if not math.isfinite(z) or not all(map(math.isfinite, self.plant.state.velocity)):
                self._diverged()
            elif self.ground_z is not None and z > self.ground_z:
                self._touch_down()
        self.t_us += STEP_US
        self.steps += 1
        if self.t_us >= self._next_due:
            self._emit_due()

    def _lift_off(self) -> None:
        p = self.plant.state.position
        self.plant.reset((p[0], p[1], self.ground_z), yaw=self.plant.state.attitude[2])
        self.on_ground = False
        self.landed_since = None
        self.has_flown = True
        self.statustext("Takeoff detected", M.MAV_SEVERITY_INFO)

    def _touch_down(self) -> None:
        s = self.plant.state
        self.plant.reset((s.position[0], s.position[1], self.ground_z), yaw=s.attitude[2])
        self.on_ground = True
        self.landed_since = self.t
        self._sp_cache = None
        self.statustext("Landing detected", M.MAV_SEVERITY_INFO)
        if self.mode in ("land", "rtl") and isinstance(self.face, ArduPilotFace):
            self.disarm("landed")

    def _diverged(self) -> None:
        """The plant's state is no longer finite: the vehicle is lost.  Put it back at rest
        on the ground (or hovering, without a ground) at home, disarmed, and say so."""
        self.counters["diverged"] += 1
        p = self.home if self.ground_z is not None else self.hold_position
        self.plant.reset(p if all(map(math.isfinite, p)) else (0.0, 0.0, 0.0), yaw=0.0)
        self._sp_cache = None
        self.statustext("Vehicle lost: state diverged, reset at home", M.MAV_SEVERITY_EMERGENCY)
        if self.ground_z is not None:
            self.on_ground = True
            self.landed_since = self.t
            self.armed = False
            self._enter_mode(self.face.initial_mode() if not self.airborne_start else self.mode, announce=False)
        else:
            self.hold_position = p
            self.external = None
            self._enter_mode(self.mode, announce=False)

    def _slow_tick(self) -> None:
        t = self.t
        prm = self.params
        beh = self.face.behaviour(self.mode)
        # setpoint loss
        fb = self._offboard_fallback
        if fb is not None:
            # PX4 (commander/failsafe/framework.cpp FailsafeBase::checkFailsafe, removeAction):
            # the mode fallback is added with ClearCondition::WhenConditionClears, so the first
            # setpoint that clears offboard_control_signal_lost (offboardCheck.cpp) removes it and
            # the vehicle flies the intended mode, OFFBOARD, again without a mode command
            if not self.armed or self.mode != fb:
                self._offboard_fallback = None
            elif self.last_external_t is not None and t - self.last_external_t <= prm.get("COM_OF_LOSS_T"):
                self._offboard_fallback = None
                self._enter_mode("offboard")
                beh = self.face.behaviour(self.mode)
        if beh == "external":
            if isinstance(self.face, Px4Face):
                loss = prm.get("COM_OF_LOSS_T")
                if self.last_external_t is None or t - self.last_external_t > loss:
                    self._offboard_lost()
            else:
                timeout = prm.get("GUID_TIMEOUT")
                if (self.external is not None and self.external_kind in ("vel", "acc", "posvel")
                        and self.last_external_t is not None and t - self.last_external_t > timeout):
                    self._guided_stop("GUID_TIMEOUT", announce=True)
        # takeoff / land / rtl progress
        if beh == "takeoff" and self.ramp is not None and not self.on_ground:
            p = self.plant.state.position
            if self.ramp.done(t) and abs(p[2] - self.ramp.goal[2]) < 0.1:
                self.hold_position = self.ramp.goal
                self.ramp = None
                self.statustext("Takeoff complete", M.MAV_SEVERITY_INFO)
                self._enter_mode("hold")
        if beh == "rtl" and self.rtl_phase == "return" and self.ramp is not None and self.ramp.done(t):
            p = self.plant.state.position
            if math.dist(p, self.ramp.goal) < 0.3:
                self._start_descent()
        if isinstance(self.face, ArduPilotFace) and beh == "external" and self.ramp is not None:
            # GUIDED takeoff in progress
            p = self.plant.state.position
            if self.ramp.done(t) and abs(p[2] - self.ramp.goal[2]) < 0.1:
                self.external = Setpoint(self.ramp.goal, yaw=self.hold_yaw)
                self.external_kind = "pos"
                self.ramp = None
                self.statustext("Takeoff complete", M.MAV_SEVERITY_INFO)
        # auto-disarm on the ground
        if self.armed and self.on_ground and self.landed_since is not None:
            landed_for = t - self.landed_since
            if isinstance(self.face, Px4Face):
                limit = prm.get("COM_DISARM_LAND") if self.has_flown else prm.get("COM_DISARM_PRFLT")
                if limit > 0 and landed_for > limit:
                    self.disarm("auto disarm on land" if self.has_flown else "auto preflight disarming")
            else:
                delay = prm.get("DISARM_DELAY")
                if delay > 0 and landed_for > delay:
                    self.disarm("auto disarm")

    def _control_setpoint(self) -> Setpoint:
        """What the position controller tracks now (mode behaviour)."""
        if not self.armed:
            if self.on_ground:
                p = self.plant.state.position
                g = (p[0], p[1], self.ground_z)
                return self._cached(("idle", g), lambda: Setpoint(g))
            # motors off in the air: zero thrust, the body falls
            return self._cached(("fall",), lambda: Setpoint(acceleration=(0.0, 0.0, GRAVITY)))
        beh = self.face.behaviour(self.mode)
        if self.ramp is not None and beh in ("takeoff", "land", "rtl", "external"):
            key = ("ramp", id(self.ramp), self.steps // SLOW_TICK_STEPS)
            return self._cached(key, lambda: self._ramp_setpoint())
        if beh == "external" and self.external is not None:
            return self.external
        key = ("hold", self.hold_position, self.hold_yaw)
        return self._cached(key, lambda: Setpoint(self.hold_position, yaw=self.hold_yaw))

    def _ramp_setpoint(self) -> Setpoint:
        p, v, a = self.ramp.at(self.t)
        return Setpoint(p, v, a, yaw=self.hold_yaw)

    _cache_key = None
    _cache_sp: Setpoint = HOLD

    def _cached(self, key, make) -> Setpoint:
        if key != self._cache_key:
            self._cache_key = key
            self._cache_sp = make()
        return self._cache_sp

    # ----------------------------------------------------------------------------------
    # modes, arming
    # ----------------------------------------------------------------------------------
    def _enter_mode(self, mode: str, announce: bool = True) -> None:
        prev = getattr(self, "mode", None)
        self.mode = mode
        beh = self.face.behaviour(mode)
        s = self.plant.state
        p = (s.position[0], s.position[1], self.ground_z) if self.on_ground else s.position
        self.ramp = None
        self.rtl_phase = ""
        if beh == "hold":
            if not (prev == "takeoff" and mode == "hold"):
                self.hold_position = p
            self.hold_yaw = s.attitude[2]
        elif beh == "takeoff":
            alt = self.takeoff_goal if self.takeoff_goal is not None else \
                (p[0], p[1], self.home[2] - self.params.get("MIS_TAKEOFF_ALT"))
            self.ramp = Ramp(p, alt, self.face.takeoff_speed(), self.t)
            self.hold_yaw = s.attitude[2]
            self.takeoff_goal = None
        elif beh == "land":
            self._start_descent()
        elif beh == "rtl":
            if isinstance(self.face, Px4Face):
                alt = self.home[2] - self.params.get("RTL_RETURN_ALT")
            else:
                alt = self.home[2] - self.params.get("RTL_ALT") / 100.0
            goal = (self.home[0], self.home[1], min(p[2], alt))
            self.rtl_phase = "return"
            self.ramp = Ramp(p, goal, 5.0, self.t)
            self.hold_yaw = s.attitude[2]
        elif beh == "external":
            if isinstance(self.face, ArduPilotFace) and prev != mode:
                # entering GUIDED: hold where we are until a target arrives
                self.external = Setpoint(p, yaw=s.attitude[2])
                self.external_kind = "pos"
        if announce and prev != mode:
            self.statustext(f"Mode changed to {mode.upper()}", M.MAV_SEVERITY_INFO)

    def _start_descent(self) -> None:
        s = self.plant.state
        p = s.position
        below = (self.ground_z + 0.5) if self.ground_z is not None else self.home[2]
        self.rtl_phase = "land"
        self.ramp = Ramp(p, (p[0], p[1], below), self.face.land_speed(), self.t)
        self.hold_yaw = s.attitude[2]

    def _offboard_lost(self) -> None:
        action = int(self.params.get("COM_OBL_RC_ACT"))
        target = {3: "rtl", 4: "land"}.get(action, "hold")
        self.statustext("Failsafe: no offboard signal, switching to %s" % target.upper(),
                        M.MAV_SEVERITY_WARNING)
        self._enter_mode(target)
        self._offboard_fallback = target

    def _guided_stop(self, why: str, announce: bool = False) -> None:
        s = self.plant.state
        self.external = Setpoint(s.position, yaw=s.attitude[2])
        self.external_kind = "pos"
        if announce:
            self.statustext(f"Guided: stopping ({why})", M.MAV_SEVERITY_WARNING)

    def arm(self) -> int:
        if self.armed:
            return M.MAV_RESULT_ACCEPTED
        if isinstance(self.face, ArduPilotFace) and self.mode in ("rtl", "land", "auto"):
            self.statustext("Arm: Mode not armable", M.MAV_SEVERITY_CRITICAL)
            return M.MAV_RESULT_FAILED
        self.armed = True
        self.armed_at = self.t
        self.has_flown = not self.on_ground
        if self.on_ground:
            self.landed_since = self.t
        self._sp_cache = None
        self.statustext("Armed by external command", M.MAV_SEVERITY_INFO)
        return M.MAV_RESULT_ACCEPTED

    def disarm(self, why: str = "external command", force: bool = False) -> int:
        if not self.armed:
            return M.MAV_RESULT_ACCEPTED
        if not self.on_ground and not force:
            self.statustext("Disarming denied: not landed", M.MAV_SEVERITY_CRITICAL)
            return M.MAV_RESULT_DENIED if isinstance(self.face, Px4Face) else M.MAV_RESULT_FAILED
        self.armed = False
        self._sp_cache = None
        self.statustext(f"Disarmed by {why}", M.MAV_SEVERITY_INFO)
        if isinstance(self.face, Px4Face) and self.mode in ("land", "rtl", "takeoff"):
            self._enter_mode("hold", announce=False)
        return M.MAV_RESULT_ACCEPTED

    def request_mode(self, mode: Optional[str]) -> int:
        if mode is None:
            return M.MAV_RESULT_UNSUPPORTED
        beh = self.face.behaviour(mode)
        if isinstance(self.face, Px4Face) and beh == "external" and self.mode != mode:
            loss = self.params.get("COM_OF_LOSS_T")
            if self.last_external_t is None or self.t - self.last_external_t > loss:
                self.statustext("Switching to Offboard is currently not available", M.MAV_SEVERITY_CRITICAL)
                return M.MAV_RESULT_DENIED
        if isinstance(self.face, ArduPilotFace) and mode == "auto":
            self.statustext("Mode change to AUTO failed: no mission", M.MAV_SEVERITY_WARNING)
            return M.MAV_RESULT_FAILED
        if mode in ("takeoff",) and not self.armed:
            return M.MAV_RESULT_DENIED
        if beh in ("land", "rtl", "takeoff") and self.on_ground and beh != "takeoff":
            # nothing to do on the ground, as PX4 and ArduPilot accept and stay landed
            self.mode = mode
            self.ramp = None
            return M.MAV_RESULT_ACCEPTED
        self._offboard_fallback = None  # the user's own mode now (PX4: a new intended mode)
        if mode != self.mode:
            self._enter_mode(mode)
        return M.MAV_RESULT_ACCEPTED

    # ----------------------------------------------------------------------------------
    # receiving
    # ----------------------------------------------------------------------------------
    def receive(self, data: bytes) -> bool:
        """Handle one datagram; True if it held at least one valid frame."""
        msgs = self.decoder.decode(data)
        for m in msgs:
            try:
                self._handle(m)
            except Exception as exc:  # a bug here must not take the vehicle down
                self.counters["messages_ignored"] += 1
                print(f"sitl-mock vehicle: error handling {m.get_type()}: {exc!r}", file=sys.stderr)
        return bool(msgs)

    # ----------------------------------------------------------------------------------
    # sending
    # ----------------------------------------------------------------------------------
    def _send(self, msg) -> None:
        if msg is None:
            return
        self.outbox.append(self.encoder.pack(msg))
        self.counters["tx_messages"] += 1

    def take_outbox(self) -> list[bytes]:
        out, self.outbox = self.outbox, []
        return out

    def statustext(self, text: str, severity: int = M.MAV_SEVERITY_INFO) -> None:
        self._send(self.encoder.mav.statustext_encode(severity, text.encode("ascii", "replace")[:50]))

    def _emit_due(self) -> None:
        now = self.t_us
        for mid, st in self._streams.items():
            if st.next_us <= now:
                self._send(self._build(mid))
                st.next_us += st.interval_us
                if st.next_us <= now:  # fell behind (interval shorter than a step)
                    st.next_us = _align(now + 1, st.interval_us)
        self._next_due = min((s.next_us for s in self._streams.values()), default=1 << 62)

    # summary ----------------------------------------------------------------------------
    def summary(self) -> dict:
        c = dict(self.decoder.counters)
        c.update(self.counters)
        if self.config.signing_key is not None:
            sg = self.decoder.mav.signing
            c["signed_good"] = sg.goodsig_count
        s = self.true_state
        return {"vehicle_time": round(self.t, 6), "mode": self.mode, "armed": self.armed,
                "position": [round(x, 6) for x in s.position], "counters": c}
