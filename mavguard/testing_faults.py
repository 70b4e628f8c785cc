"""Faults on the link, for tests and ``bench/fuzz.py``: an in-path UDP relay, a fuzzer, a
GCS that flies through a vehicle reboot, and the checks a faulted flight is judged by.

The relay is a process (``python -m mavguard.testing_faults relay``)::

    client (vehicle or GCS) --udp--> relay (a: udpin) ... relay (b) --udp--> guard

It forwards both ways (``a2b``: from the client towards the guard; ``b2a``: back) and,
per direction, as the test asks over its control socket: drops a fraction of the
datagrams (``loss``), sends a fraction twice (``dup``), holds a fraction back for 5-40
ms so that later ones overtake them (``reorder``), or drops everything (``silent``).
Its ``b`` socket is one address for the guard's whole run, so the client behind it can
be restarted on a new port (a vehicle reboot) without the guard seeing a new peer.  It
can inject fuzz from that same socket (``fuzz``: a forked child sends, the relay goes
on relaying), so the guard takes the fuzz as coming from its *trusted* peer: the whole
path is exercised, not only the peer gate.  With ``account`` it keeps a digest of every
valid frame the client sent on (after the faults) and of every frame it received from
the guard, for the "every valid frame forwarded" check; with ``absorb`` the fuzz the
guard forwarded is not passed on to the client (the fuzz's echo is not under test).

Everything is loopback; every process is stopped by pid (``RelayProcess.stop``).
"""

from __future__ import annotations

import argparse
import hashlib
import heapq
import json
import math
import os
import random
import select
import signal
import socket
import struct
import sys
import time
from pathlib import Path
from typing import Callable, Iterable, Optional, Sequence

from sitl_mock.testing import DEFAULT_DURATION, REALTIME, SitlProcess

__all__ = ["FUZZ_SYSIDS", "fuzz_datagrams", "RelayProcess", "start_relay", "udp_queues", "MissionClock",
           "FaultGcs", "mission_samples", "check_recordings", "telemetry_rate_min", "relay_main",
           "circle_scenario", "FaultStack", "start_fault_stack", "fuzz_flight", "check_fuzz"]

#: the systems the fuzz's valid frames come from (never the vehicle's 1 nor the GCS's 255)
FUZZ_SYSIDS = frozenset((250, 251, 99))
MAX_UDP = 65507  # the largest IPv4 UDP payload
_MAIN = "import sys; from mavguard.testing_faults import relay_main; sys.exit(relay_main(sys.argv[1:]))"


# --------------------------------------------------------------------------------------
# fuzz
# --------------------------------------------------------------------------------------

def _base_frames(side: str) -> list[bytes]:
    """Valid frames of foreign systems whose mutants and copies are harmless: targets that
    are not the vehicle (99), sources that are neither the vehicle nor the GCS."""
    from pymavlink.dialects.v20 import ardupilotmega as M

    mav = M.MAVLink(None, 250, 1)
    msgs = [
        mav.heartbeat_encode(6, 8, 0, 0, 0),
        mav.system_time_encode(123456789, 1000),
        mav.ping_encode(1, 2, 99, 1),
        mav.timesync_encode(5, 7),
        mav.param_request_read_encode(99, 1, b"MPC_XY_P", -1),
        mav.command_long_encode(99, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0),
        mav.set_position_target_local_ned_encode(0, 99, 1, 1, 3072, 1, 2, -3, 0, 0, 0, 0, 0, 0, 0, 0),
        mav.set_position_target_global_int_encode(0, 99, 1, 6, 3576, 473977420, 85455940, 10, 0, 0, 0,
                                                  0, 0, 0, 0, 0),
        mav.statustext_encode(6, b"hello there"),
    ]
    if side == "vehicle":  # what the guard decodes from a vehicle, from a foreign system
        msgs += [
            mav.heartbeat_encode(2, 12, 0x81, 6 << 16, 4),
            mav.attitude_encode(1000, 0.1, -0.1, 0.5, 0.0, 0.0, 0.0),
            mav.local_position_ned_encode(1000, 1.0, 2.0, -3.0, 0.1, 0.2, 0.3),
            mav.command_ack_encode(511, 0),
            mav.param_value_encode(b"MPC_XY_P", 0.95, 9, 100, 3),
        ]
    out = []
    for m in msgs:
        out.append(bytes(m.pack(mav)))
        out.append(bytes(m.pack(mav, force_mavlink1=True)))
    return out


def _signed(frame: bytes, rng: random.Random) -> bytes:
    """A MAVLink 2 frame signed with a random key (a signature nobody can verify)."""
    from mavguard.protocol.crc import CRC_EXTRA, frame_crc

    b = bytearray(frame)
    if b[0] != 0xFD:
        return frame
    b[2] |= 0x01  # the signed flag is in the CRC'd header: the CRC is made again
    msgid = b[7] | b[8] << 8 | b[9] << 16
    n = b[1]
    b[10 + n:12 + n] = struct.pack("<H", frame_crc(bytes(b[1:10 + n]), CRC_EXTRA[msgid]))
    head = bytes((rng.randrange(256),)) + rng.randrange(1 << 48).to_bytes(6, "little")
    sig = hashlib.sha256(rng.randbytes(32) + bytes(b[:12 + n]) + head).digest()[:6]
    return bytes(b[:12 + n]) + head + sig


def _random_valid(rng: random.Random, side: str) -> bytes:
    """A well-formed frame of a foreign system with random (NaN, inf, huge) field values."""
    from pymavlink.dialects.v20 import ardupilotmega as M

    vals = (math.nan, math.inf, -math.inf, 1e38, -1e38, 0.0, 1e9, rng.uniform(-100, 100))
    f = lambda: rng.choice(vals)  # noqa: E731
    mav = M.MAVLink(None, rng.choice((250, 251)), rng.randrange(256))
    mav.seq = rng.randrange(256)
    kind = rng.randrange(4 if side == "gcs" else 6)
    if kind == 0:
        m = mav.set_position_target_local_ned_encode(rng.randrange(1 << 32), 99, 1, rng.randrange(256),
                                                     rng.randrange(1 << 16), *(f() for _ in range(11)))
    elif kind == 1:
        m = mav.command_long_encode(99, 1, rng.randrange(1 << 16), rng.randrange(256), *(f() for _ in range(7)))
    elif kind == 2:
        m = mav.statustext_encode(rng.randrange(256), rng.randbytes(50))
    elif kind == 3:
        m = mav.set_position_target_global_int_encode(rng.randrange(1 << 32), 99, 1, rng.randrange(256),
                                                      rng.randrange(1 << 16), rng.randrange(-2**31, 2**31),
                                                      rng.randrange(-2**31, 2**31), *(f() for _ in range(9)))
    elif kind == 4:
        m = mav.local_position_ned_encode(rng.randrange(1 << 32), *(f() for _ in range(6)))
    else:
        m = mav.attitude_encode(rng.randrange(1 << 32), *(f() for _ in range(6)))
    return bytes(m.pack(mav, force_mavlink1=rng.random() < 0.2))


#: the kinds of fuzz datagram and their shares
FUZZ_KINDS = (("random", 0.25), ("mutated", 0.30), ("truncated", 0.15), ("header", 0.10),
              ("signed_wrong", 0.08), ("random_valid", 0.08), ("concat", 0.035), ("64k", 0.005))


def fuzz_datagrams(n: int, seed: int, side: str = "gcs", counts: Optional[dict] = None) -> Iterable[bytes]:
    """``n`` seeded fuzz datagrams for the guard's ``side`` ("gcs" or "vehicle").

    Random bytes (half of them starting with a MAVLink marker), mutated valid frames
    (1-4 bytes changed), truncated frames, a wrong length byte or unknown incompat
    flags, frames signed with a random key, well-formed frames of foreign systems with
    NaN / inf / 1e38 values, several frames and junk in one datagram, and 64 KB
    datagrams.  No datagram holds a valid frame of the vehicle (sysid 1) or the GCS
    (255): those would be the trusted peer's own frames, which no link check can tell
    from the real ones (that is what signing is for).  ``counts`` collects the kinds.
    """
    from mavguard.protocol.frames import Frame, split

    rng = random.Random(seed)
    bases = _base_frames(side)
    kinds = [k for k, _ in FUZZ_KINDS]
    cum, acc = [], 0.0
    for _, w in FUZZ_KINDS:
        acc += w
        cum.append(acc)

    def pick() -> str:
        r = rng.random() * acc
        for k, c in zip(kinds, cum):
            if r < c:
                return k
        return kinds[-1]

    for _ in range(n):
        kind = pick()
        if kind == "random":
            data = bytearray(rng.randbytes(rng.randint(0, 300)))
            if data and rng.random() < 0.5:
                data[0] = rng.choice((0xFD, 0xFE))
        elif kind == "mutated":
            data = bytearray(rng.choice(bases))
            for _ in range(rng.randint(1, 4)):
                data[rng.randrange(len(data))] = rng.randrange(256)
        elif kind == "truncated":
            b = rng.choice(bases)
            data = bytearray(b[:rng.randrange(len(b))])
        elif kind == "header":
            data = bytearray(rng.choice(bases))
            if data[0] == 0xFD and rng.random() < 0.5:
                data[2] |= rng.randrange(2, 256) & 0xFE or 0x02  # unknown incompat flags
            else:
                data[1] = rng.randrange(256)  # length byte
        elif kind == "signed_wrong":
            data = bytearray(_signed(rng.choice([b for b in bases if b[0] == 0xFD]), rng))
            if rng.random() < 0.5:  # and a changed signature byte
                i = len(data) - 1 - rng.randrange(13)
                data[i] ^= 1 + rng.randrange(255)
        elif kind == "random_valid":
            data = bytearray(_random_valid(rng, side))
        elif kind == "concat":
            data = bytearray()
            for _ in range(rng.randint(2, 6)):
                data += rng.choice(bases) if rng.random() < 0.7 else rng.randbytes(rng.randint(1, 40))
        else:  # 64k
            if rng.random() < 0.5:
                data = bytearray(rng.randbytes(MAX_UDP))
            else:
                data = bytearray()
                while len(data) < MAX_UDP - 300:
                    data += rng.choice(bases)
                data += rng.randbytes(MAX_UDP - len(data))
        data = bytes(data)
        if any(type(it) is Frame and it.sysid in (1, 255) for it in split(data)):
            kind, data = "random", bytes(rng.randbytes(rng.randint(1, 100)))  # never the trusted peers' own
        if counts is not None:
            counts[kind] = counts.get(kind, 0) + 1
        yield data


# --------------------------------------------------------------------------------------
# socket queues (Linux): the fuzzer's pacing and the drop check
# --------------------------------------------------------------------------------------

def udp_queues(ports: Iterable[int]) -> dict:
    """{port: (rx_queue bytes, drops)} of the loopback UDP sockets bound to ``ports``
    (from /proc/net/udp; {} where it cannot be read)."""
    want = set(ports)
    out = {}
    try:
        with open("/proc/net/udp") as f:
            next(f)
            for line in f:
                parts = line.split()
                port = int(parts[1].rsplit(":", 1)[1], 16)
                if port in want:
                    rx = int(parts[4].split(":")[1], 16)
                    drops = int(parts[-1])
                    q, d = out.get(port, (0, 0))
                    out[port] = (max(q, rx), d + drops)
    except (OSError, ValueError, IndexError, StopIteration):
        return {}
    return out


# --------------------------------------------------------------------------------------
# the relay program
# --------------------------------------------------------------------------------------

class _Direction:
    def __init__(self):
        self.loss = self.dup = self.reorder = 0.0
        self.silent = False
        self.rx = self.tx = self.lost = self.duplicated = self.reordered = self.silenced = 0
        self.absorbed = self.tx_errors = 0

    def set(self, doc: dict) -> None:
        for k in ("loss", "dup", "reorder"):
            if k in doc:
                setattr(self, k, float(doc[k]))
        if "silent" in doc:
            self.silent = bool(doc["silent"])

    def counters(self) -> dict:
        return {k: getattr(self, k) for k in ("loss", "dup", "reorder", "silent", "rx", "tx", "lost",
                                              "duplicated", "reordered", "silenced", "absorbed", "tx_errors")}


def _digest(f) -> str:
    return f"{f.msgid}:{hashlib.blake2b(f.raw, digest_size=8).hexdigest()}"


class Relay:
    def __init__(self, listen: tuple, to: tuple, seed: int, account: bool, absorb: bool,
                 dump: Optional[str]):
        from mavguard.protocol.frames import Frame, split

        self._Frame, self._split = Frame, split
        self.to = to
        self.rng = random.Random(seed)
        self.account, self.absorb, self.dump = account, absorb, dump
        self.a = self._sock(listen)
        self.b = self._sock(("127.0.0.1", 0))
        self.ctl = self._sock(("127.0.0.1", 0))
        self.a_peer: Optional[tuple] = None
        self.a_peers = 0
        self.dirs = {"a2b": _Direction(), "b2a": _Direction()}
        self.held: list = []
        self._n = 0
        self.passed: dict = {"a2b": [], "b2a": []}  # [monotonic time, "msgid:digest"] of the valid
        # frames passed on (a2b) / received from the guard (b2a)
        self.fuzz: Optional[dict] = None
        self.stop_reason: Optional[str] = None

    @staticmethod
    def _sock(addr):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        for opt in (socket.SO_RCVBUF, socket.SO_SNDBUF):
            try:
                s.setsockopt(socket.SOL_SOCKET, opt, 4 * 1024 * 1024)
            except OSError:
                pass
        s.bind(addr)
        s.setblocking(False)
        return s

    # -- forwarding ------------------------------------------------------------------
    def _out(self, direction: str, data: bytes) -> None:
        d = self.dirs[direction]
        try:
            if direction == "a2b":
                self.b.sendto(data, self.to)
            elif self.a_peer is not None:
                self.a.sendto(data, self.a_peer)
            else:
                d.tx_errors += 1
                return
            d.tx += 1
        except OSError:
            d.tx_errors += 1

    def _genuine(self, data: bytes) -> list:
        """The valid frames of ``data`` that are not the fuzz's."""
        Frame = self._Frame
        return [it for it in self._split(data) if type(it) is Frame and it.sysid not in FUZZ_SYSIDS]

    def handle(self, direction: str, data: bytes, now: float) -> None:
        d = self.dirs[direction]
        d.rx += 1
        if direction == "b2a" and (self.account or self.absorb):
            frames = self._genuine(data)
            if self.account:
                self.passed["b2a"].extend([now, _digest(f)] for f in frames)
            if self.absorb and not frames:
                d.absorbed += 1
                return
        if d.silent:
            d.silenced += 1
            return
        rng = self.rng
        if d.loss and rng.random() < d.loss:
            d.lost += 1
            return
        if direction == "a2b" and self.account:
            self.passed["a2b"].extend([now, _digest(f)] for f in self._genuine(data))
        if d.reorder and rng.random() < d.reorder:
            d.reordered += 1
            self._n += 1
            heapq.heappush(self.held, (now + rng.uniform(0.005, 0.040), self._n, direction, data))
        else:
            self._out(direction, data)
        if d.dup and rng.random() < d.dup:
            d.duplicated += 1
            self._out(direction, data)

    def _release(self, now: float) -> None:
        held = self.held
        while held and held[0][0] <= now:
            _, _, direction, data = heapq.heappop(held)
            self._out(direction, data)

    # -- control ----------------------------------------------------------------------
    def counters(self) -> dict:
        doc = {"a2b": self.dirs["a2b"].counters(), "b2a": self.dirs["b2a"].counters(),
               "a_peer": None if self.a_peer is None else "%s:%d" % self.a_peer, "a_peers": self.a_peers,
               "held": len(self.held)}
        if self.fuzz is not None:
            doc["fuzz"] = {k: v for k, v in self.fuzz.items() if k != "pid"}
        return doc

    def _control(self, data: bytes, addr) -> None:
        try:
            req = json.loads(data)
            if "set" in req:
                for direction, doc in req["set"].items():
                    self.dirs[direction].set(doc)
            if "fuzz" in req:
                self._start_fuzz(req["fuzz"])
            reply = {"ok": True, **self.counters()}
        except Exception as exc:  # noqa: BLE001 - the test is told
            reply = {"ok": False, "error": repr(exc)}
        try:
            self.ctl.sendto(json.dumps(reply).encode(), addr)
        except OSError:
            pass

    def _start_fuzz(self, spec: dict) -> None:
        if self.fuzz is not None and self.fuzz.get("state") == "running":
            raise RuntimeError("a fuzz run is under way")
        out = spec["out"]
        pid = os.fork()
        if pid == 0:  # the child: send from the b socket, report to ``out``, exit
            code = 0
            try:
                signal.signal(signal.SIGTERM, signal.SIG_DFL)
                # the fuzzer is the attacker, not the world the guard sits in: normal priority
                # (a real-time relay's child would inherit SCHED_RR and starve the flight)
                try:
                    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
                except (AttributeError, OSError):
                    pass
                doc = run_fuzz(self.b, self.to, int(spec["n"]), int(spec["seed"]), spec.get("side", "gcs"),
                               spec.get("watch", ()), int(spec.get("queue_limit", 64 * 1024)),
                               float(spec.get("max_seconds", 600.0)))
                Path(out + ".tmp").write_text(json.dumps(doc))
                os.replace(out + ".tmp", out)
            except BaseException as exc:  # noqa: BLE001
                try:
                    Path(out).write_text(json.dumps({"error": repr(exc)}))
                except OSError:
                    pass
                code = 1
            os._exit(code)
        self.fuzz = {"state": "running", "pid": pid, "out": out}

    def _reap(self) -> None:
        f = self.fuzz
        if f is None or f["state"] != "running":
            return
        try:
            pid, status = os.waitpid(f["pid"], os.WNOHANG)
        except ChildProcessError:
            pid, status = f["pid"], 0
        if pid == 0:
            return
        f["state"] = "done"
        f["status"] = status
        try:
            f["result"] = json.loads(Path(f["out"]).read_text())
        except (OSError, ValueError) as exc:
            f["result"] = {"error": repr(exc)}

    # -- the loop ----------------------------------------------------------------------
    def run(self, duration: float) -> None:
        end = time.monotonic() + duration
        a, b, ctl = self.a, self.b, self.ctl
        fds = [a, b, ctl]
        while self.stop_reason is None:
            now = time.monotonic()
            if now >= end:
                self.stop_reason = "duration"
                break
            timeout = 0.05
            if self.held:
                timeout = max(0.0, min(timeout, self.held[0][0] - now))
            try:
                ready, _, _ = select.select(fds, (), (), timeout)
            except InterruptedError:
                continue
            now = time.monotonic()
            for s in ready:
                for _ in range(256):
                    try:
                        data, addr = s.recvfrom(65535)
                    except (BlockingIOError, InterruptedError):
                        break
                    except ConnectionRefusedError:  # ICMP from a send to a peer that is down
                        continue
                    except OSError:
                        break
                    if s is a:
                        if addr != self.a_peer:
                            self.a_peer = addr
                            self.a_peers += 1
                        self.handle("a2b", data, now)
                    elif s is b:
                        if addr == self.to:
                            self.handle("b2a", data, now)
                    else:
                        self._control(data, addr)
            self._release(time.monotonic())
            self._reap()
        if self.fuzz is not None and self.fuzz.get("state") == "running":
            try:
                os.kill(self.fuzz["pid"], signal.SIGKILL)
                os.waitpid(self.fuzz["pid"], 0)
            except OSError:
                pass
        if self.dump:
            Path(self.dump).write_text(json.dumps(self.passed))


def run_fuzz(sock, to: tuple, n: int, seed: int, side: str, watch: Sequence[int], queue_limit: int,
             max_seconds: float) -> dict:
    """Send ``n`` fuzz datagrams on ``sock`` to ``to``, pacing on the receive queues of
    ``watch`` (ports): while one holds more than ``queue_limit`` bytes, wait.  So the
    kernel never drops a datagram (every loss would be the guard's doing), and the
    telemetry never queues behind more than ``queue_limit`` of fuzz: 256 KB is ~500
    fuzz datagrams, ~0.13 s of the guard's work, which alone bunches the GCS's samples
    below 45 in a second; 64 KB (the default) is ~30 ms."""
    counts: dict = {}
    sent = waits = errors = 0
    max_q = 0
    t0 = time.monotonic()
    deadline = t0 + max_seconds
    watch = list(watch)
    sendto = sock.sendto
    for i, data in enumerate(fuzz_datagrams(n, seed, side, counts)):
        if watch and i % 16 == 0:
            while True:
                q = udp_queues(watch)
                worst = max((v[0] for v in q.values()), default=0)
                max_q = max(max_q, worst)
                if worst <= queue_limit or time.monotonic() > deadline:
                    break
                waits += 1
                time.sleep(0.0005)
        if time.monotonic() > deadline:
            break
        while True:
            try:
                sendto(data, to)
                sent += 1
                break
            except BlockingIOError:  # our own send buffer is full: wait for the kernel
                select.select((), (sock,), (), 0.01)
            except OSError:
                errors += 1
                break
    wall = time.monotonic() - t0
    return {"sent": sent, "errors": errors, "seconds": round(wall, 3),
            "per_second": round(sent / wall, 1) if wall > 0 else None, "waits": waits,
            "max_rx_queue": max_q, "kinds": counts, "side": side, "seed": seed}


def relay_main(argv: Sequence[str]) -> int:
    p = argparse.ArgumentParser(prog="mavguard-fault-relay")
    p.add_argument("command", choices=("relay",))
    p.add_argument("--listen", default="127.0.0.1:0", help="HOST:PORT the client sends to (a)")
    p.add_argument("--to", required=True, help="HOST:PORT of the guard (b sends there)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--account", action="store_true")
    p.add_argument("--absorb", action="store_true")
    p.add_argument("--dump", default=None)
    p.add_argument("--duration", type=float, default=DEFAULT_DURATION)
    args = p.parse_args(argv)
    lh, lp = args.listen.rsplit(":", 1)
    th, tp = args.to.rsplit(":", 1)
    relay = Relay((lh, int(lp)), (th, int(tp)), args.seed, args.account, args.absorb, args.dump)

    def on_signal(signum, _frame):
        relay.stop_reason = "signal " + signal.Signals(signum).name

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    print(json.dumps({"event": "ready", "program": "fault-relay", "pid": os.getpid(),
                      "listen": "udpin:127.0.0.1:%d" % relay.a.getsockname()[1],
                      "b_port": relay.b.getsockname()[1], "control": relay.ctl.getsockname()[1],
                      "to": args.to}), flush=True)
    relay.run(args.duration)
    print(json.dumps({"event": "stopped", "program": "fault-relay", "reason": relay.stop_reason,
                      "counters": relay.counters()}), flush=True)
    return 0


class RelayProcess(SitlProcess):
    """The relay (module docstring): ``client_url`` is where the client sends; ``b_port``
    the relay's address as the guard sees it; ``control(doc)`` sets faults or starts a
    fuzz run and returns the counters."""

    program = "fault relay"
    listen = "listen"

    @property
    def b_port(self) -> int:
        return int(self.ready["b_port"])

    def control(self, doc: Optional[dict] = None, timeout: float = 2.0) -> dict:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.settimeout(timeout / 4)
            payload = json.dumps(doc or {}).encode()
            for _ in range(4):  # a lost datagram is asked again; a fuzz start is refused twice
                s.sendto(payload, ("127.0.0.1", int(self.ready["control"])))
                try:
                    reply, _ = s.recvfrom(65535)
                except socket.timeout:
                    continue
                rep = json.loads(reply)
                if not rep.get("ok"):
                    raise RuntimeError(f"relay refused {doc}: {rep.get('error')}")
                return rep
        finally:
            s.close()
        raise RuntimeError(f"the relay did not answer {doc} in {timeout:g} s")

    def faults(self, **directions) -> dict:
        """``faults(a2b={"loss": 0.2, ...}, b2a={"silent": True})``."""
        return self.control({"set": directions})


def start_relay(to_port: int, *, listen_port: int = 0, seed: int = 0, account: bool = False,
                absorb: bool = False, dump: Optional[Path] = None, realtime: Optional[int] = REALTIME,
                duration: float = DEFAULT_DURATION) -> RelayProcess:
    argv = [sys.executable, "-c", _MAIN, "relay", "--listen", f"127.0.0.1:{listen_port}",
            "--to", f"127.0.0.1:{to_port}", "--seed", str(seed), "--duration", repr(float(duration))]
    if account:
        argv.append("--account")
    if absorb:
        argv.append("--absorb")
    if dump is not None:
        argv += ["--dump", str(dump)]
    return RelayProcess(argv, 20.0, realtime)


# --------------------------------------------------------------------------------------
# a GCS whose clock runs on through a vehicle reboot
# --------------------------------------------------------------------------------------

from .gcs import ScriptedGcs, _Clock  # noqa: E402


class MissionClock(_Clock):
    """The scripted GCS's vehicle clock, made continuous across a vehicle reboot: after
    time_boot_ms went back, ``now`` goes on from where it was (the flight's time), and
    ``reboots`` holds (wall, offset) so the samples can be put on that time too."""

    def __init__(self, speed_hint: float):
        super().__init__(speed_hint)
        self.offset = 0.0
        self.reboots: list = []

    def update(self, t: float, wall: float) -> None:
        if self.t is not None and t < self.t - 0.5:  # the vehicle rebooted
            mission = self.now(wall)
            self.offset = mission - t
            self.reboots.append((wall, self.offset))
            self.t, self.wall, self._first = t, wall, (wall, t)
            return
        super().update(t, wall)

    def now(self, wall: float) -> Optional[float]:
        base = super().now(wall)
        return None if base is None else base + self.offset


class FaultGcs(ScriptedGcs):
    """``ScriptedGcs`` with the ``MissionClock``; ``hook(t)`` is called on every turn of
    the flight loop with the flight's time (faults are triggered from it); a true return
    ends the flight."""

    def __init__(self, url: str, **kw):
        super().__init__(url, **kw)
        self.clock = MissionClock(self.clock.speed)

    def fly_with(self, trajectory: Callable, t_end: float, hook: Callable[[float], None],
                 realtime: Optional[int] = REALTIME, **kw):
        """``fly`` with the hook; at ``realtime`` priority where the system allows it, as
        ``mavguard.testing.fly_scenario`` flies (the GCS is part of the world under test)."""
        from . import sched

        def stop() -> bool:
            t = self.clock.now(time.monotonic())
            return bool(hook(t)) if t is not None else False

        rt = realtime is not None and sched.realtime(realtime) is None
        try:
            return self.fly(trajectory, t_end, stop=stop, **kw)
        finally:
            if rt:
                sched.normal()


def mission_samples(samples: list, clock: MissionClock) -> list:
    """The GCS's samples (t, p, v, wall) on the flight's time (a reboot's offset added)."""
    out = []
    reboots = list(clock.reboots)
    offset, prev = 0.0, None
    for s in samples:
        t = s[0]
        if prev is not None and t < prev - 0.5 and reboots:
            offset = reboots.pop(0)[1]
        prev = t
        out.append((t + offset, *s[1:]))
    return out


def telemetry_rate_min(samples: list, w0: float, w1: float, window: float = 1.0) -> Optional[float]:
    """The lowest LOCAL_POSITION_NED rate the GCS received [Hz] over any ``window`` of wall
    time (sliding by a tenth of it) between wall times ``w0`` and ``w1``."""
    walls = sorted(s[3] for s in samples if w0 <= s[3] <= w1)
    if w1 - w0 < window:
        return None
    import bisect

    lo, k, n = math.inf, 0, int((w1 - w0 - window) / (window / 10)) + 1
    for k in range(n):
        a = w0 + k * window / 10
        c = bisect.bisect_left(walls, a + window) - bisect.bisect_left(walls, a)
        lo = min(lo, c / window)
    return lo


# --------------------------------------------------------------------------------------
# the recordings read back
# --------------------------------------------------------------------------------------

def check_recordings(mcap_path: Path, tlog_path: Path, summary: dict) -> dict:
    """Read the guard's MCAP (the mcap library, and mavguard's reader) and tlog (mavguard's
    reader and pymavlink) back; AssertionError if one does not read to its end or its
    counts differ from what the guard's summary says it wrote.  Returns the figures.

    pymavlink's tlog reader (``mavutil.mavlogfile``) starts each record by reading
    ``bytes_needed()`` bytes, 12 after a MAVLink 2 frame: a MAVLink 1 frame shorter than
    that (payload under 4 bytes: a MAVLink 1 PARAM_REQUEST_LIST, or the fuzz's
    valid-by-chance frames of unknown ids) takes the first byte of the next record's
    timestamp with it and pymavlink loses its place for a record or more.  The guard
    writes those frames as they were flown, so pymavlink reads here a copy without them
    (``short_v1_frames`` counts them): every other record must read, no BAD_DATA."""
    from mcap.reader import make_reader
    from pymavlink import mavutil

    from mavguard.recording import iter_mcap_records
    from mavguard.recording.tlog import iter_tlog

    rec = summary["recording"]
    records = short = 0
    for _, fr in iter_tlog(tlog_path):  # streamed: a 10^6-datagram fuzz records ~10^7 frames
        records += 1
        short += fr[0] == 0xFE and len(fr) < 12
    assert records == rec["tlog"]["records"], (records, rec["tlog"])
    path = Path(tlog_path)
    if short:
        path = path.with_suffix(".without-short-v1.tlog")
        pack = struct.Struct(">Q").pack
        with open(path, "wb") as f:
            for t, fr in iter_tlog(tlog_path):
                if not (fr[0] == 0xFE and len(fr) < 12):
                    f.write(pack(t) + bytes(fr))
    conn = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    n = 0
    try:
        while True:
            m = conn.recv_match()
            if m is None:
                break
            assert m.get_type() != "BAD_DATA", f"pymavlink could not read record {n} of {path}"
            n += 1
    finally:
        conn.close()
    assert n == records - short, (n, records, short)
    with open(mcap_path, "rb") as f:
        reader = make_reader(f)
        total = sum(1 for _ in reader.iter_messages())
        stats = reader.get_summary().statistics
    assert total == stats.message_count == rec["mcap"]["messages"], (total, stats.message_count, rec["mcap"])
    json_records = sum(1 for _ in iter_mcap_records(mcap_path))
    return {"tlog_records": records, "mcap_messages": total, "mcap_json_records": json_records,
            "short_v1_frames": short}


# --------------------------------------------------------------------------------------
# the stack: GCS -> [relay] -> guard -> relay -> vehicle, and the flight
# --------------------------------------------------------------------------------------

def circle_scenario(work: Path, duration: float) -> Path:
    """The paper's circle (paper-bias's trajectory and vehicle) with no attack and no
    disturbance: every attack or AUD flag on it is a false alarm."""
    import tomllib

    from sitl_mock.scenario import find_scenario

    from .testing import toml_dumps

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
        from .testing import start_guard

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
    from .gcs import LeadIn
    from .testing import default_t0, guard_config_for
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


# --------------------------------------------------------------------------------------
# fuzz during a flight
# --------------------------------------------------------------------------------------

def _quiet(relay: RelayProcess, key: str, quiet: float = 0.3, timeout: float = 5.0) -> None:
    """Wait (bounded) until the relay's ``key`` direction has received nothing for ``quiet`` s."""
    deadline = time.monotonic() + timeout
    last, since = None, time.monotonic()
    while time.monotonic() < deadline:
        n = relay.control()[key]["rx"]
        if n != last:
            last, since = n, time.monotonic()
        elif time.monotonic() - since >= quiet:
            return
        time.sleep(0.05)


def _missing(sent: list, got: list, after: float = -math.inf) -> list:
    """The frames of ``sent`` ([t, "msgid:digest"]) from ``after`` on that are not in ``got``."""
    from collections import Counter

    have = Counter(d for _, d in got)
    out = []
    for t, d in sent:
        if t < after:
            continue
        if have[d] > 0:
            have[d] -= 1
        else:
            out.append([round(t - after, 3), d])
    return out


def _delay_spread(samples: list, w0, w1, speed: float) -> Optional[float]:
    """max - min of (receive wall - vehicle time / speed) over the samples received during
    the fuzz: how much later than the earliest one the latest sample arrived [s]."""
    if w1 is None:
        return None
    d = [s[3] - s[0] / speed for s in samples if w0 <= s[3] <= w1]
    return round(max(d) - min(d), 4) if d else None


def fuzz_flight(work: Path, n: int, seed: int = 1, *, mode: str = "compensate", record: bool = True,
                readback: bool = True,
                queue_limit: int = 64 * 1024, max_seconds: float = 600.0, speed: float = 1.0,
                log: Callable[[str], None] = lambda s: None) -> dict:
    """The paper's circle through GCS -> relay -> guard -> relay -> vehicle while each
    relay sends ``n`` fuzz datagrams (``fuzz_datagrams``, seeds ``seed`` and ``seed`` + 1)
    into the guard from the guard's trusted peer on its side.  Returns the figures: the
    fuzz rates, the GCS's lowest telemetry rate during the fuzz (1 s windows), the trusted
    frames each way and how many of them did not arrive, the guard's health and the
    kernel's drops on every socket of the path."""
    work = Path(work)
    st = start_fault_stack(work, speed=speed, mode=mode, duration=max_seconds + 60.0, gcs_relay=True,
                           account=True, absorb=True, seed=seed, record=record)
    out: dict = {"n_per_side": n, "seed": seed, "mode": mode, "record": record}
    g = st.guard
    ports = [g.port, g.vehicle_port, st.relay.port, st.relay.b_port, st.gcs_relay.port, st.gcs_relay.b_port]
    state = {"started": None, "done": None, "next_poll": 0.0, "results": {}}
    relays = {"gcs": st.gcs_relay, "vehicle": st.relay}

    def hook(t: float) -> bool:
        now = time.monotonic()
        if state["started"] is None and t >= st.t0 + 1.0:
            for k, (side, r) in enumerate(relays.items()):
                r.control({"fuzz": {"n": n, "seed": seed + k, "side": side, "watch": ports,
                                    "queue_limit": queue_limit, "max_seconds": max_seconds,
                                    "out": str(work / f"fuzz-{side}.json")}})
            state["started"] = now
            state["t_started"] = t
            log(f"fuzz started at flight time {t:.2f} s: {n} datagrams into each side")
        elif state["started"] is not None and state["done"] is None and now >= state["next_poll"]:
            state["next_poll"] = now + 0.5
            for side, r in relays.items():
                f = r.control().get("fuzz", {})
                if f.get("state") == "done":
                    state["results"][side] = f
            if len(state["results"]) == 2:
                state["done"] = now
                state["t_done"] = t
                log(f"fuzz done after {now - state['started']:.1f} s wall")
        return state["done"] is not None and now - state["done"] >= 2.0

    gcs = FaultGcs(st.gcs_url, speed_hint=speed)
    try:
        try:
            flight = gcs.fly_with(st.lead_in.at, st.t0 + max_seconds + 30.0, hook,
                                  timeout=max_seconds + 120.0)
        finally:
            gcs.close()
        queues_end = udp_queues(ports)
        guard_alive = st.guard.alive()
        # the tail: nothing more from the vehicle, then let what is on its way arrive
        _quiet(st.relay, "b2a")
        st.vehicle_finals.append(st.vehicle.stop())
        st.vehicle = None
        _quiet(st.gcs_relay, "b2a")
        queues_end = udp_queues(ports) or queues_end
    finally:
        final = st.stop()
    summary = final["guards"][0] if final["guards"] else None
    dumps = {side: json.loads((work / f"relay-{side}.json").read_text()) for side in ("gcs", "vehicle")}
    gcs_sent, veh_got = dumps["gcs"]["a2b"], dumps["vehicle"]["b2a"]
    veh_sent, gcs_got = dumps["vehicle"]["a2b"], dumps["gcs"]["b2a"]
    # the vehicle talks before the GCS does: until the guard has a GCS it has nowhere to send
    gcs_known = gcs_sent[0][0] + 0.1 if gcs_sent else math.inf
    miss_up, miss_down = _missing(gcs_sent, veh_got), _missing(veh_sent, gcs_got, gcs_known)
    samples = flight.samples
    w0, w1 = state["started"], state["done"]
    fz = {side: r.get("result", {}) for side, r in state["results"].items()}
    g = st.guards[0][0]
    out.update({
        "fuzz": fz,
        "fuzz_wall_s": None if w1 is None else round(w1 - w0, 2),
        "telemetry_hz_min": None if w1 is None else telemetry_rate_min(samples, w0, w1),
        "telemetry_samples_during": None if w1 is None else sum(1 for s in samples if w0 <= s[3] <= w1),
        "trusted_frames": {"gcs_to_vehicle": len(gcs_sent),
                           "vehicle_to_gcs": sum(1 for t, _ in veh_sent if t >= gcs_known)},
        "trusted_frames_during_fuzz": {"gcs_to_vehicle": sum(1 for t, _ in gcs_sent if w0 <= t <= (w1 or w0)),
                                       "vehicle_to_gcs": sum(1 for t, _ in veh_sent if w0 <= t <= (w1 or w0))},
        "missing": {"gcs_to_vehicle": len(miss_up), "vehicle_to_gcs": len(miss_down)},
        "missing_frames": {"gcs_to_vehicle": miss_up[:20], "vehicle_to_gcs": miss_down[:20]},
        "guard_alive_at_end": guard_alive,
        "guard_returncode": g.proc.returncode,
        "guard_traceback": "Traceback" in g.stderr_text(),
        "stage_errors": None if summary is None else summary["guard"]["stage_errors"],
        "guard_health": None if summary is None else {k: v for k, v in summary["guard"].items()
                                                      if not isinstance(v, (dict, list))},
        "telemetry_delay_spread_s": _delay_spread(samples, w0, w1, speed),
        "flags": None if summary is None else summary["flags"],
        "kernel_drops": {p: q[1] for p, q in queues_end.items()},
        "guard_frames": None if summary is None else {k: v for k, v in summary["frames"].items()
                                                      if not isinstance(v, dict)},
        "link_dropped": None if summary is None else summary.get("link", {}).get("dropped"),
        "relays": {k: final.get(k, {}).get("counters") if final.get(k) else None for k in ("relay", "gcs_relay")},
    })
    if record and summary is not None:
        mcap, tlog = st.guards[0][1], st.guards[0][2]
        out["recording_sizes"] = {"mcap_bytes": mcap.stat().st_size, "tlog_bytes": tlog.stat().st_size,
                                  "mcap_messages": summary["recording"]["mcap"]["messages"],
                                  "tlog_records": summary["recording"]["tlog"]["records"]}
        if readback:
            out["recordings"] = check_recordings(mcap, tlog, summary)
    out["_stack"] = st
    out["_samples"] = samples
    return out


def check_fuzz(res: dict) -> None:
    """The fuzz's acceptance (tests/proxy/test_fuzz_flight.py and bench/fuzz.py): every
    datagram sent, no crash, the GCS's telemetry >= 45 Hz in every second of the fuzz,
    every valid frame of the trusted peers forwarded, no kernel drop, no flag."""
    n = res["n_per_side"]
    for side in ("gcs", "vehicle"):
        f = res["fuzz"].get(side, {})
        assert f.get("sent") == n and f.get("errors") == 0, (side, f)
    assert res["guard_alive_at_end"] and res["guard_returncode"] == 0 and not res["guard_traceback"]
    assert res["stage_errors"] == 0
    assert res["telemetry_hz_min"] is not None and res["telemetry_hz_min"] >= 45.0, res["telemetry_hz_min"]
    assert res["missing"] == {"gcs_to_vehicle": 0, "vehicle_to_gcs": 0}, res["missing_frames"]
    assert min(res["trusted_frames_during_fuzz"].values()) > 100, res["trusted_frames_during_fuzz"]
    assert not any(res["kernel_drops"].values()), res["kernel_drops"]
    assert [f for f in res["flags"] if f["flag"] != 0] == [], res["flags"]


if __name__ == "__main__":
    sys.exit(relay_main(sys.argv[1:]))
