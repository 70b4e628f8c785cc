"""``sitl-mock``: the mock vehicle and the in-path attacker as programs.

Both print ONE machine-readable JSON line on stdout once their sockets are bound
(``{"event": "ready", ...}``) and one when they stop (``{"event": "stopped", ...}``
with their counters); everything else goes to stderr.  SIGINT and SIGTERM stop them
cleanly.  A user mistake (bad URL, bad scenario, port in use, bad value) prints one
``sitl-mock <program>: error: ...`` line on stderr and exits with status 2.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
from typing import Optional, Sequence

from .links import LinkError, open_link
from .scenario import ScenarioError, load_scenario


class _Parser(argparse.ArgumentParser):
    """argparse with a one-line error (no usage dump) and exit status 2."""

    def error(self, message):  # noqa: D401 - argparse API
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


class UserError(Exception):
    pass


def _vec3(text: str, name: str) -> tuple[float, float, float]:
    try:
        parts = [float(c) for c in text.split(",")]
    except ValueError:
        raise UserError(f"{name} must be three comma-separated numbers, got {text!r}") from None
    if len(parts) != 3 or not all(math.isfinite(c) for c in parts):
        raise UserError(f"{name} must be three finite comma-separated numbers, got {text!r}")
    return tuple(parts)


def _matrix(text: str, rows: int, cols: int, name: str) -> list[list[float]]:
    try:
        m = [[float(c) for c in row.split(",")] for row in text.split(";")]
    except ValueError:
        raise UserError(f"{name} must be rows of numbers like 'a,b;c,d', got {text!r}") from None
    if len(m) != rows or any(len(r) != cols for r in m):
        raise UserError(f"{name} must be {rows}x{cols} (rows separated by ';'), got {text!r}")
    return m


def _disturbance(text: str):
    from .attacks import DisturbanceWindow

    try:
        value, when = text.split("@", 1)
        start, _, end = when.partition(":")
        return DisturbanceWindow(_vec3(value, "--disturbance value"), float(start),
                                 float(end) if end else math.inf)
    except (ValueError, UserError) as exc:
        raise UserError(f"--disturbance must look like DX,DY,DZ@START[:END] (NED, seconds): {exc}") from None


def _install_signals(stop) -> None:
    def handler(signum, _frame):
        stop.set("signal " + signal.Signals(signum).name)

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)


def _emit(event: dict) -> None:
    sys.stdout.write(json.dumps(event) + "\n")
    sys.stdout.flush()


# --------------------------------------------------------------------------------------
# vehicle
# --------------------------------------------------------------------------------------

def _vehicle_parser(sub) -> None:
    p = sub.add_parser(
        "vehicle", help="run the mock vehicle (PX4 or ArduPilot face)",
        description="A MAVLink 2 vehicle over UDP: the paper's quadrotor and position controller "
                    "(sitl_mock.dynamics) behind a PX4-like or ArduPilot-like MAVLink face. "
                    "Prints one JSON 'ready' line on stdout once its socket is bound and one "
                    "'stopped' line with its counters when it ends. All positions are NED "
                    "(x north, y east, z down), SI units.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--link", default="udpin:127.0.0.1:14540", metavar="URL",
                   help="udpin:HOST:PORT listens and answers every address that talks to it "
                        "(PORT 0: a free port, named in the ready line); udpout:HOST:PORT sends to "
                        "HOST:PORT")
    p.add_argument("--autopilot", choices=("px4", "ardupilot"), default="px4",
                   help="which autopilot the MAVLink face imitates (heartbeat, modes, parameters, "
                        "setpoint rules, streams)")
    p.add_argument("--sysid", type=int, default=1, help="MAVLink system id of the vehicle")
    p.add_argument("--compid", type=int, default=1, help="MAVLink component id of the autopilot")
    p.add_argument("--speed", type=float, default=1.0, metavar="K",
                   help="run the vehicle clock K times faster than wall time (timestamps stay on "
                        "the vehicle clock)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after S seconds of VEHICLE time (default: run until SIGINT/SIGTERM)")
    p.add_argument("--seed", type=int, default=None,
                   help="seed of the telemetry noise (default: the scenario's [noise] seed, else 0)")
    p.add_argument("--scenario", metavar="NAME_OR_FILE",
                   help="scenario TOML (a file, or a name in configs/scenarios): plant, vehicle "
                        "parameters, AUD schedule and noise; with --airborne the start is p_d(0)")
    p.add_argument("--plant", choices=("paper", "rigid-body", "point-mass", "px4", "arducopter"), default=None,
                   help="the vehicle: 'paper' (= 'rigid-body': the paper's rigid body and controller), "
                        "'point-mass' (the paper's translational model), 'px4' (PX4 v1.14's multicopter "
                        "controller on an x500, docs/mock_px4.md), 'arducopter' (ArduCopter's); default: "
                        "the scenario's, else the face's stock vehicle (px4 -> px4, ardupilot -> arducopter)")
    p.add_argument("--airborne", action="store_true",
                   help="start armed and hovering at --initial-position (PX4: HOLD mode, ArduPilot: "
                        "GUIDED) instead of landed and disarmed on the ground")
    p.add_argument("--initial-position", metavar="N,E,D",
                   help="start position, NED metres (default: 0,0,0 on the ground; 0,0,-5 airborne, "
                        "or the scenario's p_d(0))")
    p.add_argument("--initial-yaw", type=float, default=0.0, metavar="DEG", help="start heading, degrees")
    p.add_argument("--mode", default=None,
                   help="initial flight mode (px4: hold, posctl, offboard, ...; ardupilot: stabilize, "
                        "guided, loiter, ...); default: px4 hold, ardupilot stabilize (guided if "
                        "airborne). An initial offboard mode still needs setpoints within COM_OF_LOSS_T")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--ground-z", type=float, default=0.0, metavar="Z",
                   help="NED z of the ground plane the vehicle lands on")
    g.add_argument("--no-ground", action="store_true",
                   help="no ground contact at all (the paper's plant; implies --airborne)")
    p.add_argument("--disturbance", action="append", default=[], metavar="DX,DY,DZ@START[:END]",
                   help="an abrupt unknown disturbance dd (NED) entering through D from START to END "
                        "vehicle seconds; repeatable, added to the scenario's")
    p.add_argument("--sigma-p", type=float, default=None, help="telemetry position noise std [m]")
    p.add_argument("--sigma-v", type=float, default=None, help="telemetry velocity noise std [m/s]")
    p.add_argument("--sigma-att", type=float, default=None, help="telemetry attitude noise std [rad]")
    p.add_argument("--kp", metavar="X,Y,Z", help="position gains kp (Eq. 5, positive; default paper 6,6,6; "
                                                 "paper plants only, a stock plant takes --param)")
    p.add_argument("--kv", metavar="X,Y,Z", help="velocity gains kv (Eq. 5, positive; default paper 8,8,15; "
                                                 "paper plants only)")
    p.add_argument("--max-tilt-deg", type=float, default=None,
                   help="tilt limit of the attitude target (paper plants only; default 45)")
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="set an autopilot parameter at boot (e.g. COM_OF_LOSS_T=5); repeatable")
    p.add_argument("--home", default="47.397742,8.545594,488", metavar="LAT,LON,ALT",
                   help="home position for GLOBAL_POSITION_INT/HOME_POSITION (deg, deg, m AMSL)")
    p.add_argument("--signing-key", metavar="HEX",
                   help="MAVLink 2 signing key (64 hex digits): sign everything sent, reject "
                        "unsigned or badly signed frames")
    p.add_argument("--setpoint-log", metavar="FILE",
                   help="write every SET_POSITION_TARGET_LOCAL_NED received to FILE as JSON lines "
                        "(vehicle time, sender, seq, fields, accepted or why not)")
    p.add_argument("--status-interval", type=float, default=None, metavar="S",
                   help="print a JSON status line with the counters on stderr every S wall seconds")
    p.set_defaults(run=run_vehicle)


def run_vehicle(args) -> int:
    from .attacks import DisturbanceSchedule
    from .codec import parse_signing_key
    from .dynamics import Params
    from .serve import StopFlag, serve
    from .vehicle import Vehicle, VehicleConfig, default_plant

    prog = "sitl-mock vehicle"
    try:
        if not (args.speed > 0 and math.isfinite(args.speed)):
            raise UserError("--speed must be a positive number")
        if args.duration is not None and not args.duration > 0:
            raise UserError("--duration must be positive")
        scenario = load_scenario(args.scenario) if args.scenario else None
        params = scenario.params if scenario else Params()
        if args.kp:
            params.kp = _vec3(args.kp, "--kp")
        if args.kv:
            params.kv = _vec3(args.kv, "--kv")
        if args.max_tilt_deg is not None:
            params.max_tilt = math.radians(args.max_tilt_deg)
        Params(**{k: getattr(params, k) for k in ("mass", "inertia", "kp", "kv", "k_att", "k_rate",
                                                  "d_p", "d_v", "max_tilt", "max_accel")})  # validates
        windows = list(scenario.disturbances.windows) if scenario else []
        windows += [_disturbance(d) for d in args.disturbance]
        noise = scenario.noise if scenario else None
        sigma_p = args.sigma_p if args.sigma_p is not None else (noise.sigma_p if noise else 0.0)
        sigma_v = args.sigma_v if args.sigma_v is not None else (noise.sigma_v if noise else 0.0)
        sigma_att = args.sigma_att if args.sigma_att is not None else (noise.sigma_att if noise else 0.0)
        for name, val in (("--sigma-p", sigma_p), ("--sigma-v", sigma_v), ("--sigma-att", sigma_att)):
            if not val >= 0:
                raise UserError(f"{name} must be >= 0")
        seed = args.seed if args.seed is not None else (noise.seed if noise else 0)
        ground = None if args.no_ground else args.ground_z
        airborne = args.airborne or ground is None
        init = _vec3(args.initial_position, "--initial-position") if args.initial_position else None
        if init is None and airborne and scenario is not None:
            init = scenario.trajectory.at(0.0)[0]
        overrides = {}
        for item in args.param:
            name, sep, value = item.partition("=")
            if not sep:
                raise UserError(f"--param must be NAME=VALUE, got {item!r}")
            try:
                overrides[name.strip()] = float(value)
            except ValueError:
                raise UserError(f"--param {name}: {value!r} is not a number") from None
        home = _vec3(args.home, "--home")
        key = parse_signing_key(args.signing_key) if args.signing_key else None
        splog = None
        if args.setpoint_log:
            try:
                splog_file = open(args.setpoint_log, "w", buffering=1)
            except OSError as exc:
                raise UserError(f"cannot write --setpoint-log {args.setpoint_log!r}: {exc.strerror}") from None

            def splog(rec, f=splog_file):
                f.write(json.dumps(rec) + "\n")
        plant = args.plant or (scenario.plant if scenario else default_plant(args.autopilot))
        if plant in ("px4", "arducopter"):
            for flag, given in (("--kp", args.kp), ("--kv", args.kv), ("--max-tilt-deg", args.max_tilt_deg)):
                if given is not None:
                    raise UserError(f"{flag} sets the paper's controller; the {plant} plant takes "
                                    f"its firmware parameters with --param NAME=VALUE")
        config = VehicleConfig(
            autopilot=args.autopilot, sysid=args.sysid, compid=args.compid,
            plant=plant, params=params,
            disturbances=DisturbanceSchedule(windows), sigma_p=sigma_p, sigma_v=sigma_v,
            sigma_att=sigma_att, seed=seed, airborne=airborne, initial_position=init,
            initial_yaw=math.radians(args.initial_yaw), ground_z=ground, speed=args.speed,
            signing_key=key, param_overrides=overrides, home_lat=home[0], home_lon=home[1],
            home_alt=home[2], setpoint_log=splog, initial_mode=args.mode)
        vehicle = Vehicle(config)
        link = open_link(args.link)
    except (UserError, LinkError, ScenarioError, ValueError) as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    stop = StopFlag()
    _install_signals(stop)
    _emit({"event": "ready", "program": "vehicle", "pid": os.getpid(), "link": link.url,
           "autopilot": args.autopilot, "sysid": config.sysid, "compid": config.compid,
           "speed": args.speed, "seed": seed, "plant": config.plant, "airborne": airborne,
           "ground_z": ground, "position": list(vehicle.true_state.position),
           "signing": key is not None, "duration": args.duration, "mode": vehicle.mode})
    try:
        reason = serve(vehicle, link, args.speed, args.duration, stop, args.status_interval)
    finally:
        link.close()
    _emit({"event": "stopped", "program": "vehicle", "reason": reason, **vehicle.summary()})
    return 0


# --------------------------------------------------------------------------------------
# attacker
# --------------------------------------------------------------------------------------

def _attacker_parser(sub) -> None:
    p = sub.add_parser(
        "attacker", help="run the in-path attacker (a UDP relay that tampers with setpoints)",
        description="An in-path UDP relay between the ground side (mavguard / the GCS) and the "
                    "vehicle. It relays every datagram both ways unchanged, except "
                    "SET_POSITION_TARGET_LOCAL_NED (MAV_FRAME_LOCAL_NED) towards the vehicle, whose "
                    "position fields - and velocity / acceleration fields where present, by the "
                    "attack's derivatives - it rewrites per the attack schedule, re-packed with a "
                    "valid CRC and the sender's sysid/compid/seq. Setpoints in other frames pass "
                    "unchanged. The schedule runs on the vehicle clock, learnt from the telemetry "
                    "it relays (time_boot_ms). Attack vectors are NED. Prints one JSON 'ready' line "
                    "on stdout once both sockets are bound and a 'stopped' line with its counters.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--upstream", default="udpin:127.0.0.1:0", metavar="URL",
                   help="the side towards mavguard / the GCS (udpin:HOST:PORT to listen, PORT 0 for a "
                        "free port; or udpout:HOST:PORT)")
    p.add_argument("--downstream", required=True, metavar="URL",
                   help="the side towards the vehicle (udpout:HOST:PORT to the vehicle's udpin port, or "
                        "udpin:HOST:PORT if the vehicle sends to us)")
    p.add_argument("--scenario", metavar="NAME_OR_FILE",
                   help="take the attack from this scenario's [attack] table (converted to NED); the "
                        "flags below override its fields")
    p.add_argument("--attack", choices=("none", "bias", "hybrid", "step", "ramp"), default=None,
                   help="attack kind (default: the scenario's, else none). bias: Eq. 6; hybrid: Eq. 8-9; "
                        "step: delta = magnitude; ramp: delta = rate * tau, saturating at limit")
    p.add_argument("--onset", type=float, default=None, metavar="S",
                   help="vehicle time at which the attack starts (default 5)")
    p.add_argument("--until", type=float, default=None, metavar="S", help="vehicle time at which it ends")
    p.add_argument("--varpi", metavar="X,Y,Z", help="bias/hybrid: convergence rates varpi (diag, 1/s)")
    p.add_argument("--delta-inf", metavar="X,Y,Z", help="bias/hybrid: final offset delta_b_inf [m, NED]")
    p.add_argument("--W", metavar="A,B;C,D", help="hybrid: 2x2 harmonic dynamics phi' = W phi")
    p.add_argument("--V", metavar="A,B;C,D;E,F", help="hybrid: 3x2 output matrix chi = V phi (NED rows)")
    p.add_argument("--phi0", metavar="A,B", help="hybrid: initial harmonic state phi(0)")
    p.add_argument("--magnitude", metavar="X,Y,Z", help="step: the offset [m, NED]")
    p.add_argument("--rate", metavar="X,Y,Z", help="ramp: offset rate [m/s, NED]")
    p.add_argument("--limit", metavar="X,Y,Z", help="ramp: saturation |delta| per axis [m]")
    p.add_argument("--log", metavar="FILE",
                   help="write every change to FILE as JSON lines (vehicle time, original and "
                        "tampered fields, delta)")
    p.add_argument("--signing-key", metavar="HEX",
                   help="a MAVLink 2 signing key to re-sign tampered frames with (off by default: "
                        "without it a tampered signed frame keeps its now-invalid signature, and a "
                        "vehicle that checks signatures rejects it)")
    p.add_argument("--speed-hint", type=float, default=1.0, metavar="K",
                   help="vehicle-clock rate assumed until it is measured from the telemetry")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after S WALL seconds (default: run until SIGINT/SIGTERM)")
    p.add_argument("--status-interval", type=float, default=None, metavar="S",
                   help="print a JSON status line with the counters on stderr every S wall seconds")
    p.set_defaults(run=run_attacker)


def attack_spec(args) -> dict:
    """The attack dict (sitl_mock.attacks.make_attack) from a scenario and CLI flags."""
    spec: dict = {}
    if args.scenario:
        sc = load_scenario(args.scenario)
        spec = sc.attack.describe()
        until = getattr(sc.attack, "until", None)
        if until is not None:
            spec["until"] = until
    if args.attack is not None:
        if args.attack != spec.get("kind"):
            spec = {k: v for k, v in spec.items() if k in ("onset", "until")}
        spec["kind"] = args.attack
    kind = spec.get("kind", "none")
    flags = {"varpi": args.varpi, "delta_inf": args.delta_inf, "magnitude": args.magnitude,
             "rate": args.rate, "limit": args.limit}
    allowed = {"bias": {"varpi", "delta_inf"}, "hybrid": {"varpi", "delta_inf", "W", "V", "phi0"},
               "step": {"magnitude"}, "ramp": {"rate", "limit"}}.get(kind, set())
    given = {k for k, v in flags.items() if v is not None}
    given |= {k for k in ("W", "V", "phi0") if getattr(args, k) is not None}
    extra = given - allowed
    if extra:
        raise UserError(f"--{', --'.join(sorted(e.replace('_', '-') for e in extra))} "
                        f"do not apply to a {kind!r} attack")
    for k, v in flags.items():
        if v is not None:
            spec[k] = _vec3(v, "--" + k.replace("_", "-"))
    if args.W is not None:
        spec["W"] = _matrix(args.W, 2, 2, "--W")
    if args.V is not None:
        spec["V"] = _matrix(args.V, 3, 2, "--V")
    if args.phi0 is not None:
        phi = [float(c) for c in args.phi0.split(",")]
        if len(phi) != 2:
            raise UserError("--phi0 must be two numbers")
        spec["phi0"] = phi
    if args.onset is not None:
        spec["onset"] = args.onset
    if args.until is not None:
        spec["until"] = args.until
    if kind == "none":
        return {"kind": "none"}
    return spec


def run_attacker(args) -> int:
    from .attacker import Attacker, serve_attacker
    from .attacks import make_attack
    from .codec import parse_signing_key
    from .serve import StopFlag

    prog = "sitl-mock attacker"
    try:
        if args.duration is not None and not args.duration > 0:
            raise UserError("--duration must be positive")
        if not args.speed_hint > 0:
            raise UserError("--speed-hint must be positive")
        spec = attack_spec(args)
        attack = make_attack(spec)
        key = parse_signing_key(args.signing_key) if args.signing_key else None
        log_file = None
        if args.log:
            try:
                log_file = open(args.log, "w", buffering=1)
            except OSError as exc:
                raise UserError(f"cannot write --log {args.log!r}: {exc.strerror}") from None
        attacker = Attacker(attack, signing_key=key, speed_hint=args.speed_hint,
                            log=(lambda rec, f=log_file: f.write(json.dumps(rec) + "\n")) if log_file else None)
        up = open_link(args.upstream)
        try:
            down = open_link(args.downstream)
        except LinkError:
            up.close()
            raise
    except (UserError, LinkError, ScenarioError, ValueError) as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    stop = StopFlag()
    _install_signals(stop)
    _emit({"event": "ready", "program": "attacker", "pid": os.getpid(), "upstream": up.url,
           "downstream": down.url, "attack": attack.describe() | ({"until": attack.until}
                                                                  if getattr(attack, "until", None) is not None else {}),
           "signing": key is not None, "duration": args.duration})
    try:
        reason = serve_attacker(attacker, up, down, args.duration, stop, args.status_interval)
    finally:
        up.close()
        down.close()
        if log_file is not None:
            log_file.close()
    _emit({"event": "stopped", "program": "attacker", "reason": reason, **attacker.summary()})
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="sitl-mock",
                     description="Mock MAVLink vehicle (PX4 / ArduPilot faces) and in-path attacker "
                                 "for testing mavguard end to end.")
    sub = parser.add_subparsers(dest="command", metavar="{vehicle,attacker}", parser_class=_Parser)
    sub.required = True
    _vehicle_parser(sub)
    _attacker_parser(sub)
    return parser


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    return args.run(args)
