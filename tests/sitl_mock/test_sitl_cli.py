"""sitl-mock's command line: every option explained, user mistakes give one line and exit 2,
link URLs parse like pymavlink's."""

import argparse
import json
import socket
import subprocess
import sys

import pytest

from sitl_mock.cli import build_parser
from sitl_mock.links import LinkError, open_link, parse_link


def run(*args, timeout=30):
    return subprocess.run([sys.executable, "-m", "sitl_mock", *args], capture_output=True, text=True,
                          timeout=timeout)


def subparsers():
    parser = build_parser()
    (sub,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    return sub.choices


@pytest.mark.parametrize("program", ["vehicle", "attacker"])
def test_help_explains_every_option(program):
    p = subparsers()[program]
    text = p.format_help()  # what `sitl-mock PROGRAM --help` prints, without starting it
    for action in p._actions:
        if action.help == argparse.SUPPRESS:
            continue
        assert action.help and len(action.help) > 10, action.option_strings
        for opt in action.option_strings:
            assert opt in text, opt
    assert "NED" in text


@pytest.mark.slow  # runs the program
@pytest.mark.parametrize("args, fragment", [
    (["vehicle", "--link", "tcp:127.0.0.1:5760"], "scheme must be one of udpin, udpout"),
    (["vehicle", "--link", "udpin:127.0.0.1:notaport"], "not a number"),
    (["vehicle", "--scenario", "no-such-scenario"], "no scenario named"),
    (["vehicle", "--param", "NOPE=1"], "unknown parameter"),
    (["vehicle", "--speed", "0"], "--speed"),
    (["vehicle", "--initial-position", "1,2"], "three"),
    (["vehicle", "--mode", "acro-nonsense"], "unknown initial mode"),
    (["vehicle", "--signing-key", "abcd"], "signing key"),
    (["attacker", "--downstream", "udpout:127.0.0.1:0"], "needs the peer's port"),
    (["attacker", "--downstream", "udpout:127.0.0.1:9", "--attack", "bias", "--magnitude", "1,0,0"],
     "do not apply"),
    (["attacker", "--downstream", "udpout:127.0.0.1:9", "--attack", "bias", "--varpi", "-1,0,0"], "varpi"),
    (["attacker"], "--downstream"),
])
def test_user_mistakes_give_one_line_and_status_2(args, fragment):
    r = run(*args)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("sitl-mock "), r.stderr
    assert fragment in lines[0]
    assert "Traceback" not in r.stderr and r.stdout == ""


@pytest.mark.slow  # runs the program on a socket
def test_port_in_use_is_a_user_error():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    try:
        r = run("vehicle", "--link", f"udpin:127.0.0.1:{port}", "--duration", "1")
        assert r.returncode == 2
        assert r.stderr.strip() == f"sitl-mock vehicle: error: cannot open udpin:127.0.0.1:{port}: " \
                                   f"port {port} is already in use"
    finally:
        s.close()


@pytest.mark.slow  # runs the program on a socket
def test_duration_is_vehicle_time_and_ready_then_stopped_lines():
    r = run("vehicle", "--link", "udpin:127.0.0.1:0", "--speed", "20", "--duration", "2")
    assert r.returncode == 0, r.stderr
    ready, stopped = (json.loads(line) for line in r.stdout.splitlines())
    assert ready["event"] == "ready" and ready["link"].startswith("udpin:127.0.0.1:")
    assert int(ready["link"].rsplit(":", 1)[1]) > 0
    assert stopped["event"] == "stopped" and stopped["reason"] == "duration"
    assert stopped["vehicle_time"] == pytest.approx(2.0)


def test_parse_link_forms():
    assert parse_link("udpin:0.0.0.0:14540").url == "udpin:0.0.0.0:14540"
    assert parse_link("udpout:localhost:14550").port == 14550
    for bad in ("udp:1.2.3.4:5", "udpin:1.2.3.4", "udpin::5", "udpin:h:70000", "udpout:h:0", 42):
        with pytest.raises(LinkError):
            parse_link(bad)


@pytest.mark.slow  # two UDP sockets
def test_ephemeral_udpin_reports_its_port_and_answers_peers():
    a = open_link("udpin:127.0.0.1:0")
    b = open_link(f"udpout:127.0.0.1:{a.local_address[1]}")
    try:
        assert a.url == f"udpin:127.0.0.1:{a.local_address[1]}"
        assert a.peers == []
        b.send(b"hello")
        import select
        select.select([a.fileno()], [], [], 2.0)
        (data, addr), = a.recv()
        assert data == b"hello"
        a.learn(addr)
        a.send(b"back")
        select.select([b.fileno()], [], [], 2.0)
        assert [d for d, _ in b.recv()] == [b"back"]
    finally:
        a.close()
        b.close()


@pytest.mark.slow  # runs the program on a socket
def test_scenario_airborne_start_is_pd0_in_ned_and_aud_noise_come_from_it():
    r = run("vehicle", "--link", "udpin:127.0.0.1:0", "--scenario", "paper-bias", "--airborne",
            "--speed", "20", "--duration", "1")
    assert r.returncode == 0, r.stderr
    ready, stopped = (json.loads(line) for line in r.stdout.splitlines())
    # paper: p_d(0) = [0.75 sin 0, 0.75 cos 0, 1] (ENU) = (0.75, 0, -1) NED
    assert ready["position"] == pytest.approx([0.75, 0.0, -1.0])
    assert ready["airborne"] and ready["plant"] == "rigid-body"
    assert stopped["position"] == pytest.approx([0.75, 0.0, -1.0], abs=1e-6)  # no AUD before 15 s
