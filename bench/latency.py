"""Added latency and throughput of MAVLink forwarders, side by side, in one run.

    python bench/latency.py                    # all paths, ~1 min
    python bench/latency.py --seconds 3 --paths direct,asyncio,compensate --json out.json
    python bench/latency.py --paths direct,asyncio,compensate --live-view   # with a Foxglove viewer

Paths (each between the same two UDP ends of this process, on 127.0.0.1; with two or
more CPUs the ends run on one and the forwarder on another, so that the scheduler's
wake-up placement does not decide the result):

    direct            the GCS end and the vehicle end talk to each other (the floor)
    asyncio           a bare asyncio datagram forwarder (the reference: ~20 lines)
    monitor           mavguard proxy --mode monitor
    compensate        mavguard proxy --mode compensate, with an attack being compensated:
                      every GCS setpoint is rewritten, corrections are refreshed
    compensate-thread the same with --pipeline thread (stages in a worker thread)
    mavproxy          MAVProxy (headless), if it is installed

Latency: the link traffic of a vehicle in offboard flight at real time -- towards the GCS
ATTITUDE, LOCAL_POSITION_NED and GLOBAL_POSITION_INT at 50 Hz, SYS_STATUS 5 Hz,
HEARTBEAT 1 Hz; towards the vehicle SET_POSITION_TARGET_LOCAL_NED at 50 Hz and HEARTBEAT
1 Hz.  The telemetry hovers at a point the setpoints are 0.5 m away from, which the guard
reads as an attack: it detects, and in compensate mode rewrites every setpoint.  Each
frame's one-way time (send -> receive, one process, one monotonic clock) is measured;
"added" is the path's median minus the direct path's median.

Throughput: the same 50 Hz estimator traffic plus, both ways, as many other frames
(PARAM_VALUE, GPS_RAW_INT, VFR_HUD ...) as the path carries with 32 datagrams in flight
per direction (closed loop: no loss by construction, a lost datagram is counted and
its slot freed after 50 ms).  Frames per second delivered, both directions together.

Estimator cost: ``Engine.step`` per telemetry sample on the paper's bias scenario in
process (``mavguard.sim``), without and with compensation; and what the guard itself
measured during the compensate run.

Live view (``--live-view``): the guard paths run with ``--foxglove 127.0.0.1:0`` and a
Foxglove WebSocket client (a subprocess of this script, on the traffic ends' CPU, as a
viewer on another machine would be) subscribed to every channel, so the guard serialises
and sends every message; the messages it got are printed per path.  Compare the
latencies to a run without the option.

The figures depend on the machine; the ratios are the point.  Nothing is asserted.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import select
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from pymavlink.dialects.v20 import ardupilotmega as M  # noqa: E402

from mavguard.protocol import Frame, split  # noqa: E402
from mavguard.protocol.setpoint import MASK_POSITION_VELOCITY_ACCELERATION, CoordinateFrame  # noqa: E402

PATHS = ("direct", "asyncio", "monitor", "compensate", "compensate-thread", "mavproxy")
TIMED = frozenset((30, 32, 33, 84))  # time_boot_ms first in the payload: key on it


# --------------------------------------------------------------------------------------
# the bare asyncio forwarder (run as a subprocess of this script)
# --------------------------------------------------------------------------------------

class _Side(asyncio.DatagramProtocol):
    def __init__(self, learn: bool):
        self.learn = learn
        self.peer = None
        self.other = None
        self.transport = None

    def connection_made(self, transport):
        self.transport = transport

    def datagram_received(self, data, addr):
        if self.learn:
            self.peer = addr
        self.other.send(data)

    def send(self, data):
        if self.learn:
            if self.peer is not None:
                self.transport.sendto(data, self.peer)
        else:
            self.transport.sendto(data)


async def _forward(gcs_port: int, vehicle_port: int) -> None:
    loop = asyncio.get_running_loop()
    g, gp = await loop.create_datagram_endpoint(lambda: _Side(True), local_addr=("127.0.0.1", gcs_port))
    v, vp = await loop.create_datagram_endpoint(lambda: _Side(False), remote_addr=("127.0.0.1", vehicle_port))
    gp.other, vp.other = vp, gp
    stop = asyncio.Event()
    for s in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(s, stop.set)
    print(json.dumps({"event": "ready", "program": "asyncio-forwarder",
                      "gcs": f"udpin:127.0.0.1:{g.get_extra_info('sockname')[1]}"}), flush=True)
    await stop.wait()


def _viewer(url: str) -> None:
    """A Foxglove WebSocket client subscribed to every channel, counting the messages it
    gets until SIGTERM; prints {"messages": {topic: n}} (``--live-view``)."""
    import websockets

    counts: dict = {}

    async def watch():
        loop = asyncio.get_running_loop()
        stop = asyncio.Event()
        for s in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(s, stop.set)
        async with websockets.connect(url, subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"],
                                      proxy=None) as ws:
            topics: dict = {}
            print(json.dumps({"event": "ready", "program": "foxglove-viewer"}), flush=True)

            async def pump():
                while True:
                    m = await ws.recv()
                    if isinstance(m, str):
                        d = json.loads(m)
                        if d.get("op") == "advertise":
                            subs = []
                            for c in d["channels"]:
                                topics[c["id"]] = c["topic"]
                                subs.append({"id": c["id"], "channelId": c["id"]})
                            await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                    elif m[:1] == b"\x01":
                        t = topics.get(int.from_bytes(m[1:5], "little"), "?")
                        counts[t] = counts.get(t, 0) + 1

            task = asyncio.create_task(pump())
            await stop.wait()
            task.cancel()

    asyncio.run(watch())
    print(json.dumps({"messages": counts}), flush=True)


# --------------------------------------------------------------------------------------
# traffic
# --------------------------------------------------------------------------------------

class Traffic:
    """Frames of a vehicle in offboard flight and of its GCS, with unique keys."""

    def __init__(self):
        self.veh = M.MAVLink(None, 1, 1)
        self.gcs = M.MAVLink(None, 255, 190)
        self.t0 = time.monotonic()
        self.n = 0
        self.k = 0

    def ms(self) -> int:
        """time_boot_ms on the wall clock, strictly increasing (it keys the frames)."""
        t = int((time.monotonic() - self.t0) * 1000) + 1000
        self.n = t = max(t, self.n + 1)
        return t

    def telemetry(self) -> list[bytes]:
        tb = self.ms()
        v = self.veh
        return [bytes(M.MAVLink_attitude_message(tb, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0).pack(v)),
                bytes(M.MAVLink_local_position_ned_message(tb, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0).pack(v)),
                bytes(M.MAVLink_global_position_int_message(tb, 473977420, 85455940, 489000, 1000,
                                                            0, 0, 0, 0).pack(v))]

    def heartbeat_vehicle(self) -> bytes:
        return bytes(M.MAVLink_heartbeat_message(2, 12, 0x81 | 0x08, 6 << 16, 4, 3).pack(self.veh))

    def heartbeat_gcs(self) -> bytes:
        return bytes(M.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(self.gcs))

    def sys_status(self) -> bytes:
        self.k += 1
        return bytes(M.MAVLink_sys_status_message(0, 0, 0, 500, 12000, -1, self.k & 0x7F, 0, self.k & 0xFFFF,
                                                  0, 0, 0, 0).pack(self.veh))

    def setpoint(self) -> bytes:
        return bytes(M.MAVLink_set_position_target_local_ned_message(
            self.ms(), 1, 1, CoordinateFrame.LOCAL_NED, MASK_POSITION_VELOCITY_ACCELERATION, 0.5, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0).pack(self.gcs))

    def filler(self, towards_vehicle: bool) -> bytes:
        """A frame the guard only forwards; unique (it keys itself by its bytes)."""
        self.k += 1
        n = self.k
        if towards_vehicle:
            return bytes(M.MAVLink_param_request_read_message(1, 1, b"MPC_XY_P", n & 0x7FFF).pack(self.gcs))
        k = n % 3
        if k == 0:
            return bytes(M.MAVLink_param_value_message(b"PARAM_%05d" % (n % 100000), 0.5, 9, 1000,
                                                       n & 0xFFFF).pack(self.veh))
        if k == 1:
            return bytes(M.MAVLink_gps_raw_int_message(n, 3, 473977420, 85455940, 489000, 100, 100, 0,
                                                       0, 10).pack(self.veh))
        return bytes(M.MAVLink_vfr_hud_message(0.1, 0.1, 90, 50, -1.0, n / 100.0).pack(self.veh))


def key_of(f: Frame):
    if f.msgid in TIMED:
        return (f.msgid, f.sysid, f.compid, f.seq, f.payload[:4])
    return f.raw


class Ends:
    """The GCS end and the vehicle end of every path (two sockets of this process)."""

    def __init__(self):
        self.gcs = self._sock()
        self.veh = self._sock()
        self.veh_port = self.veh.getsockname()[1]
        self.gcs_port = self.gcs.getsockname()[1]
        self.to_gcs_side = None  # where the GCS end sends (the path's GCS-side port)
        self.to_veh_side = None  # where the vehicle end sends (learnt from the path)

    @staticmethod
    def _sock():
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 * 1024 * 1024)
        s.bind(("127.0.0.1", 0))
        s.setblocking(False)
        return s

    def drain(self):
        for s in (self.gcs, self.veh):
            while True:
                try:
                    s.recvfrom(65535)
                except (BlockingIOError, ConnectionRefusedError):
                    break

    def close(self):
        self.gcs.close()
        self.veh.close()


# --------------------------------------------------------------------------------------
# starting the paths
# --------------------------------------------------------------------------------------

def _free_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return p


class Path_:
    def __init__(self, name, proc=None, gcs_port=None, guard=None):
        self.name, self.proc, self.gcs_port, self.guard = name, proc, gcs_port, guard
        self.summary = None
        self.viewer = None  # the Foxglove client of --live-view
        self.viewed = None

    def stop(self):
        if self.viewer is not None and self.viewer.poll() is None:
            self.viewer.send_signal(signal.SIGTERM)
            try:
                out, _ = self.viewer.communicate(timeout=10)
                self.viewed = json.loads(out.strip().splitlines()[-1])["messages"]
            except (subprocess.TimeoutExpired, ValueError, IndexError, KeyError):
                self.viewer.kill()
                self.viewer.wait()
        if self.guard is not None:
            self.summary = self.guard.stop()
        elif self.proc is not None and self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, signal.SIGTERM)
                self.proc.wait(timeout=10)
            except (ProcessLookupError, subprocess.TimeoutExpired):
                try:
                    os.killpg(self.proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                self.proc.wait(timeout=10)


GUARD_EXTRA: list = []  # extra proxy options (--guard-args)
LIVE_VIEW: list = []  # [True]: --live-view
ENDS_CPUS: set = set()  # where this process and its sender run
FORWARDER_CPUS: set = set()  # where the forwarder runs


def _pin_all(pid: int, cpus) -> None:
    """Pin every thread of ``pid`` (MAVProxy and the guard have more than one)."""
    try:
        tids = [int(t) for t in os.listdir(f"/proc/{pid}/task")]
    except OSError:
        tids = [pid]
    for t in tids:
        pin(t, cpus)


def pin(pid: int, cpus) -> None:
    """Keep the forwarder off the CPU the traffic ends use (when the machine has two or more)."""
    if hasattr(os, "sched_setaffinity") and cpus:
        try:
            os.sched_setaffinity(pid, cpus)
        except OSError:
            pass


def start_path(name: str, ends: Ends) -> Path_:
    if name == "direct":
        return Path_(name, gcs_port=ends.veh_port)
    if name == "asyncio":
        proc = subprocess.Popen([sys.executable, __file__, "--forwarder", str(ends.veh_port)],
                                stdout=subprocess.PIPE, text=True, start_new_session=True)
        ready = json.loads(proc.stdout.readline())
        pin(proc.pid, FORWARDER_CPUS)
        return Path_(name, proc, int(ready["gcs"].rsplit(":", 1)[1]))
    if name in ("monitor", "compensate", "compensate-thread"):
        from mavguard.testing import start_guard

        mode = "monitor" if name == "monitor" else "compensate"
        extra = (["--pipeline", "thread"] if name.endswith("thread") else []) + GUARD_EXTRA
        if LIVE_VIEW:
            extra += ["--foxglove", "127.0.0.1:0"]
        g = start_guard(f"udpout:127.0.0.1:{ends.veh_port}", mode=mode, status_interval=0, extra_args=extra)
        _pin_all(g.pid, FORWARDER_CPUS)
        path = Path_(name, gcs_port=g.port, guard=g)
        if LIVE_VIEW:
            path.viewer = subprocess.Popen([sys.executable, __file__, "--viewer", g.ready["foxglove"]],
                                           stdout=subprocess.PIPE, text=True, start_new_session=True)
            path.viewer.stdout.readline()  # connected
            pin(path.viewer.pid, ENDS_CPUS)
        return path
    if name == "mavproxy":
        port = _free_port()
        proc = subprocess.Popen(
            [sys.executable, "-m", "MAVProxy.mavproxy", f"--master=udpout:127.0.0.1:{ends.veh_port}",
             f"--out=udpin:127.0.0.1:{port}", "--daemon", "--non-interactive", "--default-modules=",
             "--no-state", "--streamrate=-1"],
            cwd=tempfile.gettempdir(), stdin=subprocess.DEVNULL,  # MAVProxy writes files in its cwd
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        time.sleep(0.5)
        _pin_all(proc.pid, FORWARDER_CPUS)
        return Path_(name, proc, port)
    raise ValueError(name)


def mavproxy_available() -> bool:
    import importlib.util

    return importlib.util.find_spec("MAVProxy") is not None and importlib.util.find_spec("serial") is not None


# --------------------------------------------------------------------------------------
# measuring
# --------------------------------------------------------------------------------------

def _recv_all(sock):
    out = []
    while True:
        try:
            data, addr = sock.recvfrom(65535)
        except (BlockingIOError, InterruptedError):
            return out
        except ConnectionRefusedError:
            continue
        out.append((data, addr))


def connect(ends: Ends, path: Path_, traffic: Traffic, timeout=20.0) -> None:
    """Exchange heartbeats until both ends see each other through the path."""
    ends.to_gcs_side = ("127.0.0.1", path.gcs_port)
    ends.to_veh_side = ("127.0.0.1", ends.gcs_port) if path.name == "direct" else None
    end = time.monotonic() + timeout
    got_gcs = False
    while time.monotonic() < end:
        ends.gcs.sendto(traffic.heartbeat_gcs(), ends.to_gcs_side)
        if ends.to_veh_side is not None:
            ends.veh.sendto(traffic.heartbeat_vehicle(), ends.to_veh_side)
        time.sleep(0.05)
        for _, addr in _recv_all(ends.veh):
            if path.name != "direct":
                ends.to_veh_side = addr
        if _recv_all(ends.gcs):
            got_gcs = True
        if got_gcs and ends.to_veh_side is not None:
            return
    raise RuntimeError(f"{path.name}: no traffic through the path in {timeout:.0f} s")


def _sender(ends: Ends, traffic: Traffic, t_start: float, t_end: float, measure_from: float, conn) -> None:
    """The paced half of the latency run (a forked process sharing the two sockets)."""
    gcs, veh = ends.gcs, ends.veh
    to_gcs_side, to_veh_side = ends.to_gcs_side, ends.to_veh_side
    perf = time.perf_counter_ns
    sent = []

    def plan(k):
        out = [(veh, to_veh_side, d) for d in traffic.telemetry()]
        if k % 10 == 0:
            out.append((veh, to_veh_side, traffic.sys_status()))
        if k % 50 == 0:
            out.append((veh, to_veh_side, traffic.heartbeat_vehicle()))
            out.append((gcs, to_gcs_side, traffic.heartbeat_gcs()))
        out.append((gcs, to_gcs_side, traffic.setpoint()))
        return [(s, to, d, key_of(split(d)[0])) for s, to, d in out]

    k = 0
    batch = plan(0)
    while True:
        nxt = t_start + 0.02 * k
        now = time.monotonic()
        if nxt >= t_end:
            break
        if nxt > now:
            time.sleep(nxt - now)
        measuring = time.monotonic() >= measure_from
        for s, to, d, key in batch:
            t = perf()
            s.sendto(d, to)
            if measuring:
                sent.append((key, t, s is veh))
        k += 1
        batch = plan(k)
    conn.send(sent)
    conn.close()


def run_latency(ends: Ends, traffic: Traffic, seconds: float, warmup: float) -> dict:
    """Real-time link traffic sent by a forked process; this one only receives and stamps."""
    import multiprocessing as mp

    t_start = time.monotonic() + 0.2
    t_end = t_start + warmup + seconds
    measure_from = t_start + warmup
    ctx = mp.get_context("fork")
    rx, tx = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_sender, args=(ends, traffic, t_start, t_end, measure_from, tx), daemon=True)
    proc.start()
    tx.close()
    got = []  # (t_ns, sock is veh, data)
    perf = time.perf_counter_ns
    gcs, veh = ends.gcs, ends.veh
    stop_at = t_end + 0.1
    while time.monotonic() < stop_at:
        r, _, _ = select.select([gcs, veh], [], [], 0.05)
        for s in r:
            t_ns = perf()
            for data, _ in _recv_all(s):
                got.append((t_ns, s is veh, data))
    sent = rx.recv()
    proc.join(timeout=5)
    when = {key: (t, up) for key, t, up in sent}
    lat_up, lat_down = [], []
    for t_ns, at_veh, data in got:
        for f in split(data):
            if type(f) is Frame:
                rec = when.pop(key_of(f), None)
                if rec is not None:
                    (lat_up if at_veh else lat_down).append((t_ns - rec[0]) / 1000.0)
    lost = len(when)
    both = lat_up + lat_down
    return {"n": len(both), "lost": lost, "median_us": _pct(both, 50), "p99_us": _pct(both, 99),
            "to_vehicle_median_us": _pct(lat_up, 50), "to_vehicle_p99_us": _pct(lat_up, 99),
            "to_gcs_median_us": _pct(lat_down, 50), "to_gcs_p99_us": _pct(lat_down, 99)}


def _pct(xs, q):
    if not xs:
        return None
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(round(q / 100.0 * (len(xs) - 1))))]


def run_throughput(ends: Ends, traffic: Traffic, frames: int, window: int = 32) -> dict:
    """Closed loop: at most ``window`` filler datagrams in flight per direction."""
    gcs, veh = ends.gcs, ends.veh
    inflight = {"up": {}, "down": {}}
    done = {"up": 0, "down": 0}
    sent_n = {"up": 0, "down": 0}
    lost = 0
    t0 = time.monotonic()
    next_20ms = t0
    deadline = t0 + 120.0
    while (done["up"] + done["down"] < 2 * frames) and time.monotonic() < deadline:
        now = time.monotonic()
        if now >= next_20ms:  # the estimator's traffic keeps flowing at 50 Hz
            next_20ms += 0.02
            for d in traffic.telemetry():
                veh.sendto(d, ends.to_veh_side)
            gcs.sendto(traffic.setpoint(), ends.to_gcs_side)
        for direction, sock, to, towards_vehicle in (("up", gcs, ends.to_gcs_side, True),
                                                     ("down", veh, ends.to_veh_side, False)):
            fl = inflight[direction]
            while len(fl) < window and sent_n[direction] < frames:
                d = traffic.filler(towards_vehicle)
                fl[d] = now
                sock.sendto(d, to)
                sent_n[direction] += 1
            stale = [k for k, t in fl.items() if now - t > 0.05]
            for k in stale:
                del fl[k]
                lost += 1
                done[direction] += 1
        r, _, _ = select.select([gcs, veh], [], [], 0.005)
        for s in r:
            direction = "up" if s is veh else "down"
            fl = inflight[direction]
            for data, _ in _recv_all(s):
                for f in split(data):
                    if type(f) is Frame and f.msgid not in TIMED and fl.pop(f.raw, None) is not None:
                        done[direction] += 1
    wall = time.monotonic() - t0
    delivered = done["up"] + done["down"] - lost
    return {"frames": delivered, "lost": lost, "wall_s": wall, "frames_per_s": delivered / wall}


def estimator_cost() -> dict:
    from mavguard import paths
    from mavguard.config import GuardConfig
    from mavguard.estimation.gains import load_gains
    from mavguard.sim import guard_for, run_arm
    from sitl_mock.scenario import load_scenario

    sc = load_scenario("paper-bias")
    sc.duration = 12.0
    cfg = guard_for(sc, GuardConfig.load(str(paths.shipped(paths.DEFAULT_GUARD))), False, None)
    gains = load_gains(str(paths.shipped(paths.DEFAULT_GAINS)))
    out = {}
    for arm in ("none", "ismsc"):
        r = run_arm(sc, cfg, gains, arm)
        out["monitor" if arm == "none" else "compensate"] = r.engine_us
    return out


# --------------------------------------------------------------------------------------
# main
# --------------------------------------------------------------------------------------

def _fmt(x, w=9, d=0):
    return "-".rjust(w) if x is None else f"{x:{w}.{d}f}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=8.0, help="latency measurement per path [s]")
    ap.add_argument("--warmup", type=float, default=2.5, help="traffic before measuring (detection) [s]")
    ap.add_argument("--throughput-frames", type=int, default=20000, help="filler frames per direction")
    ap.add_argument("--paths", default=",".join(PATHS), help="comma-separated subset of " + ", ".join(PATHS))
    ap.add_argument("--no-estimator", action="store_true", help="skip the in-process estimator cost")
    ap.add_argument("--json", metavar="OUT", help="write the results as JSON")
    ap.add_argument("--guard-args", default="", help="more mavguard proxy options, space-separated")
    ap.add_argument("--no-pin", action="store_true",
                    help="do not pin the traffic ends and the forwarder to separate CPUs")
    ap.add_argument("--live-view", action="store_true",
                    help="run the guard paths with --foxglove and a Foxglove client subscribed to every channel")
    ap.add_argument("--forwarder", type=int, metavar="VEHICLE_PORT", help=argparse.SUPPRESS)
    ap.add_argument("--viewer", metavar="URL", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.forwarder:
        asyncio.run(_forward(0, args.forwarder))
        return 0
    if args.viewer:
        _viewer(args.viewer)
        return 0
    GUARD_EXTRA[:] = args.guard_args.split()
    LIVE_VIEW[:] = [True] if args.live_view else []
    ncpu = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 1
    if ncpu >= 2 and not args.no_pin:
        cpus = sorted(os.sched_getaffinity(0))
        ENDS_CPUS.update(cpus[:1])
        FORWARDER_CPUS.update(cpus[1:2])
        pin(0, ENDS_CPUS)
    names = [p.strip() for p in args.paths.split(",") if p.strip()]
    for n in names:
        if n not in PATHS:
            ap.error(f"unknown path {n!r}")
    if "mavproxy" in names and not mavproxy_available():
        print("MAVProxy not installed (pip install --no-deps mavproxy==1.8.75 pyserial): skipped")
        names.remove("mavproxy")
    results = {}
    for name in names:
        ends = Ends()
        traffic = Traffic()
        path = start_path(name, ends)
        try:
            connect(ends, path, traffic)
            if path.guard is not None:
                _pin_all(path.guard.pid, FORWARDER_CPUS)  # threads started after the ready line
            elif path.proc is not None:
                _pin_all(path.proc.pid, FORWARDER_CPUS)
            warm = args.warmup if path.guard is not None else 0.5
            lat = run_latency(ends, traffic, args.seconds, warm)
            ends.drain()
            thr = run_throughput(ends, traffic, args.throughput_frames)
        finally:
            path.stop()
            ends.close()
        res = {"latency": lat, "throughput": thr}
        if path.summary:
            v = next(iter(path.summary["vehicles"].values()), {})
            res["guard"] = {"setpoints_rewritten": path.summary["frames"]["setpoints_rewritten"],
                            "flag": v.get("flag"), "step_cost_us": v.get("step_cost_us"),
                            "steps": v.get("steps"), "fail_open": v.get("fail_open"),
                            "fail_open_events": path.summary["guard"]["fail_open_events"],
                            "refreshes": path.summary["frames"]["guard_frames_to_vehicle"]}
            if path.summary.get("liveview"):
                lv = path.summary["liveview"]
                res["live_view"] = {"viewer_messages": path.viewed, "sent": lv["sent"], "dropped": lv["dropped"],
                                    "max_queue_depth": lv["max_queue_depth"]}
        results[name] = res
        print(f"  {name}: median {lat['median_us']:.0f} us, p99 {lat['p99_us']:.0f} us, "
              f"{thr['frames_per_s']:.0f} frames/s", flush=True)
    base = results.get("direct", {}).get("latency", {}).get("median_us")
    ref = results.get("asyncio")
    print()
    print(f"{'path':<19}{'median':>9}{'p99':>9}{'added':>9}{'x asyncio':>10}{'frames/s':>10}{'x asyncio':>10}"
          f"{'lost':>6}   (one-way latency in us)")
    for name, r in results.items():
        lat, thr = r["latency"], r["throughput"]
        added = None if base is None else lat["median_us"] - base
        ra = rt = None
        if ref is not None and base is not None and name != "direct":
            ref_added = ref["latency"]["median_us"] - base
            ra = added / ref_added if ref_added > 0 else None
            rt = thr["frames_per_s"] / ref["throughput"]["frames_per_s"]
        r["added_us"], r["latency_ratio"], r["throughput_ratio"] = added, ra, rt
        print(f"{name:<19}{_fmt(lat['median_us'])}{_fmt(lat['p99_us'])}{_fmt(added)}{_fmt(ra, 10, 2)}"
              f"{_fmt(thr['frames_per_s'], 10)}{_fmt(rt, 10, 2)}{lat['lost'] + thr['lost']:>6}")
    for name in ("compensate", "compensate-thread", "monitor"):
        g = results.get(name, {}).get("guard")
        if g:
            print(f"{name}: flag {g['flag']}, setpoints rewritten {g['setpoints_rewritten']}, corrections "
                  f"refreshed {g['refreshes']}, estimator {g['step_cost_us']} us per sample, steps "
                  f"{g['steps']}, fail-open events {g['fail_open_events']}")
    for name, r in results.items():
        lv = r.get("live_view")
        if lv:
            got = lv["viewer_messages"]
            seen = ("the viewer's count was lost" if got is None else
                    f"the viewer got {sum(got.values())} messages ({got.get('/guard/state', 0)} state)")
            print(f"{name} live view: {seen}, the guard sent {lv['sent']}, dropped {lv['dropped']}, "
                  f"queue depth <= {lv['max_queue_depth']}")
    if not args.no_estimator:
        cost = estimator_cost()
        results["estimator_us_per_sample"] = cost
        print(f"estimator (Engine.step, in process, paper-bias): {cost['monitor']:.0f} us per telemetry "
              f"sample monitoring, {cost['compensate']:.0f} us compensating")
    if ref is not None:
        for name in ("compensate", "compensate-thread", "monitor", "mavproxy"):
            r = results.get(name)
            if r and r.get("latency_ratio") is not None:
                print(f"ratio {name} / asyncio: added latency {r['latency_ratio']:.2f}x, "
                      f"throughput {r['throughput_ratio']:.2f}x")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
