"""``mavguard proxy``: build the stages from the options, bind, print the ready line, run.

stdout carries exactly two JSON lines: ``{"event": "ready", ...}`` once both sockets are
bound and ``{"event": "stopped", ...}`` (the summary: frames each way, rewrites,
estimator cost, per-vehicle state, recording counts) when it ends (SIGINT, SIGTERM,
``--duration``).  Everything else goes to stderr: structured JSON log lines (flag
transitions, alerts, rate requests) and the one-line periodic status.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time

from mavguard.estimation.engine import Engine
from mavguard.options import UserError, guard_config, guard_gains
from mavguard.sched import MAX_PRIORITY, realtime

from .detect import DetectStage, Estimators
from .guard import Guard, GuardOptions
from . import linksec
from .links import LinkError, is_local, open_link
from .loop import Forwarder, StopFlag

__all__ = ["add_parser", "run", "build", "PROGRAM"]

PROGRAM = "mavguard-proxy"


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "proxy", help="run the guard as a UDP proxy between a GCS and a vehicle",
        description="Forward every MAVLink byte between a ground control station and a vehicle, read "
                    "the GCS's setpoints and the vehicle's telemetry, detect attacks on the desired "
                    "trajectory and (with --mode compensate) cancel them in the setpoints forwarded. "
                    "Prints one JSON 'ready' line on stdout once both sockets are bound and one "
                    "'stopped' line with its counters when it ends; logs and status go to stderr.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--gcs", required=True, metavar="URL",
                   help="the GCS side: udpin:HOST:PORT listens (PORT 0: a free port, named in the ready "
                        "line), udpout:HOST:PORT sends to a GCS listening there (QGroundControl: "
                        "udpout:127.0.0.1:14550), tcpin:HOST:PORT accepts TCP clients, tcp:HOST:PORT "
                        "connects (reconnecting), serial:DEVICE:BAUD a serial port")
    p.add_argument("--vehicle", required=True, metavar="URL",
                   help="the vehicle side: udpout:HOST:PORT to a vehicle listening there, "
                        "udpin:HOST:PORT for a vehicle that sends to us, tcp:HOST:PORT to a TCP server "
                        "(SITL: tcp:127.0.0.1:5760), tcpin:HOST:PORT, or serial:DEVICE:BAUD "
                        "(serial:/dev/ttyACM0:921600)")
    p.add_argument("--config", metavar="FILE",
                   help="guard configuration (default: configs/guard.toml); its [link], [envelope] and "
                        "[filter] sections set the link policy: which GCS is trusted (default: the first "
                        "peer; others get nothing), the setpoint envelope, mavlink-router's filters, a rate "
                        "limit (docs/security.md)")
    p.add_argument("--gains", metavar="FILE", help="gains file (default: configs/gains/default.json)")
    p.add_argument("--mode", choices=("monitor", "compensate"), default="monitor",
                   help="monitor: detect and alert, forward setpoints unchanged; compensate: after "
                        "detection, correct the setpoints forwarded")
    p.add_argument("--delivery", choices=("accel", "offset"), default=None,
                   help="how the correction reaches the vehicle (default: the config's "
                        "[compensation] delivery): accel = acceleration feed-forward, offset = equivalent "
                        "position offset for autopilots that ignore feed-forward")
    p.add_argument("--no-refresh", action="store_true",
                   help="compensate mode: correct only the GCS's own setpoints; do not also send the "
                        "corrected setpoint as soon as each correction is computed (docs/proxy.md)")
    p.add_argument("--rate", type=float, default=None, metavar="HZ",
                   help="telemetry rate to ask for (default: the config's [telemetry] rate, 50)")
    p.add_argument("--latency", type=float, default=None, metavar="S",
                   help="vehicle seconds from the guard sending a setpoint to its taking effect, beyond "
                        "the guard's estimate of the vehicle clock (the telemetry's way down and the "
                        "setpoint's way up; docs/theory.md 17); default: the config's [compensation] "
                        "latency, 0, right for a local link")
    p.add_argument("--record", metavar="OUT.mcap", help="record raw frames and decoded channels to MCAP")
    p.add_argument("--tlog", metavar="OUT.tlog", help="record both directions to a tlog (MAVProxy, QGC)")
    p.add_argument("--foxglove", metavar="[HOST:]PORT",
                   help="serve the decoded channels of --record (state, reference, estimate, flag, "
                        "residuals, status, events) live over the Foxglove WebSocket protocol on "
                        "HOST:PORT (default host 127.0.0.1; port 0: a free port, named in the ready "
                        "line); docs/proxy.md, 'Live view'")
    p.add_argument("--signing-key-file", metavar="FILE",
                   help="MAVLink 2 signing key: a file holding 64 hex digits or a passphrase (hashed as "
                        "MAVProxy's 'signing setup' does: SHA-256); default: the config's [signing] "
                        "key_file.  With a key only signed GCS frames reach the vehicle (unsigned, forged, "
                        "replayed: dropped and counted); the guard signs what it sends, verifies the "
                        "telemetry it estimates on, re-signs the setpoints it rewrites (docs/proxy.md, "
                        "'Signing')")
    p.add_argument("--signing-key", metavar="HEX",
                   help="the signing key itself (64 hex digits), for tests: a command line is visible "
                        "to every user of the machine (ps); use --signing-key-file")
    p.add_argument("--signing-state", metavar="FILE",
                   help="where the last signing timestamp is kept across restarts (default: the "
                        "config's [signing] state_file, else KEY_FILE.state)")
    p.add_argument("--sysid", type=int, default=255, help="system id of the frames the guard sends to the vehicle")
    p.add_argument("--compid", type=int, default=191,
                   help="component id of the guard (to the GCS it speaks as this component of the vehicle)")
    p.add_argument("--no-rate-requests", action="store_true",
                   help="do not ask the vehicle for telemetry rates (only check and warn)")
    p.add_argument("--echo-rate", type=float, default=10.0, metavar="HZ",
                   help="ask the vehicle for POSITION_TARGET_LOCAL_NED at HZ and compare each echo with the "
                        "setpoints sent (docs/echo.md); 0: off (default 10)")
    p.add_argument("--echo-window", type=float, default=0.1, metavar="S",
                   help="bound on the guard-vehicle round trip in vehicle seconds: the echo's matching window "
                        "(default 0.1)")
    p.add_argument("--max-behind", type=float, default=0.1, metavar="S",
                   help="fail-open when the telemetry samples are older than S vehicle seconds when "
                        "the estimator gets to them and stay so while it works for S vehicle seconds "
                        "(a burst of late samples after a stall is not enough: it catches up at once)")
    p.add_argument("--pipeline", choices=("inline", "thread"), default="inline",
                   help="run the stages in the forwarding thread once a burst has been forwarded "
                        "(inline), or in a worker thread (docs/proxy.md has the measurements)")
    p.add_argument("--switch-interval", type=float, default=200.0, metavar="US",
                   help="thread pipeline: the interpreter's thread switch interval while the proxy runs, "
                        "in microseconds (how long a datagram may wait for the stages' thread)")
    p.add_argument("--status-interval", type=float, default=1.0, metavar="S",
                   help="one status line on stderr every S wall seconds (0: none)")
    p.add_argument("--no-statustext", action="store_true", help="do not send STATUSTEXT alerts to the GCS")
    p.add_argument("--realtime", type=int, default=None, metavar="PRIO",
                   help="run with real-time priority PRIO (1-99, SCHED_RR; needs root or CAP_SYS_NICE), so "
                        "that other jobs on a busy companion computer cannot delay the correction "
                        "(docs/proxy.md, 'Scheduling'); refused: a warning, normal priority")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S wall seconds")
    p.set_defaults(func=_cli_entry)
    return p


def _cli_entry(args) -> int:
    return run(args)


def build(args, log=None, *, links=None, clock="wall", extra_stages=None):
    """(forwarder, guard, record stage, alert stage, info) from parsed arguments; ``UserError``
    for mistakes.  For a run without sockets (``mavguard evaluate``'s lockstep loop):
    ``links(url)`` makes the transports instead of ``open_link``, ``clock=None`` runs the
    guard on its events' clock, ``extra_stages(stages)`` gives passive stages to append."""
    # what only the proxy runs (its configuration's dataclasses, the stages): imported here,
    # so that the other commands, which all build this parser, do not compile it
    from mavguard.config import ConfigError

    from .alert import AlertStage
    from .compensate import CompensateStage
    from .params import ParamsStage, config_model, model_values_of
    from .policy import install as install_policy
    from .record import RecordStage
    from .status import StatusStage
    from .telemetry import TelemetryStage

    for name in ("sysid", "compid"):
        if not 1 <= getattr(args, name) <= 255:
            raise UserError(f"--{name} must be 1..255")
    if args.max_behind is not None and not args.max_behind > 0:
        raise UserError("--max-behind must be positive")
    cfg = guard_config(args.config)
    try:
        if args.delivery is not None:
            cfg = cfg.updated("compensation", delivery=args.delivery)
        if args.latency is not None:
            if not args.latency >= 0:
                raise UserError("--latency must be >= 0")
            cfg = cfg.updated("compensation", latency=float(args.latency))
        if args.rate is not None:
            if not args.rate > 0:
                raise UserError("--rate must be positive")
            cfg = cfg.updated("telemetry", rate=float(args.rate))
    except ConfigError as exc:
        raise UserError(str(exc)) from None
    gains = guard_gains(args.gains)
    comp_mode = cfg.compensation.mode
    try:
        configs = {"monitor": cfg.engine_config(gains, compensation="none"),
                   "compensate": cfg.engine_config(gains, compensation=comp_mode)}
        Engine(configs[args.mode])  # fail now, not on the first sample
    except (ValueError, KeyError, TypeError) as exc:
        raise UserError(f"the configuration and gains do not fit: {exc}") from None

    def make_engine(mode: str):
        return Engine(configs[mode])

    def model_engine(mode: str, values: dict):
        """An engine for a vehicle whose model the vehicle itself gave (proxy/params.py)."""
        c = cfg.with_vehicle(values)
        return Engine(c.engine_config(gains, compensation="none" if mode == "monitor" else comp_mode))

    recording = bool(args.record or args.tlog)
    for path in (args.record, args.tlog):
        if path:
            d = os.path.dirname(os.path.abspath(path))
            if not os.path.isdir(d):
                raise UserError(f"cannot write {path}: directory {d} does not exist")
    gcs = vehicle = None
    try:
        opener = open_link if links is None else links
        gcs = opener(args.gcs)
        vehicle = opener(args.vehicle)
    except LinkError as exc:
        if gcs is not None:
            gcs.close()
        raise UserError(f"{exc}") from None
    try:  # the key, the stored timestamp, the gates every received frame passes (linksec.py)
        sig = linksec.setup(getattr(args, "signing_key", None), getattr(args, "signing_key_file", None),
                            getattr(args, "signing_state", None), getattr(cfg, "signing", None),
                            os.path.dirname(os.path.abspath(cfg.source)) if cfg.source else None,
                            is_local(gcs))
    except linksec.SigningError as exc:
        gcs.close()
        vehicle.close()
        raise UserError(str(exc)) from None
    key = sig.key
    gcs, vehicle = linksec.GatedLink(gcs, sig.gcs_gate), linksec.GatedLink(vehicle, sig.vehicle_gate)
    try:  # who may command the vehicle, the setpoint envelope, the filters, the rate (policy.py)
        gcs, vehicle, policy, policy_info = install_policy(cfg, gcs, vehicle)
    except ValueError as exc:
        gcs.close()
        vehicle.close()
        raise UserError(str(exc)) from None
    opts = GuardOptions(mode=args.mode, signing_key=key, signing_timestamp=sig.start_timestamp,
                        sysid=args.sysid, compid=args.compid,
                        request_rates=not args.no_rate_requests, max_behind=args.max_behind,
                        status_interval=args.status_interval)
    record = None
    try:
        if recording:
            meta = {"program": PROGRAM, "mode": args.mode, "delivery": cfg.compensation.delivery,
                    "config": str(cfg.source), "gcs": gcs.url, "vehicle": vehicle.url,
                    "config_toml": json.dumps(cfg.to_dict()),
                    # the keys the user set (only those override the vehicle's values) and the
                    # model before any vehicle spoke; each vehicle's is in /guard/events ("model")
                    # and /guard/status
                    "config_explicit": json.dumps(sorted(cfg.explicit)),
                    "model": json.dumps(config_model(cfg))}
            record = RecordStage(args.record, args.tlog, metadata=meta)
    except OSError as exc:
        gcs.close()
        vehicle.close()
        raise UserError(f"cannot write the recording: {exc.strerror or exc}") from None
    # a vehicle's engine is built on a thread of its own live; on the events' clock (the
    # lockstep evaluation) at once, as in a replay: the same flight must give the same result
    estimators = Estimators(make_engine, args.mode, model_engine, base_model=model_values_of(cfg),
                            background=clock == "wall")
    if record is not None:
        record.estimators = estimators
    live = None
    if getattr(args, "foxglove", None) is not None:  # the SDK is imported only then
        from .liveview import LiveViewError, LiveViewStage, parse_address
        try:
            live = LiveViewStage(*parse_address(args.foxglove), estimators)
        except LiveViewError as exc:
            gcs.close()
            vehicle.close()
            if record is not None:
                record.done()
            raise UserError(str(exc)) from None
    compensate = CompensateStage(estimators, args.mode == "compensate", key, refresh=not args.no_refresh)
    alert = AlertStage(estimators, statustext=not args.no_statustext, warmup=cfg.detector.warmup)
    params = ParamsStage(cfg, estimators)
    telemetry = TelemetryStage(cfg.telemetry.rate, cfg.telemetry.use_attitude, not args.no_rate_requests)
    stages = [DetectStage(estimators), compensate, telemetry,
              params, alert, sig.stage, policy, StatusStage(estimators, args.status_interval)]
    echo = None
    echo_rate = getattr(args, "echo_rate", 0.0) or 0.0
    if echo_rate < 0 or not getattr(args, "echo_window", 0.1) > 0:
        raise UserError("--echo-rate must be >= 0 and --echo-window positive")
    if echo_rate > 0:  # the vehicle's echo as evidence (proxy/echo.py)
        from .echo import EchoStage
        echo = EchoStage(echo_rate, args.echo_window, request=not args.no_rate_requests, recorder=record, live=live,
                         estimators=estimators)
        stages.insert(3, echo)
        # right after the detect stage: it judges the estimate before the refresh and the alert
        from .mismatch import MismatchStage
        stages.insert(1, MismatchStage(estimators, echo, warmup=cfg.detector.warmup))
    if live is not None:  # before the record stage: /guard/status carries its counters
        stages.append(live)
    if record is not None:
        stages.append(record)
    if extra_stages is not None:
        stages = list(stages) + list(extra_stages(stages))
    kw = {} if clock == "wall" else {"clock": clock}
    guard = Guard(opts, stages, recording=recording, log=log, use_attitude=cfg.telemetry.use_attitude, **kw)
    if not args.switch_interval > 0:
        raise UserError("--switch-interval must be positive")
    if not args.no_rate_requests:  # a GCS's rate requests never lower the guard's streams (rates.py)
        from .rates import RateLink, RateMerger
        gcs = RateLink(gcs, RateMerger(telemetry).admit)
        if echo is not None:
            gcs = RateLink(gcs, RateMerger(echo).admit)
    # the loop rewrites through the envelope's clip: the guard's own setpoints stay inside it
    fwd = Forwarder(gcs, vehicle, guard, policy.compensation(compensate), pipeline=args.pipeline,
                    recording=recording,
                    switch_interval=args.switch_interval * 1e-6)
    info = {"mode": args.mode, "compensation": comp_mode if args.mode == "compensate" else "none",
            "delivery": cfg.compensation.delivery, "config": cfg.source, "gains": args.gains,
            "telemetry_rate": cfg.telemetry.rate, "latency": cfg.compensation.latency,
            "estimator": cfg.estimator.kind, "pipeline": args.pipeline, "model": config_model(cfg),
            "echo_rate": echo_rate}
    if live is not None:
        info["foxglove"] = live.url
    info.update(sig.info())
    info.update(policy_info)
    for text in sig.warnings:
        guard.log({"event": "warning", "text": text})
    if args.mode == "compensate" and comp_mode == "none":
        guard.log({"event": "warning", "text": "--mode compensate with [compensation] mode = none: "
                   "nothing will be corrected"})
    return fwd, guard, record, alert, info


def _emit(doc: dict) -> None:
    sys.stdout.write(json.dumps(doc, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)) + "\n")
    sys.stdout.flush()


def run(args) -> int:
    if args.duration is not None and not args.duration > 0:
        raise UserError("--duration must be positive")
    if args.realtime is not None and not 1 <= args.realtime <= MAX_PRIORITY:
        raise UserError(f"--realtime must be 1..{MAX_PRIORITY}")
    t0 = time.monotonic()
    fwd, guard, record, alert, info = build(args)
    rt = None
    if args.realtime is not None:
        why = realtime(args.realtime)  # before the loop starts: its threads inherit the policy
        rt = why is None
        if why is not None:
            guard.log({"event": "warning", "text": f"--realtime {args.realtime}: {why}; normal priority"})
    stop = StopFlag()

    def handler(signum, _frame):
        stop.set("signal " + signal.Signals(signum).name)

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        signal.set_wakeup_fd(fwd.wakeup_fd, warn_on_full_buffer=False)
    except (ValueError, OSError):
        pass
    _emit({"event": "ready", "program": PROGRAM, "pid": os.getpid(), "gcs": fwd.gcs.url,
           "vehicle": fwd.vehicle.url, **info, "record": args.record, "tlog": args.tlog,
           "duration": args.duration, "realtime": rt})
    reason = "stopped"
    try:
        reason = fwd.run(stop, args.duration)
    finally:
        try:
            guard.done()
        finally:
            try:
                signal.set_wakeup_fd(-1)
            except (ValueError, OSError):
                pass
            fwd.gcs.close()
            fwd.vehicle.close()
            fwd.close()
            for s, h in old.items():
                signal.signal(s, h)
    _emit(summary(fwd, guard, record, alert, reason, time.monotonic() - t0))
    return 0


FLAGS_KEPT = 500  # flag transitions per vehicle in the summary (the newest)


def last_transitions(transitions, keep: int = FLAGS_KEPT) -> list:
    """The newest ``keep`` transitions of each vehicle, in their order: several vehicles
    share the list, and a flickering one must not push another's out of the summary."""
    kept: dict = {}
    out = []
    for tr in reversed(transitions):
        n = kept.get(tr[0], 0)
        if n < keep:
            kept[tr[0]] = n + 1
            out.append(tr)
    out.reverse()
    return out


def summary(fwd, guard, record, alert, reason: str, wall: float) -> dict:
    flags = [] if alert is None else [
        {"sysid": s, "t": round(t, 4), "flag": f, "compensated": c}
        for s, t, f, c in last_transitions(alert.transitions)]
    return {"event": "stopped", "program": PROGRAM, "reason": reason, "wall_s": round(wall, 3),
            "mode": guard.opts.mode, "frames": fwd.stats(),
            "guard": {**guard.counters, "longest_batch_ms": round(1e3 * guard.longest_batch[0], 3),
                      "longest_batch_entries": guard.longest_batch[1],
                      "longest_loop_gap_ms": round(1e3 * fwd.longest_gap, 3)},
            "vehicles": {str(k): guard.summary(v) for k, v in guard.vehicles.items()},
            "flags": flags, "recording": {} if record is None else record.counts(),
            "liveview": next((s.document() for s in guard.stages if type(s).__name__ == "LiveViewStage"), None),
            "signing": next((s.document() for s in guard.stages if isinstance(s, linksec.SigningStage)), None),
            "link": next((s.document() for s in guard.stages if hasattr(s, "ledger")), None),
            "worker_error": None if fwd._worker_error is None else repr(fwd._worker_error)}
