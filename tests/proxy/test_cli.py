"""``mavguard proxy`` as a program: ready line, user mistakes, signals, files valid after a stop."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time

import pytest
from mcap.reader import make_reader

from mavguard.protocol import Frame, decode, split
from mavguard.recording import iter_tlog
from mavguard.testing import guard_argv
from sitl_mock.testing import wait_until

from .helpers import attitude, heartbeat, lpn, setpoint

pytestmark = pytest.mark.slow  # every test runs the program, most over sockets

MAIN = [sys.executable, "-c", "import sys; from mavguard.cli import main; sys.exit(main(sys.argv[1:]))"]


def run(*args, timeout=30):
    return subprocess.run(MAIN + list(args), capture_output=True, text=True, timeout=timeout)


@pytest.mark.parametrize("args, what", [
    (["--gcs", "udpbcast:127.0.0.1:5760", "--vehicle", "udpout:127.0.0.1:14540"], "scheme must be one of"),
    (["--gcs", "udpin:127.0.0.1:0", "--vehicle", "serial:/dev/no-such-tty:57600"], "cannot open serial"),
    (["--gcs", "udpin:127.0.0.1:0", "--vehicle", "udpout:127.0.0.1:1", "--signing-key-file", "/no/key"],
     "does not exist"),
    (["--gcs", "udpin:127.0.0.1", "--vehicle", "udpout:127.0.0.1:14540"], "expected udpin:HOST:PORT"),
    (["--gcs", "udpin:127.0.0.1:0", "--vehicle", "udpout:127.0.0.1:0"], "needs the peer's port"),
    (["--gcs", "udpin:127.0.0.1:0", "--vehicle", "udpout:no.such.host.invalid:1"], "cannot resolve"),
    (["--gcs", "udpin:10.255.255.1:0", "--vehicle", "udpout:127.0.0.1:1"], "not an address of this machine"),
    (["--gcs", "udpin:127.0.0.1:0", "--vehicle", "udpout:127.0.0.1:1", "--config", "/nonexistent.toml"],
     "does not exist"),
    (["--gcs", "udpin:127.0.0.1:0", "--vehicle", "udpout:127.0.0.1:1", "--gains", "/nonexistent.json"],
     "gains file '/nonexistent.json' does not exist"),
    (["--gcs", "udpin:127.0.0.1:0", "--vehicle", "udpout:127.0.0.1:1", "--signing-key", "abc"], "64 hex"),
    (["--gcs", "udpin:127.0.0.1:0", "--vehicle", "udpout:127.0.0.1:1", "--record", "/no/such/dir/x.mcap"],
     "does not exist"),
])
def test_user_mistakes_are_one_line_and_exit_2(args, what):
    r = run("proxy", *args)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("mavguard: error: "), r.stderr
    assert what in lines[0]
    assert r.stdout == ""


def test_bad_config_key_is_a_user_mistake(tmp_path):
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[compensation]\nmod = 'ismsc'\n")
    r = run("proxy", "--gcs", "udpin:127.0.0.1:0", "--vehicle", "udpout:127.0.0.1:1", "--config", str(cfg))
    assert r.returncode == 2 and "unknown key(s) in [compensation]: mod" in r.stderr
    assert "Traceback" not in r.stderr


def test_port_in_use():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    try:
        r = run("proxy", "--gcs", f"udpin:127.0.0.1:{s.getsockname()[1]}", "--vehicle", "udpout:127.0.0.1:1")
    finally:
        s.close()
    assert r.returncode == 2 and "already in use" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def _start(tmp_path, *extra):
    veh = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    veh.bind(("127.0.0.1", 0))
    veh.settimeout(2.0)
    argv = guard_argv(f"udpout:127.0.0.1:{veh.getsockname()[1]}", record=tmp_path / "s.mcap",
                      tlog=tmp_path / "s.tlog", mode="compensate", status_interval=0.1,
                      extra_args=list(extra))
    p = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         start_new_session=True)
    ready = json.loads(p.stdout.readline())
    return p, ready, veh


def _frames(sock, into: list) -> list:
    """``into`` with the frames of every datagram that has reached ``sock`` since the last call."""
    sock.setblocking(False)
    while True:
        try:
            data = sock.recv(65535)
        except BlockingIOError:
            return into
        into.extend(f for f in split(data) if type(f) is Frame)


@pytest.mark.parametrize("sig, pipeline", [(signal.SIGINT, "inline"), (signal.SIGTERM, "thread")])
def test_signal_stops_cleanly_with_valid_recordings(tmp_path, sig, pipeline):
    p, ready, veh = _start(tmp_path, "--pipeline", pipeline)
    try:
        assert ready["event"] == "ready" and ready["program"] == "mavguard-proxy"
        assert ready["gcs"].startswith("udpin:127.0.0.1:") and not ready["gcs"].endswith(":0")
        assert ready["pid"] == p.pid and ready["mode"] == "compensate" and ready["delivery"] == "accel"
        assert ready["pipeline"] == pipeline
        gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        to_guard = ("127.0.0.1", int(ready["gcs"].rsplit(":", 1)[1]))
        gcs.sendto(setpoint(), to_guard)
        _, guard_addr = veh.recvfrom(65535)
        sent = 1
        veh.sendto(heartbeat(), guard_addr)
        for k in range(100):
            t = 1.0 + 0.02 * k
            veh.sendto(attitude(t), guard_addr)
            veh.sendto(lpn(t), guard_addr)
            gcs.sendto(setpoint(t=t, seq=k & 0xFF), to_guard)
            sent += 1
            time.sleep(0.002)  # the pace of the traffic (10x real time), not a wait
        # the signal lands once the guard has forwarded all of it, both ways
        want = {int((1.0 + 0.02 * k) * 1000) for k in range(100)}
        at_vehicle, at_gcs = [], []
        wait_until(lambda: want <= {decode(f).time_boot_ms for f in _frames(veh, at_vehicle) if f.msgid == 84}
                   and len([f for f in _frames(gcs, at_gcs) if f.sysid == 1 and f.msgid in (0, 30, 32)]) == 201,
                   15, what="the guard to forward every setpoint and every telemetry frame")
        os.kill(p.pid, sig)
        out, err = p.communicate(timeout=15)
    finally:
        if p.poll() is None:
            p.kill()
        veh.close()
    assert p.returncode == 0, err
    final = json.loads(out.strip().splitlines()[-1])
    assert final["event"] == "stopped" and final["reason"] == f"signal {sig.name}"
    assert final["frames"]["frames_gcs_to_vehicle"] == sent
    assert final["frames"]["frames_vehicle_to_gcs"] == 201
    assert final["vehicles"]["1"]["steps"] > 50
    # both files are complete: the tlog reads to its end, the MCAP has its summary
    records = list(iter_tlog(tmp_path / "s.tlog"))
    assert len(records) == final["recording"]["tlog"]["records"]
    with open(tmp_path / "s.mcap", "rb") as f:
        reader = make_reader(f)
        assert reader.get_summary() is not None
        n = sum(1 for _ in reader.iter_messages())
    assert n == final["recording"]["mcap"]["messages"]
    assert "mavguard: sys" not in out and "mavguard: sys 1" in err  # status lines go to stderr
    assert len(out.strip().splitlines()) == 1  # after the ready line: the stopped line only
    assert '"event": "rate_request"' in err  # structured log lines go to stderr
