"""The fault relay: an in-path UDP process between a client and the guard
(``python -m mavguard.testing_faults relay``; ``start_relay`` starts it)::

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
import os
import random
import select
import signal
import socket
import sys
import time
from pathlib import Path
from typing import Optional, Sequence

from sitl_mock.testing import DEFAULT_DURATION, REALTIME, SitlProcess

from .fuzz import FUZZ_SYSIDS, run_fuzz

__all__ = ["Relay", "RelayProcess", "relay_main", "start_relay"]

_MAIN = "import sys; from mavguard.faults.relay import relay_main; sys.exit(relay_main(sys.argv[1:]))"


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
