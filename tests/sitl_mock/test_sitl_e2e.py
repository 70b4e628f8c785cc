"""End to end over real UDP on 127.0.0.1: the vehicle and the attacker as processes.

Figures the acceptance criteria ask for are printed (run with ``-s`` to see them).
"""

import json
import math
import random
import socket
import threading
import time

import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from sitl_mock.attacks import make_attack
from sitl_mock.codec import Decoder
from sitl_mock.scenario import load_scenario
from sitl_mock.testing import MavClient, wait_until

pytestmark = pytest.mark.slow

KEY_HEX = "42" * 32
SPEED = 5.0


def vehicle_time(client, timeout=5.0):
    m = client.recv(["ATTITUDE", "LOCAL_POSITION_NED"], timeout=timeout)
    assert m is not None, "no telemetry"
    return m.time_boot_ms / 1000.0


def lpn_window(client, seconds_vehicle, wall_timeout):
    """LOCAL_POSITION_NED samples covering ``seconds_vehicle`` of vehicle time."""
    first = client.recv("LOCAL_POSITION_NED", timeout=5)
    t0 = first.time_boot_ms
    samples, w0 = [first], time.monotonic()
    end = t0 + int(seconds_vehicle * 1000)
    while samples[-1].time_boot_ms < end:
        assert time.monotonic() - w0 < wall_timeout, "telemetry too slow"
        m = client.recv("LOCAL_POSITION_NED", timeout=2)
        assert m is not None
        samples.append(m)
    wall = time.monotonic() - w0
    inside = [m for m in samples if m.time_boot_ms < end]
    return inside, wall


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_local_position_ned_at_50hz_within_5_percent(sitl_vehicle, autopilot):
    veh = sitl_vehicle(autopilot, speed=SPEED, plant="paper")
    c = MavClient(veh.client_url)
    assert c.recv("HEARTBEAT", timeout=5) is not None
    if autopilot == "px4":
        assert c.set_message_interval(M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 50.0) == M.MAV_RESULT_ACCEPTED
    else:
        c.mav.request_data_stream_send(1, 1, M.MAV_DATA_STREAM_POSITION, 50, 1)
    # let the new rate take effect, then measure over 10 s of vehicle time
    c.recv("LOCAL_POSITION_NED", timeout=5, condition=lambda m: True)
    c.collect("LOCAL_POSITION_NED", 0.2)
    samples, wall = lpn_window(c, 10.0, wall_timeout=30)
    rate = len(samples) / 10.0
    gaps = {b.time_boot_ms - a.time_boot_ms for a, b in zip(samples, samples[1:])}
    print(f"\n[{autopilot}] LOCAL_POSITION_NED: {len(samples)} samples in 10 s vehicle time = {rate:.1f} Hz "
          f"(vehicle clock), {len(samples) / wall:.1f} Hz wall at speed {SPEED}; gaps {sorted(gaps)} ms")
    assert abs(rate - 50.0) <= 2.5
    assert gaps == {20}
    c.close()


def test_bias_attack_drives_the_vehicle_to_pd_plus_delta_inf_and_log_matches(sitl_vehicle, sitl_attacker,
                                                                              tmp_path):
    sc = load_scenario("paper-bias")  # Eq. 6, Table 5, converted to NED
    onset = 12.0
    attack = make_attack({**sc.attack.describe(), "onset": onset})
    p_d = (0.0, 0.0, -5.0)
    veh_log, atk_log = tmp_path / "vehicle.jsonl", tmp_path / "attacker.jsonl"
    veh = sitl_vehicle("px4", speed=SPEED, airborne=True, initial_position=p_d, setpoint_log=veh_log, plant="paper")
    atk = sitl_attacker(veh.client_url, scenario="paper-bias", attack={"onset": onset}, log=atk_log,
                        speed_hint=SPEED)
    assert atk.ready["attack"]["kind"] == "bias"
    c = MavClient(atk.client_url)
    assert c.set_message_interval(M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 20.0) == M.MAV_RESULT_ACCEPTED
    t_end = onset + 16.0  # e^(-0.5 * 16) = 3e-4: delta within 2 mm of delta_inf
    k, last, offboard = 0, None, False
    w0 = time.monotonic()
    while last is None or last.time_boot_ms / 1000.0 < t_end:
        assert time.monotonic() - w0 < 60, "flight too slow"
        k += 1
        c.setpoint(position=p_d, yaw=0.0, time_boot_ms=k)  # MAVSDK-style position-only setpoints
        if k == 3:
            offboard = c.command(M.MAV_CMD_DO_SET_MODE, 1, 6, 0) == M.MAV_RESULT_ACCEPTED
        m = c.conn.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=0.02)
        if m is not None:
            last = m
    assert offboard
    atk_summary = atk.stop()
    veh.stop()
    c.close()
    # the unguarded effect: p -> p_d + delta_b_inf on the axes the bias moves (varpi > 0);
    # varpi_z = 0 in Table 5, so delta_z(t) = 0 for ever (Eq. 6) and z stays at p_d
    d_inf = attack.delta_inf
    expect = tuple(p_d[i] + (d_inf[i] if attack.varpi[i] > 0 else 0.0) for i in range(3))
    p = (last.x, last.y, last.z)
    err = math.dist(p, expect)
    print(f"\nbias attack: vehicle at t={last.time_boot_ms / 1000:.2f} s p={tuple(round(x, 4) for x in p)}, "
          f"p_d + delta_inf = {expect}, |error| = {err * 1000:.1f} mm")
    assert err < 0.02
    # what the attacker logged is what the vehicle received, frame by frame
    tampered = [json.loads(line) for line in open(atk_log)]
    received = {r["time_boot_ms"]: r for r in map(json.loads, open(veh_log))}
    assert len(tampered) == atk_summary["counters"]["setpoints_tampered"] > 100
    clock_err = []
    for rec in tampered:
        got = received[rec["time_boot_ms"]]
        assert (got["seq"], got["sysid"], got["compid"]) == (rec["seq"], rec["sysid"], rec["compid"])
        assert {k: got[k] for k in rec["tampered"]} == rec["tampered"]  # float32-exact
        clock_err.append(rec["t"] - got["t"])
        assert rec["delta"] == pytest.approx(list(attack.at(rec["t"])[0]), abs=1e-5)  # t logged to 1 us
    untouched = [r for tb, r in received.items() if tb not in {x["time_boot_ms"] for x in tampered}]
    assert all((r["x"], r["y"], r["z"]) == p_d and r["t"] < onset + 0.1 for r in untouched)
    worst = max(abs(e) for e in clock_err)
    print(f"attacker log: {len(tampered)} tampered setpoints, all match the vehicle's; "
          f"attacker clock vs vehicle: worst {worst * 1000:.1f} ms of vehicle time")
    assert worst < 0.1


# --------------------------------------------------------------------------------------
# fuzzing
# --------------------------------------------------------------------------------------

def base_frames():
    """Valid frames whose mutants are harmless (others' targets, no commands for us)."""
    mav = M.MAVLink(None, 250, 1)
    msgs = [
        mav.heartbeat_encode(6, 8, 0, 0, 0),
        mav.system_time_encode(123456789, 1000),
        mav.ping_encode(1, 2, 99, 1),
        mav.timesync_encode(5, 7),
        mav.param_request_read_encode(99, 1, b"MPC_XY_P", -1),
        mav.command_long_encode(99, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0),
        mav.set_position_target_local_ned_encode(0, 99, 1, 1, 2552, 1, 2, 3, 0, 0, 0, 0, 0, 0, 0, 0),
        mav.statustext_encode(6, b"hello there"),
    ]
    out = []
    for m in msgs:
        out.append(m.pack(mav))
        out.append(m.pack(mav, force_mavlink1=True))
    return out


def fuzz_datagrams(n, seed):
    rng = random.Random(seed)
    bases = base_frames()
    for _ in range(n):
        r = rng.random()
        if r < 0.3:
            data = bytearray(rng.randbytes(rng.randint(0, 300)))
            if data and rng.random() < 0.5:
                data[0] = rng.choice((0xFD, 0xFE))
        else:
            data = bytearray(rng.choice(bases))
            op = rng.random()
            if op < 0.4:
                for _ in range(rng.randint(1, 4)):
                    data[rng.randrange(len(data))] = rng.randrange(256)
            elif op < 0.6:
                data = data[:rng.randrange(len(data))]
            elif op < 0.7:
                data[1] = rng.randrange(256)  # length byte
            elif op < 0.8:
                data[2] |= rng.randrange(1, 256) if data[0] == 0xFD else 0  # incompat flags
            elif op < 0.9:
                data += rng.randbytes(rng.randint(1, 40))
            else:
                data = data + bytearray(rng.choice(bases))[: rng.randint(1, 20)]
        yield bytes(data)


def expected_counts(datagrams):
    d = Decoder()
    for data in datagrams:
        d.decode(data)
    return d.counters


ERROR_KEYS = ("bad_prefix", "bad_crc", "malformed", "truncated", "unknown")


class Flight(threading.Thread):
    """A valid offboard flight that goes on while the fuzzing runs."""

    def __init__(self, url, target):
        super().__init__(daemon=True)
        self.url, self.target = url, target
        self.stop = threading.Event()
        self.last = None
        self.modes = set()
        self.hb_gaps = []
        self.error = None

    def run(self):
        try:
            c = MavClient(self.url)
            c.set_message_interval(M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 10.0)
            k, hb_last = 0, time.monotonic()
            while not self.stop.is_set():
                k += 1
                c.setpoint(position=self.target, yaw=0.0, time_boot_ms=k)
                if k == 3:
                    c.command(M.MAV_CMD_DO_SET_MODE, 1, 6, 0)
                deadline = time.monotonic() + 0.05
                while time.monotonic() < deadline:
                    m = c.conn.recv_match(type=["LOCAL_POSITION_NED", "HEARTBEAT"], blocking=True, timeout=0.01)
                    if m is None:
                        continue
                    if m.get_type() == "HEARTBEAT":
                        now = time.monotonic()
                        self.hb_gaps.append(now - hb_last)
                        hb_last = now
                        if k > 20:
                            self.modes.add((m.custom_mode >> 16) & 0xFF)
                    else:
                        self.last = m
            c.close()
        except Exception as exc:  # reported by the test
            self.error = exc


def blast(sock, addr, datagrams, barrier_every=200, what=""):
    """Send the datagrams, waiting every ``barrier_every`` for a PING round trip (no drops)."""
    mav = M.MAVLink(None, 251, 1)
    dec = Decoder()
    pings = 0
    for i, data in enumerate(datagrams, 1):
        sock.sendto(data, addr)
        if i % barrier_every == 0:
            pings += 1
            sock.sendto(mav.ping_encode(pings, pings, 0, 0).pack(mav), addr)
            deadline = time.monotonic() + 5
            while True:
                assert time.monotonic() < deadline, f"no PING reply through {what}"
                try:
                    reply, _ = sock.recvfrom(65535)
                except socket.timeout:
                    continue
                if any(m.get_type() == "PING" and m.seq == pings and m.target_system == 251
                       for m in dec.decode(reply)):
                    break
    return pings


def test_100k_random_and_mutated_datagrams_to_vehicle_and_attacker(sitl_vehicle, sitl_attacker):
    n = 100_000
    veh = sitl_vehicle("px4", speed=1.0, airborne=True, initial_position=(0, 0, -5), plant="paper")
    atk = sitl_attacker(veh.client_url)
    target = (3.0, 2.0, -6.0)
    flight = Flight(atk.client_url, target)
    flight.start()
    direct = list(fuzz_datagrams(n, seed=1))
    relayed = list(fuzz_datagrams(n, seed=2))
    exp_direct, exp_relayed = expected_counts(direct), expected_counts(relayed)
    socks = []
    w0 = time.monotonic()
    try:
        for port, data, what in ((veh.port, direct, "the vehicle"), (atk.port, relayed, "the attacker")):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.settimeout(0.2)
            socks.append(s)
            blast(s, ("127.0.0.1", port), data, what=what)
        fuzz_wall = time.monotonic() - w0

        def arrived():
            m = flight.last
            return m is not None and math.dist((m.x, m.y, m.z), target) < 0.02

        # the flight goes on; the paper's z loop is slow (pole -0.42/s): give it time to arrive
        wait_until(arrived, timeout=30.0, what="the flight to reach its target")
        flight.stop.set()
        flight.join(10)
    finally:
        for s in socks:
            s.close()
    assert flight.error is None, flight.error
    assert veh.alive() and atk.alive()
    atk_final = atk.stop()
    veh_final = veh.stop()
    vc, ac = veh_final["counters"], atk_final["counters"]
    print(f"\nfuzz: 2 x {n} datagrams in {fuzz_wall:.1f} s wall; vehicle counters "
          + ", ".join(f"{k}={vc[k]}" for k in ("datagrams", "frames") + ERROR_KEYS)
          + f"; attacker relayed up={ac['up_datagrams']} down={ac['down_datagrams']}, "
            f"setpoint-shaped frames with bad CRC relayed as is={ac['setpoints_bad']}")
    for k in ERROR_KEYS:  # the flight's own traffic is clean: every error is a fuzz datagram
        assert vc[k] == exp_direct[k] + exp_relayed[k], k
    assert sum(exp_direct[k] for k in ERROR_KEYS) > 0.9 * n
    assert vc["datagrams"] >= 2 * n and ac["up_datagrams"] >= n
    # the valid flight went on: reached its target, stayed in OFFBOARD, heartbeats kept coming
    p = (flight.last.x, flight.last.y, flight.last.z)
    assert math.dist(p, target) < 0.02, p
    assert flight.modes == {6}
    assert max(flight.hb_gaps[1:]) < 1.5


def test_signing_defeats_the_attacker(sitl_vehicle, sitl_attacker, tmp_path):
    p_d = (0.0, 0.0, -5.0)
    veh = sitl_vehicle("px4", speed=SPEED, airborne=True, initial_position=p_d, signing_key=KEY_HEX, plant="paper")
    atk = sitl_attacker(veh.client_url, attack={"kind": "step", "magnitude": [2.0, 0.0, 0.0], "onset": 0.0},
                        log=tmp_path / "a.jsonl", speed_hint=SPEED)
    c = MavClient(atk.client_url, signing_key=bytes.fromhex(KEY_HEX))
    assert c.recv("HEARTBEAT", timeout=5) is not None
    assert c.set_message_interval(M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 20.0) == M.MAV_RESULT_ACCEPTED
    t_start = vehicle_time(c)
    last, k = None, 0
    while last is None or last.time_boot_ms / 1000.0 < t_start + 8.0:
        k += 1
        c.setpoint(position=p_d, yaw=0.0, time_boot_ms=k)
        m = c.conn.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=0.02)
        if m is not None:
            last = m
    c.close()
    ac = atk.stop()["counters"]
    vc = veh.stop()["counters"]
    assert ac["setpoints_tampered"] > 0 and ac["setpoints_unsignable"] == ac["setpoints_tampered"]
    assert vc["bad_signature"] >= ac["setpoints_tampered"] - 1 and vc["setpoints"] == 0
    assert math.dist((last.x, last.y, last.z), p_d) < 1e-3  # the tampered setpoints never landed


def test_udpout_links_vehicle_sends_to_attacker_which_sends_to_the_client(sitl_vehicle, sitl_attacker):
    """The other URL form on every hop: the ground side and the vehicle are the listeners' peers."""
    from pymavlink import mavutil

    client = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255, source_component=190)
    cport = client.port.getsockname()[1]
    try:
        atk = sitl_attacker("udpin:127.0.0.1:0", upstream=f"udpout:127.0.0.1:{cport}")
        dport = int(atk.ready["downstream"].rsplit(":", 1)[1])
        veh = sitl_vehicle("ardupilot", speed=SPEED, link=f"udpout:127.0.0.1:{dport}", plant="paper")
        assert veh.link == f"udpout:127.0.0.1:{dport}"
        hb = client.wait_heartbeat(timeout=10)
        assert hb is not None and hb.autopilot == M.MAV_AUTOPILOT_ARDUPILOTMEGA
        client.mav.command_long_send(1, 1, M.MAV_CMD_REQUEST_MESSAGE, 0, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                                     *([math.nan] * 6))
        av = client.recv_match(type="AUTOPILOT_VERSION", blocking=True, timeout=5)
        assert av is not None and av.capabilities & M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    finally:
        client.close()
