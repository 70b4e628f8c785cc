"""Several vehicles behind one endpoint of the guard, for the real-stack tests.

* ``mux``: a UDP multiplexer, as a radio or a router in front of a fleet is.  One socket
  towards the guard (``udpout`` to its vehicle port), one listening socket per vehicle
  (the vehicle, or the attacker in front of it, sends to it first, as ``start_stack``'s
  vehicle does).  Every frame from the guard goes to the leg of its MAVLink
  ``target_system`` (frames without one, or with 0, to every leg; a datagram whose
  frames all go to one leg is passed as it is); every datagram from a leg goes to the
  guard as it is.  It writes each SET_POSITION_TARGET_LOCAL_NED it hands to a leg
  (leg, bytes in hex) to ``--capture``, so a test compares them with what the GCS sent.
  Run as ``python -m mavguard.testing_fleet mux ...``: one JSON ready line with its
  ports, one stopped line with its counters (``start_mux``).
* ``FleetGcs``: a scripted ground station over one socket that flies several vehicles
  at once, each on its own clock (time_boot_ms of its telemetry), each setpoint with
  the vehicle's target_system, and keeps the bytes of every setpoint it sent.
* ``scale_flight``: N mock vehicles behind one guard (GCS -> guard -> mux -> vehicles),
  flown together, with the guard's CPU and every vehicle's samples and estimator steps
  (``bench/scale.py``, ``tests/proxy/test_scale.py``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import select
import signal
import socket
import sys
import time
from pathlib import Path
from typing import Callable, Optional, Sequence

from sitl_mock.testing import SitlProcess

MSG_SETPOINT_LOCAL = 84


def target_offsets() -> dict:
    """msgid -> byte offset of target_system in the payload (the dialect's wire order)."""
    from pymavlink.dialects.v20 import ardupilotmega as M

    out = {}
    for mid, cls in M.mavlink_map.items():
        names = list(cls.ordered_fieldnames)
        if "target_system" not in names:
            continue
        off = sum(_field_size(cls, name) for name in names[:names.index("target_system")])
        out[mid] = off
    return out


def _field_size(cls, name: str) -> int:
    i = cls.fieldnames.index(name)
    t = cls.fieldtypes[i]
    base = {"double": 8, "uint64_t": 8, "int64_t": 8, "float": 4, "uint32_t": 4, "int32_t": 4,
            "uint16_t": 2, "int16_t": 2, "uint8_t": 1, "int8_t": 1, "char": 1,
            "uint8_t_mavlink_version": 1}[t]
    return base * max(1, cls.array_lengths[cls.ordered_fieldnames.index(name)])  # wire order


class Router:
    """The multiplexer's rule, sans-I/O: a datagram from the guard -> [(sysid, bytes, frames)]
    (the bytes to hand to that vehicle's leg, and the frames they hold)."""

    def __init__(self, sysids: Sequence[int]):
        from mavguard.protocol import Frame, split

        self._split, self._frame = split, Frame
        self.sysids = list(sysids)
        self.offsets = target_offsets()
        self.counters = {"frames_routed": 0, "frames_broadcast": 0, "frames_unknown_target": 0,
                         "garbage": 0}

    def target(self, item) -> int:
        off = self.offsets.get(item.msgid)
        if off is None:
            return 0
        p = item.payload
        return p[off] if off < len(p) else 0

    def route(self, data: bytes) -> list:
        items = self._split(data)
        legs: dict = {}
        for it in items:
            if type(it) is not self._frame:
                self.counters["garbage"] += 1
                continue
            t = self.target(it)
            if t == 0:
                self.counters["frames_broadcast"] += 1
                dest = self.sysids
            elif t in self.sysids:
                self.counters["frames_routed"] += 1
                dest = (t,)
            else:
                self.counters["frames_unknown_target"] += 1
                continue
            for s in dest:
                legs.setdefault(s, []).append(it)
        if len(legs) == 1 and sum(len(v) for v in legs.values()) == len(items):
            (s, _), = legs.items()
            return [(s, data, next(iter(legs.values())))]
        return [(s, b"".join(it.raw for it in its), its) for s, its in legs.items()]


def serve_mux(guard_port: int, sysids: Sequence[int], capture: Optional[str], duration: float) -> dict:
    router = Router(sysids)
    up = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    up.bind(("127.0.0.1", 0))
    up.setblocking(False)
    guard = ("127.0.0.1", guard_port)
    legs, peers = {}, {}
    for s in sysids:
        sk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sk.bind(("127.0.0.1", 0))
        sk.setblocking(False)
        legs[s] = sk
    by_fd = {sk.fileno(): s for s, sk in legs.items()}
    c = {"from_guard": 0, "to_guard": 0, "no_peer_yet": 0, "send_errors": 0,
         **{f"to_leg_{s}": 0 for s in sysids}, **{f"from_leg_{s}": 0 for s in sysids}}
    out = open(capture, "w") if capture else None
    stop = {"why": None}

    def handler(signum, _frame):
        stop["why"] = "signal " + signal.Signals(signum).name

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    print(json.dumps({"event": "ready", "program": "mux", "upstream": f"udpin:127.0.0.1:{up.getsockname()[1]}",
                      "legs": {str(s): f"udpin:127.0.0.1:{sk.getsockname()[1]}" for s, sk in legs.items()}}),
          flush=True)
    end = time.monotonic() + duration
    fds = [up] + list(legs.values())
    try:
        while stop["why"] is None and time.monotonic() < end:
            try:
                ready, _, _ = select.select(fds, [], [], 0.2)
            except InterruptedError:
                continue
            for sk in ready:
                for _ in range(256):
                    try:
                        data, addr = sk.recvfrom(65535)
                    except (BlockingIOError, InterruptedError):
                        break
                    except OSError:
                        continue
                    if sk is up:
                        c["from_guard"] += 1
                        for s, chunk, items in router.route(data):
                            peer = peers.get(s)
                            if peer is None:
                                c["no_peer_yet"] += 1
                                continue
                            try:
                                legs[s].sendto(chunk, peer)
                                c[f"to_leg_{s}"] += 1
                            except OSError:
                                c["send_errors"] += 1
                                continue
                            if out is not None:
                                for it in items:
                                    if it.msgid == MSG_SETPOINT_LOCAL:
                                        out.write(f'{{"leg": {s}, "hex": "{it.raw.hex()}"}}\n')
                    else:
                        s = by_fd[sk.fileno()]
                        peers[s] = addr
                        c[f"from_leg_{s}"] += 1
                        try:
                            up.sendto(data, guard)
                            c["to_guard"] += 1
                        except OSError:
                            c["send_errors"] += 1
    finally:
        if out is not None:
            out.close()
    return {"event": "stopped", "program": "mux", "reason": stop["why"] or "duration",
            "counters": {**c, **router.counters}}


class MuxProcess(SitlProcess):
    program = "mux"
    listen = "upstream"

    def leg_port(self, sysid: int) -> int:
        return int(self.ready["legs"][str(sysid)].rsplit(":", 1)[1])


def start_mux(guard_port: int, sysids: Sequence[int], capture: Optional[Path] = None,
              duration: float = 300.0) -> MuxProcess:
    argv = [sys.executable, "-m", "mavguard.testing_fleet", "mux", "--guard-port", str(guard_port),
            "--sysids", ",".join(str(s) for s in sysids), "--duration", repr(float(duration))]
    if capture is not None:
        argv += ["--capture", str(capture)]
    return MuxProcess(argv)


def read_capture(path: Path) -> dict:
    """leg sysid -> [setpoint frame bytes], in the order the mux handed them on."""
    out: dict = {}
    for line in Path(path).read_text().splitlines():
        rec = json.loads(line)
        out.setdefault(rec["leg"], []).append(bytes.fromhex(rec["hex"]))
    return out


# --------------------------------------------------------------------------------------
# a ground station flying several vehicles over one link
# --------------------------------------------------------------------------------------

class _Vehicle:
    def __init__(self, sysid: int, trajectory: Callable, t_end: float, speed_hint: float):
        from mavguard.gcs import FlightLog, _Clock

        self.sysid, self.trajectory, self.t_end = sysid, trajectory, t_end
        self.clock = _Clock(speed_hint)
        self.heartbeat = None
        self.next_t: Optional[float] = None
        self.next_cmd: Optional[float] = None
        self.sent: list = []  # (t, frame bytes)
        self.log = FlightLog()

    def in_offboard(self) -> bool:
        hb = self.heartbeat
        return hb is not None and bool(hb.base_mode & 0x80) and (hb.custom_mode >> 16) & 0xFF == 6

    def done(self, wall: float) -> bool:
        t = self.clock.now(wall)
        return t is not None and t >= self.t_end


class FleetGcs:
    """One GCS socket (``url``: the guard's GCS side); ``fly({sysid: (trajectory, t_end)})``
    streams each vehicle's setpoints at ``rate`` Hz of its own vehicle time, takes PX4
    OFFBOARD for each, and returns {sysid: _Vehicle} (``sent``, ``log``)."""

    def __init__(self, url: str, *, sysid: int = 255, compid: int = 190, rate: float = 50.0,
                 speed_hint: float = 1.0):
        from mavguard.proxy.links import open_link

        self.link = open_link(url)
        self.sysid, self.compid, self.rate, self.speed_hint = sysid, compid, float(rate), speed_hint
        self._seq = 0

    def _send(self, msg) -> bytes:
        from mavguard.protocol import encode_message

        data = encode_message(msg, sysid=self.sysid, compid=self.compid, seq=self._seq)
        self._seq = (self._seq + 1) & 0xFF
        self.link.send(data)
        return data

    def _receive(self, vehicles: dict, wall: float) -> None:
        from mavguard.protocol import Frame, decode, split
        from mavguard.protocol.errors import ProtocolError

        for data, _ in self.link.recv(256):
            for item in split(data):
                if type(item) is not Frame or item.sysid not in vehicles or item.msgid not in (0, 30, 32, 253):
                    continue
                try:
                    msg = decode(item)
                except ProtocolError:
                    continue
                v = vehicles[item.sysid]
                if item.msgid == 0:
                    if msg.autopilot != 8 and msg.type != 6:
                        v.heartbeat = msg
                        if v.log.in_mode_at is None and v.in_offboard():
                            v.log.in_mode_at = v.clock.now(wall)
                    continue
                if item.msgid == 253:
                    v.log.statustext.append((v.clock.now(wall), msg.severity, msg.text, item.sysid, item.compid))
                    continue
                t = msg.time_boot_ms / 1000.0
                v.clock.update(t, wall)
                if item.msgid == 32:
                    v.log.samples.append((t, (msg.x, msg.y, msg.z), (msg.vx, msg.vy, msg.vz), wall))

    def fly(self, plan: dict, timeout: float = 60.0) -> dict:
        from pymavlink.dialects.v20 import ardupilotmega as M

        from mavguard.protocol import command_long
        from mavguard.gcs import MASK_PVA

        vehicles = {s: _Vehicle(s, traj, t_end, self.speed_hint) for s, (traj, t_end) in plan.items()}
        period = 1.0 / self.rate
        w0 = time.monotonic()
        next_hb = w0
        fd = self.link.fileno()
        while True:
            wall = time.monotonic()
            if wall - w0 > timeout:
                raise AssertionError(f"the fleet flight did not end in {timeout:.0f} s wall: "
                                     + ", ".join(f"{s}: t={v.clock.now(wall)}" for s, v in vehicles.items()))
            if all(v.done(wall) for v in vehicles.values()):
                break
            if wall >= next_hb:
                self._send(M.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))
                next_hb = wall + 1.0
            wait = min(0.05, next_hb - wall)
            for s, v in vehicles.items():
                tv = v.clock.now(wall)
                if tv is None or tv >= v.t_end:
                    continue
                if v.next_t is None:
                    v.next_t = math.ceil(tv * self.rate) / self.rate
                if tv >= v.next_t:
                    if tv - v.next_t > 3 * period:
                        v.next_t = math.floor(tv * self.rate) / self.rate
                    p, vel, a = v.trajectory(v.next_t)
                    data = self._send(M.MAVLink_set_position_target_local_ned_message(
                        int(round(v.next_t * 1000)), s, 1, 1, MASK_PVA, *p, *vel, *a, 0.0, 0.0))
                    v.sent.append((v.next_t, data))
                    v.log.setpoints.append((v.next_t, p, vel, a))
                    v.next_t += period
                if v.heartbeat is not None and len(v.sent) >= 5 and not v.in_offboard():
                    if v.next_cmd is None or wall >= v.next_cmd:
                        if not v.heartbeat.base_mode & 0x80:
                            self._send(command_long(s, 1, 400, (1.0,)))
                        else:
                            self._send(command_long(s, 1, 176, (1.0, 6.0, 0.0)))
                        v.next_cmd = wall + 0.3
                wait = min(wait, max(0.0, (v.next_t - v.clock.now(time.monotonic())) / v.clock.speed))
            try:
                ready, _, _ = select.select([fd], [], [], max(0.0, wait))
            except InterruptedError:
                ready = []
            if ready:
                self._receive(vehicles, time.monotonic())
        for v in vehicles.values():
            v.log.wall = time.monotonic() - w0
        return vehicles

    def close(self) -> None:
        self.link.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# --------------------------------------------------------------------------------------
# many vehicles behind one guard
# --------------------------------------------------------------------------------------

def _cpu_seconds(pid: int) -> float:
    """User + system CPU time of process ``pid`` so far (Linux /proc)."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class _Cpu:
    """The guard's CPU from the first GCS setpoint on: sampled when the flight starts and ends."""

    def __init__(self, pid: int):
        self.pid = pid
        self.start = self.end = None

    def mark_start(self) -> None:
        self.start = (time.monotonic(), _cpu_seconds(self.pid))

    def mark_end(self) -> None:
        self.end = (time.monotonic(), _cpu_seconds(self.pid))


def scale_flight(n: int, seconds: float, *, mode: str = "monitor", spacing: float = 2.0,
                 progress: Optional[Callable[[str], None]] = None) -> dict:
    """Fly ``n`` mock PX4 vehicles (the paper's rigid body, sysids 1..n, 50 Hz telemetry)
    behind one guard for ``seconds`` of offboard flight on the paper's circle, vehicle i
    ``spacing`` m north of vehicle i - 1, no attacker.  Returns the guard's CPU share of
    one core over the flight, and per vehicle the samples the guard took, its estimator's
    steps, the samples it did not estimate while it ran (``missed``), its cost per step
    and the flags raised (each one a false alarm), plus the mux's counters."""
    from mavguard.gcs import LeadIn
    from mavguard.testing import DEFAULT_RAMP, default_t0, start_guard
    from sitl_mock.scenario import load_scenario
    from sitl_mock.testing import start_vehicle

    say = progress or (lambda _msg: None)
    speed = 1.0
    t0 = default_t0(speed)
    lead = LeadIn(load_scenario("paper-bias").trajectory, t0, DEFAULT_RAMP)
    sysids = list(range(1, n + 1))

    def trajectory(s):
        dx = spacing * (s - 1)

        def at(t):
            p, v, a = lead.at(t)
            return (p[0] + dx, p[1], p[2]), v, a
        return at

    procs: dict = {}
    final: dict = {}
    cpu = None
    fleet = None
    try:
        procs["guard"] = guard = start_guard("udpin:127.0.0.1:0", mode=mode, duration=seconds + 120.0)
        procs["mux"] = mux = start_mux(guard.vehicle_port, sysids, duration=seconds + 120.0)
        for s in sysids:
            procs[f"vehicle{s}"] = start_vehicle(
                "px4", speed=speed, link=f"udpout:127.0.0.1:{mux.leg_port(s)}", plant="paper", airborne=True,
                initial_position=(lead.start_position[0] + spacing * (s - 1), *lead.start_position[1:]),
                duration=t0 + seconds + 60.0, extra_args=["--sysid", str(s)])
        say(f"{n} vehicles, the mux and the guard (pid {guard.pid}) are up; flying {seconds:g} s")
        cpu = _Cpu(guard.pid)
        cpu.mark_start()
        with FleetGcs(guard.client_url, speed_hint=speed) as gcs:
            fleet = gcs.fly({s: (trajectory(s), t0 + seconds) for s in sysids}, timeout=seconds + 60.0)
        cpu.mark_end()
    finally:
        for name in [f"vehicle{s}" for s in sysids] + ["mux", "guard"]:
            if name in procs:
                final[name] = procs[name].stop()
    g = final.get("guard") or {}
    veh = g.get("vehicles", {})
    flags = g.get("flags", [])
    out: dict = {}
    costs, p99s = [], []
    for s in sysids:
        d = veh.get(str(s), {})
        cost = d.get("step_cost_us") or {}
        steps, samples = d.get("steps", 0), d.get("samples", 0)
        paused = d.get("samples_paused", 0)
        # every sample reaches the estimator: stepped, or handed over while it paused (no
        # GCS setpoint yet, not in OFFBOARD ...); what is neither was missed
        out[s] = {"samples": samples, "steps": steps, "paused": paused, "missed": samples - steps - paused,
                  "rate_hz": d.get("telemetry_rate_hz") or 0.0,
                  "cost_mean_us": cost.get("mean", 0.0), "cost_p99_us": cost.get("p99", 0.0),
                  "flags": sum(1 for f in flags if f.get("sysid") == s and f.get("flag") != 0),
                  "fail_open": d.get("fail_open"),
                  "gcs_samples": len(fleet[s].log.samples) if fleet is not None else 0}
        if cost:
            costs.append(cost["mean"])
            p99s.append(cost["p99"])
    wall = cpu.end[0] - cpu.start[0]
    used = cpu.end[1] - cpu.start[1]
    return {"vehicles": out, "mux": (final.get("mux") or {}).get("counters", {}),
            "guard": {"cpu_s": used, "wall_s": wall, "cpu_share": used / wall if wall > 0 else 0.0,
                      **{k: (g.get("guard") or {}).get(k) for k in ("stage_errors", "entries_dropped",
                                                                     "fail_open_events", "longest_loop_gap_ms")}},
            "cost_mean_us": sum(costs) / len(costs) if costs else 0.0, "cost_p99_us": max(p99s, default=0.0)}


def main(argv: Optional[list] = None) -> int:
    p = argparse.ArgumentParser(prog="mux")
    sub = p.add_subparsers(dest="cmd", required=True)
    m = sub.add_parser("mux")
    m.add_argument("--guard-port", type=int, required=True)
    m.add_argument("--sysids", required=True)
    m.add_argument("--capture")
    m.add_argument("--duration", type=float, default=300.0)
    args = p.parse_args(argv)
    final = serve_mux(args.guard_port, [int(s) for s in args.sysids.split(",")], args.capture, args.duration)
    print(json.dumps(final), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
