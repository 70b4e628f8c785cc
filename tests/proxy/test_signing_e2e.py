"""Signing through the real daemon: a pymavlink GCS with signing set up flies through the
guard (``--signing-key-file`` holding a passphrase, hashed as MAVProxy does) to the mock
vehicle, which requires signing; bad frames injected from the GCS's own socket never
reach the vehicle; a restarted guard keeps signing above its old timestamps; SETUP_SIGNING
is never forwarded and no key reaches a recording.

Every process is started on free loopback ports by the shipped fixtures and stopped by
them; every wait is bounded.
"""

from __future__ import annotations

import json
import random
import socket
import time

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as M

from mavguard.protocol import mavlink_timestamp
from mavguard.protocol.frames import frames
from mavguard.protocol.signing import TICKS_PER_SECOND
from mavguard.proxy.linksec import passphrase_to_key
from mavguard.recording import iter_mcap_records
from sitl_mock.testing import MavClient

pytestmark = pytest.mark.slow

PHRASE = "guard test passphrase"
KEY = passphrase_to_key(PHRASE)
TARGET = (1.0, 0.5, -5.0)
ARMED = M.MAV_MODE_FLAG_SAFETY_ARMED


def key_file(tmp_path):
    f = tmp_path / "guard.key"
    f.write_text(PHRASE + "\n")
    f.chmod(0o600)
    return f


def vehicle(sitl_vehicle, tmp_path, speed=4.0):
    return sitl_vehicle("px4", speed=speed, airborne=True, initial_position=(0.0, 0.0, -5.0), plant="paper",
                        signing_key=KEY.hex(), setpoint_log=tmp_path / "setpoints.jsonl")


def client_of(guard):
    # MavClient: pymavlink's mavlink_connection and setup_signing(KEY, sign_outgoing=True)
    return MavClient("udpout:" + guard.gcs_url.split(":", 1)[1], signing_key=KEY)


class Flight:
    """Stream setpoints to TARGET at 20 Hz, take OFFBOARD and arm, read what comes back."""

    def __init__(self, client):
        self.c = client
        self.hb = None
        self.next_sp = self.next_hb = self.next_cmd = 0.0
        self.sent = 0

    def step(self):
        c, m, now = self.c, mavutil.mavlink, time.monotonic()
        if now >= self.next_hb:
            c.heartbeat()
            self.next_hb = now + 1.0
        if now >= self.next_sp:
            c.setpoint(position=TARGET)
            self.sent += 1
            self.next_sp = now + 0.05
        hb = self.hb
        if self.sent > 5 and hb is not None and now >= self.next_cmd and not self.in_offboard():
            if not hb.base_mode & ARMED:
                c.mav.command_long_send(1, 1, m.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
            else:
                c.mav.command_long_send(1, 1, m.MAV_CMD_DO_SET_MODE, 0, 1, 6, 0, 0, 0, 0, 0)
            self.next_cmd = now + 0.3
        while True:
            msg = c.conn.recv_match(blocking=False)
            if msg is None:
                break
            if (msg.get_type() == "HEARTBEAT" and msg.get_srcSystem() == 1
                    and msg.autopilot != m.MAV_AUTOPILOT_INVALID):
                self.hb = msg
        time.sleep(0.005)

    def in_offboard(self):
        hb = self.hb
        return hb is not None and bool(hb.base_mode & ARMED) and (hb.custom_mode >> 16) & 0xFF == 6

    def run(self, seconds, each=None):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.step()
            if each is not None:
                each()

    def take_offboard(self, timeout=20.0):
        end = time.monotonic() + timeout
        while not self.in_offboard():
            assert time.monotonic() < end, "the vehicle did not take OFFBOARD through the guard"
            self.step()


def setpoint_log(tmp_path):
    p = tmp_path / "setpoints.jsonl"
    return [json.loads(line) for line in p.read_text().splitlines() if line.strip()] if p.exists() else []


def bad_frames(client, n, seed=7):
    """n frames, a quarter of each: forged (a legit frame with a flipped signature bit),
    another key, replayed (legit frames sent earlier, captured and resent), unsigned."""
    rng = random.Random(seed)
    mav = client.mav
    evil = M.MAVLink_set_position_target_local_ned_message(0, 1, 1, 1, 0xDF8, 999.0, 999.0, -50.0,
                                                           0, 0, 0, 0, 0, 0, 0, 0)
    disarm = M.MAVLink_command_long_message(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0)
    other = M.MAVLink(None, 255, 190)
    other.signing.secret_key, other.signing.sign_outgoing = bytes(32), True
    other.signing.timestamp = mavlink_timestamp() + 100
    plain = M.MAVLink(None, 255, 190)
    captured = []
    for _ in range(50):  # legit frames, sent now, resent later
        raw = M.MAVLink_set_position_target_local_ned_message(0, 1, 1, 1, 0xDF8, *TARGET, 0, 0, 0, 0, 0, 0, 0, 0
                                                              ).pack(mav)
        client.conn.write(raw)
        captured.append(raw)
    out = []
    for i in range(n):
        msg = evil if i % 8 < 4 else disarm
        k = i % 4
        if k == 0:
            f = bytearray(msg.pack(mav))
            f[-rng.randint(1, 6)] ^= 1 << rng.randrange(8)
            out.append(bytes(f))
        elif k == 1:
            out.append(msg.pack(other))
        elif k == 2:
            out.append(rng.choice(captured))
        else:
            out.append(msg.pack(plain))
    return out


def test_pymavlink_gcs_flies_signed_and_10000_bad_frames_never_reach_the_vehicle(
        sitl_vehicle, mavguard_proxy, tmp_path):
    veh = vehicle(sitl_vehicle, tmp_path)
    guard = mavguard_proxy(veh.client_url, extra_args=["--signing-key-file", str(key_file(tmp_path))],
                           record=tmp_path / "g.mcap", duration=60.0)
    assert guard.ready["signing"] and guard.ready["signing_key"].startswith("file ")
    client = client_of(guard)
    try:
        fl = Flight(client)
        fl.take_offboard()
        fl.run(1.0)
        bad = bad_frames(client, 10_000)
        t0 = time.monotonic()
        for i in range(0, len(bad), 250):  # from the GCS's own socket, between its legit frames
            for f in bad[i:i + 250]:
                client.conn.write(f)
            fl.step()
        inject_s = time.monotonic() - t0
        fl.run(2.5)  # a status document after the last injected frame
        assert fl.in_offboard(), "the vehicle left OFFBOARD or disarmed"
    finally:
        client.close()
    gfinal = guard.stop()
    vfinal = veh.stop()
    c = vfinal["counters"]
    log = setpoint_log(tmp_path)
    accepted = [r for r in log if r["accepted"]]
    print(f"\nsigned pymavlink flight: {len(accepted)} setpoints accepted by the vehicle, vehicle counters "
          f"unsigned {c['unsigned']} bad_signature {c['bad_signature']}; 10,000 injected in {inject_s:.2f} s; "
          f"guard dropped {gfinal['signing']['dropped_from_gcs']}")
    assert c["unsigned"] == 0 and c["bad_signature"] == 0, "an injected frame reached the vehicle"
    assert not [r for r in log if r["x"] == 999.0], "a forged setpoint reached the vehicle"
    assert len(accepted) > 50 and all(r["sysid"] == 255 for r in accepted)
    pos = vfinal["position"]
    assert max(abs(a - b) for a, b in zip(pos, TARGET)) < 0.3
    d = gfinal["signing"]["dropped_from_gcs"]
    assert d["bad_signature"] == 5000 and d["replayed"] == 2500 and d["unsigned"] == 2500
    assert sum(d.values()) == 10_000
    status = [doc for _, _, doc in iter_mcap_records(tmp_path / "g.mcap", ["/guard/status"])]
    assert status and status[-1]["signing"]["dropped_from_gcs"] == d
    assert status[-1]["signing"]["forwarded_verified"] > 50


def _guard_ts(tmp_path):
    return json.loads((tmp_path / "guard.key.state").read_text())["timestamp"]


def test_guard_restarted_mid_flight_signs_above_its_previous_timestamps(sitl_vehicle, mavguard_proxy, tmp_path):
    """Run 1 starts from a stored timestamp an hour ahead of the clock (as after the
    clock stepped back); run 2, on the same ports mid-flight, must sign above run 1 or the
    vehicle (pymavlink's check: per stream, newer only) drops its frames as replays.
    Control: run 3 without its state file signs from the clock, and the vehicle drops it."""
    kf = key_file(tmp_path)
    state = tmp_path / "guard.key.state"
    ahead = mavlink_timestamp() + 3600 * TICKS_PER_SECOND
    state.write_text(json.dumps({"timestamp": ahead}))
    veh = vehicle(sitl_vehicle, tmp_path)
    args = ["--signing-key-file", str(kf)]
    g1 = mavguard_proxy(veh.client_url, extra_args=args, duration=60.0)
    port = g1.gcs_url.rsplit(":", 1)[1]
    client = client_of(g1)
    try:
        fl = Flight(client)
        fl.take_offboard()
        fl.run(1.5)
        s1 = g1.stop()
        assert s1["signing"]["timestamp"] > ahead and s1["guard"]["guard_frames_to_vehicle"] > 0
        ts1 = _guard_ts(tmp_path)
        assert ts1 >= s1["signing"]["timestamp"]
        g2 = mavguard_proxy(veh.client_url, gcs=f"udpin:127.0.0.1:{port}", extra_args=args, duration=60.0)
        fl.run(2.0)
        assert fl.in_offboard()
        s2 = g2.stop()
        state.unlink()  # the control: no stored timestamp
        g3 = mavguard_proxy(veh.client_url, gcs=f"udpin:127.0.0.1:{port}", extra_args=args, duration=60.0)
        fl.run(1.5)
        s3 = g3.stop()
    finally:
        client.close()
    vfinal = veh.stop()
    c = vfinal["counters"]
    print(f"\nrestart: run 1 signed up to {s1['signing']['timestamp']} (stored {ts1}), run 2 signed up to "
          f"{s2['signing']['timestamp']} with {s2['guard']['guard_frames_to_vehicle']} frames sent; "
          f"run 3 (no state) sent {s3['guard']['guard_frames_to_vehicle']}; vehicle bad_signature "
          f"{c['bad_signature']}")
    assert s2["guard"]["guard_frames_to_vehicle"] > 0 and s2["signing"]["timestamp"] > ts1
    assert s3["guard"]["guard_frames_to_vehicle"] > 0
    # every frame run 3 sent was refused, none of run 1's or run 2's
    assert c["bad_signature"] == s3["guard"]["guard_frames_to_vehicle"]


def _udp():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(0.05)
    return s


def _drain(sock, seconds, senders=None):
    out = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        try:
            data, addr = sock.recvfrom(65535)
        except socket.timeout:
            continue
        out.append(data)
        if senders is not None:
            senders.add(addr)
    return out


def test_setup_signing_is_never_forwarded_and_no_key_reaches_a_recording(mavguard_proxy, tmp_path):
    gcs_key, veh_key = b"\xa1\xb2\xc3\xd4" * 8, b"\x5e\x6f\x70\x81" * 8
    fake_vehicle = _udp()
    guard = mavguard_proxy(f"udpout:127.0.0.1:{fake_vehicle.getsockname()[1]}", record=tmp_path / "g.mcap",
                           tlog=tmp_path / "g.tlog", extra_args=["--signing-key-file", str(key_file(tmp_path))],
                           duration=30.0)
    gcs = _udp()
    gaddr = ("127.0.0.1", int(guard.gcs_url.rsplit(":", 1)[1]))
    signed = M.MAVLink(None, 255, 190)
    signed.signing.secret_key, signed.signing.sign_outgoing = KEY, True
    signed.signing.timestamp = mavlink_timestamp()
    plain = M.MAVLink(None, 255, 190)
    hb = M.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)
    setup = M.MAVLink_setup_signing_message(1, 1, list(gcs_key), mavlink_timestamp())
    for mav in (signed, plain):
        gcs.sendto(hb.pack(signed) + setup.pack(mav), gaddr)
        gcs.sendto(setup.pack(mav), gaddr)
    senders = set()
    at_vehicle = [f for d in _drain(fake_vehicle, 1.0, senders) for f in frames(d)]
    assert at_vehicle and not [f for f in at_vehicle if f.msgid == 256]
    (vaddr,) = senders  # the guard's vehicle-side socket
    vmav = M.MAVLink(None, 1, 1)
    vhb = M.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3)
    vsetup = M.MAVLink_setup_signing_message(255, 190, list(veh_key), mavlink_timestamp())
    for _ in range(3):
        fake_vehicle.sendto(vhb.pack(vmav), vaddr)
        fake_vehicle.sendto(vhb.pack(vmav) + vsetup.pack(vmav), vaddr)
        fake_vehicle.sendto(vsetup.pack(vmav), vaddr)
    at_gcs = [f for d in _drain(gcs, 1.0) for f in frames(d)]
    final = guard.stop()
    assert [f for f in at_gcs if f.msgid == 0 and f.sysid == 1], "the vehicle's HEARTBEAT did not reach the GCS"
    assert not [f for f in at_gcs if f.msgid == 256]
    assert final["signing"]["dropped_from_gcs"]["setup_signing"] == 4
    assert final["signing"]["dropped_from_vehicle"]["setup_signing"] == 6
    for name in ("g.mcap", "g.tlog"):
        data = (tmp_path / name).read_bytes()
        assert len(data) > 100
        for secret in (gcs_key, veh_key, KEY, KEY.hex().encode(), PHRASE.encode()):
            assert secret not in data, f"key material in {name}"
