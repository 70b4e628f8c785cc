"""The forwarding contract, through the real daemon: byte-identical, in order, none lost,
both ways; unknown dialects and garbage pass; the recordings hold every frame.

    python -m pytest tests/proxy/test_forwarding.py -q -s     (prints the figures)
"""

from __future__ import annotations

import socket
import threading
import time

import pytest
from mcap.reader import make_reader

from mavguard.protocol import split
from mavguard.recording import iter_mcap_frames, iter_tlog
from sitl_mock.testing import wait_until

from .frames import random_frames
from .helpers import heartbeat

pytestmark = pytest.mark.slow

N = 10_000


class Peer:
    """A UDP end on the test side that records every datagram it receives, in order."""

    def __init__(self):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 * 1024 * 1024)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.2)
        self.port = self.sock.getsockname()[1]
        self.got: list[bytes] = []
        self.addr = None
        self._run = True
        self._t = threading.Thread(target=self._recv, daemon=True)
        self._t.start()

    def _recv(self):
        while self._run:
            try:
                data, addr = self.sock.recvfrom(65535)
            except socket.timeout:
                continue
            except OSError:
                return
            self.addr = addr
            self.got.append(data)

    def send_all(self, datagrams, to, burst=50, pause=0.001):
        for i, d in enumerate(datagrams):
            self.sock.sendto(d, to)
            if i % burst == burst - 1:
                time.sleep(pause)

    def close(self):
        """Stop receiving; what is left in the socket's buffer is received first (a guard
        that has been stopped sent everything it will send: the buffer holds the rest)."""
        self._run = False
        self._t.join(timeout=2)
        self.sock.setblocking(False)
        while True:
            try:
                self.got.append(self.sock.recv(65535))
            except BlockingIOError:
                break
        self.sock.close()


def _datagrams(frames, seed_shift=0):
    """Mostly one frame per datagram; every 10th datagram packs 3 frames (as MAVProxy may)."""
    out, i = [], 0
    while i < len(frames):
        k = 3 if (i // 3 + seed_shift) % 10 == 0 else 1
        out.append(b"".join(frames[i:i + k]))
        i += k
    return out


def test_ten_thousand_random_frames_each_way_byte_identical_in_order(mavguard_proxy, tmp_path):
    vehicle, gcs = Peer(), Peer()
    try:
        guard = mavguard_proxy(f"udpout:127.0.0.1:{vehicle.port}", mode="compensate",
                               record=tmp_path / "f.mcap", tlog=tmp_path / "f.tlog",
                               extra_args=["--no-rate-requests", "--no-statustext"])
        to_guard = ("127.0.0.1", guard.port)
        prime = heartbeat(autopilot=8, mav_type=6, sysid=255, compid=190)  # the GCS's heartbeat
        gcs.sock.sendto(prime, to_guard)
        wait_until(lambda: vehicle.addr is not None, 5, what="the guard to forward the first frame")
        up = _datagrams(random_frames(N, seed=1))
        down = _datagrams(random_frames(N, seed=2), 5)
        t0 = time.monotonic()
        a = threading.Thread(target=gcs.send_all, args=(up, to_guard))
        b = threading.Thread(target=vehicle.send_all, args=(down, vehicle.addr))
        a.start(), b.start()
        a.join(), b.join()
        wait_until(lambda: len(vehicle.got) >= len(up) + 1 and len(gcs.got) >= len(down), 20,
                   what="every datagram to arrive")
        wall = time.monotonic() - t0
        final = guard.stop()  # anything it sent after those is in the peers' buffers: close() reads it
    finally:
        vehicle.close()
        gcs.close()
    assert vehicle.got == [prime] + up  # byte-identical, in order, nothing lost, nothing added
    assert gcs.got == down
    fr = final["frames"]
    print(f"\n{N} frames each way ({len(up)} + {len(down)} datagrams) in {wall:.2f} s wall; "
          f"guard counters {fr['frames_gcs_to_vehicle']} / {fr['frames_vehicle_to_gcs']}, "
          f"estimator steps {sum(v['steps'] for v in final['vehicles'].values())}")
    assert fr["frames_gcs_to_vehicle"] == N + 1 and fr["frames_vehicle_to_gcs"] == N
    assert fr["garbage_bytes"] == 0 and fr["entries_dropped"] == 0

    # the tlog holds every frame, in order, with its link number (0: from the vehicle, 3: to it).
    # (Read with our reader: this flood mixes MAVLink 1 frames shorter than 12 bytes into v2
    # traffic, which pymavlink's tlog parser garbles -- docs/recording.md; the flight tests
    # open their tlogs with pymavlink.)
    seen = [(t_us & 3, frame) for t_us, frame in iter_tlog(tmp_path / "f.tlog")]
    want_up = [prime] + [f.raw for d in up for f in split(d)]
    want_down = [f.raw for d in down for f in split(d)]
    assert [b for link, b in seen if link == 3] == want_up
    assert [b for link, b in seen if link == 0] == want_down
    assert len(seen) == final["recording"]["tlog"]["records"] == 2 * N + 1

    # the MCAP: the mcap library reads it; messages = frames forwarded + decoded channel records
    with open(tmp_path / "f.mcap", "rb") as f:
        n_mcap = sum(1 for _ in make_reader(f).iter_messages())
    rec = final["recording"]["mcap"]
    raw = sum(v for k, v in rec["counts"].items() if k.startswith("/mavlink/"))
    decoded = sum(v for k, v in rec["counts"].items() if k.startswith("/guard/"))
    assert raw == fr["frames_gcs_to_vehicle"] + fr["frames_vehicle_to_gcs"] + fr["setpoints_rewritten"]
    assert n_mcap == raw + decoded == rec["messages"]
    frames_mcap = [(d, b) for _, d, b in iter_mcap_frames(tmp_path / "f.mcap")]
    assert [b for d, b in frames_mcap if d == "gcs_to_vehicle"] == want_up
    assert [b for d, b in frames_mcap if d == "vehicle_to_gcs"] == want_down


def test_garbage_and_unknown_dialect_frames_pass_unchanged(mavguard_proxy):
    vehicle, gcs = Peer(), Peer()
    try:
        guard = mavguard_proxy(f"udpout:127.0.0.1:{vehicle.port}", extra_args=["--no-rate-requests"])
        to_guard = ("127.0.0.1", guard.port)
        unknown = random_frames(200, seed=3, unknown_share=1.0)
        garbage = [b"\x00\x01\x02", b"\xfd\x09garbage", b"hello" + unknown[0] + b"\xfe", bytes(300)]
        gcs.sock.sendto(garbage[0], to_guard)
        wait_until(lambda: vehicle.addr is not None, 5, what="the guard to forward the first datagram")
        for d in unknown + garbage:
            gcs.sock.sendto(d, to_guard)
            vehicle.sock.sendto(d, vehicle.addr)
        wait_until(lambda: len(vehicle.got) >= len(unknown) + len(garbage) + 1
                   and len(gcs.got) >= len(unknown) + len(garbage), 10, what="every datagram to arrive")
        final = guard.stop()
    finally:
        vehicle.close()
        gcs.close()
    assert vehicle.got == [garbage[0]] + unknown + garbage
    assert gcs.got == unknown + garbage
    assert final["frames"]["garbage_bytes"] > 0
