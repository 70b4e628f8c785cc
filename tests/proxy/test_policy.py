"""The link policy in process (no sockets): peers, filters, envelope, rate limit, the stage.

Every rule is fed typed inputs -- datagrams with the address they came from, as the
transport gives them -- and its verdict is checked; the stage is driven through the
``Harness`` (tests/proxy/helpers.py).  The same through the real daemon: test_security.py.
"""

from __future__ import annotations

import json
import math

import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from mavguard.config import ConfigError, EnvelopeSection, FilterSection, GuardConfig
from mavguard.protocol.frames import Frame, parse_frame, split
from mavguard.proxy.alert import AlertStage
from mavguard.proxy.envelope import ClippingCompensation, SetpointEnvelope, local_ned_fields
from mavguard.proxy.filters import FILTER_KEYS, FilterSet
from mavguard.proxy.guard import GCS, VEHICLE
from mavguard.proxy.critical import SAFETY_CRITICAL
from mavguard.proxy.gates import GcsPolicy, Ledger, VehiclePolicy
from mavguard.proxy.peers import PeerTrust
from mavguard.proxy.policy import PolicyLink, install
from mavguard.proxy.policystage import PolicyStage

from .helpers import Clock, Harness, heartbeat, lpn, pack

GCS_A = ("127.0.0.1", 40001)
GCS_B = ("127.0.0.1", 40002)
ROGUE = ("127.0.0.1", 50000)
VEH = ("127.0.0.1", 14540)


def sp(p=(0.0, 0.0, -5.0), v=(0.0, 0.0, 0.0), a=(0.0, 0.0, 0.0), mask=3072, frame=1, yaw=0.0, yaw_rate=0.0,
       sysid=255, compid=190, target=1):
    return pack(M.MAVLink_set_position_target_local_ned_message(0, target, 1, frame, mask, *p, *v, *a, yaw, yaw_rate),
                sysid, compid)


def command(cmd, *params, sysid=255, compid=190):
    p = list(params) + [0.0] * (7 - len(params))
    return pack(M.MAVLink_command_long_message(1, 1, cmd, 0, *p), sysid, compid)


def gcs_heartbeat(sysid=255, compid=190):
    return heartbeat(autopilot=8, mav_type=6, sysid=sysid, compid=compid, base_mode=0, custom_mode=0)


DISARM = command(400, 0, 21196)
SET_MODE_CMD = command(176, 1, 6)
PARAM_SET = pack(M.MAVLink_param_set_message(1, 1, b"MPC_XY_P", 9.0, 9), 255, 190)
SET_MODE = pack(M.MAVLink_set_mode_message(1, 1, 6 << 16), 255, 190)


def zero_message(mid):
    """A message of id ``mid`` with every field zero (arrays: zeros, strings: empty)."""
    cls = M.mavlink_map[mid]
    n_of = dict(zip(cls.ordered_fieldnames, cls.array_lengths))
    t_of = dict(zip(cls.fieldnames, cls.fieldtypes))
    return cls(*[(b"" if t_of[f] == "char" else [0] * n_of[f]) if n_of[f] else (b"" if t_of[f] == "char" else 0)
                 for f in cls.fieldnames])


def gate(**kw):
    clock = kw.pop("clock", None) or Clock(100.0)
    trust = PeerTrust(kw.pop("pattern", None), kw.pop("retrust_after", 10.0), kw.pop("fixed", None))
    return GcsPolicy(trust, clock=clock, **kw), clock


def msgids(data):
    return [] if data is None else [it.msgid for it in split(data) if type(it) is Frame]


# -- the peer policy -----------------------------------------------------------------------

def test_first_peer_is_trusted_and_a_second_one_reaches_nothing():
    g, _ = gate()
    hb = gcs_heartbeat()
    assert g.admit(hb, GCS_A) is hb  # the very bytes object: nothing changed
    for frame in (sp(p=(70.0, 0.0, -5.0)), DISARM, SET_MODE_CMD, PARAM_SET, SET_MODE, gcs_heartbeat()):
        assert g.admit(frame, ROGUE) is None
    doc = g.ledger.document()
    assert doc["dropped"] == {"untrusted_peer": {"127.0.0.1:50000": 6}} and doc["dropped_total"] == 6
    assert g.admit(sp(), GCS_A) is not None  # the trusted one still flies


@pytest.mark.parametrize("others, heartbeat_passes", [("drop", False), ("read-only", False), ("forward", True)])
def test_other_peers_by_mode_safety_critical_never_pass(others, heartbeat_passes):
    g, _ = gate(others=others)
    g.admit(gcs_heartbeat(), GCS_A)
    assert (g.admit(gcs_heartbeat(), ROGUE) is not None) is heartbeat_passes
    for mid, name in SAFETY_CRITICAL.items():
        raw = pack(zero_message(mid), 255, 190)
        assert g.admit(raw, ROGUE) is None, name
        assert g.admit(raw, GCS_A) is not None, name  # the trusted GCS may
    # an id the guard cannot read is not forwarded for a stranger either (it cannot be judged)
    unknown = bytes([0xFD, 1, 0, 0, 0, 255, 190, 0x30, 0x75, 0, 7, 0, 0])
    assert g.admit(unknown, ROGUE) is None


def test_safety_critical_list_holds_the_brief_and_what_equally_flies_a_vehicle():
    names = set(SAFETY_CRITICAL.values())
    assert {"SET_POSITION_TARGET_LOCAL_NED", "SET_POSITION_TARGET_GLOBAL_INT", "SET_ATTITUDE_TARGET",
            "COMMAND_LONG", "COMMAND_INT", "SET_MODE", "PARAM_SET", "MISSION_ITEM", "MISSION_ITEM_INT",
            "MISSION_COUNT", "MISSION_CLEAR_ALL", "MISSION_SET_CURRENT", "MISSION_WRITE_PARTIAL_LIST",
            "SETUP_SIGNING", "FILE_TRANSFER_PROTOCOL", "MANUAL_CONTROL", "RC_CHANNELS_OVERRIDE"} <= names
    assert not names & {"HEARTBEAT", "PARAM_REQUEST_READ", "MISSION_REQUEST_LIST", "REQUEST_DATA_STREAM"}


def test_a_configured_address_is_the_only_gcs_even_if_another_speaks_first():
    g, _ = gate(pattern=("127.0.0.1", 40002))
    assert g.admit(gcs_heartbeat(), GCS_A) is None
    assert g.admit(gcs_heartbeat(), GCS_B) is not None
    assert g.trust.addr == GCS_B
    h, _ = gate(pattern=("127.0.0.1", None))  # "HOST": any port of that host
    assert h.admit(gcs_heartbeat(), ("10.0.0.9", 40001)) is None
    assert h.admit(gcs_heartbeat(), GCS_A) is not None


def test_a_configured_sysid_makes_other_sources_at_the_trusted_address_untrusted():
    g, _ = gate(sysid=255, compid=190)
    assert g.admit(gcs_heartbeat(sysid=1, compid=1), GCS_A) is None  # trust needs a frame of that source
    assert g.trust.addr is None
    assert g.admit(gcs_heartbeat(), GCS_A) is not None and g.trust.addr == GCS_A
    mixed = gcs_heartbeat() + command(400, 0, 21196, sysid=200) + sp()
    out = g.admit(mixed, GCS_A)
    assert msgids(out) == [0, 84]  # the spoofed source's command is cut out of the datagram
    assert g.ledger.document()["dropped"] == {"untrusted_peer": {"127.0.0.1:40001": 1},
                                              "untrusted_source": {"127.0.0.1:40001": 1}}


@pytest.mark.parametrize("silence, taken", [(9.9, False), (10.0, True)])
def test_retrust_after_silence_never_while_the_old_peer_is_alive(silence, taken):
    g, clock = gate(retrust_after=10.0)
    g.admit(gcs_heartbeat(), GCS_A)
    for _ in range(5):  # alive: a heartbeat every second; the new port is refused all along
        clock.t += 1.0
        g.admit(gcs_heartbeat(), GCS_A)
        assert g.admit(gcs_heartbeat(), GCS_B) is None
    clock.t += silence
    assert (g.admit(gcs_heartbeat(), GCS_B) is not None) is taken
    if taken:
        assert g.admit(gcs_heartbeat(), GCS_A) is None  # the old one is a stranger now
        assert [c[0] for c in g.trust.changes] == ["trusted", "retrusted"]


def test_retrust_zero_never_moves_and_a_udpout_peer_is_fixed():
    g, clock = gate(retrust_after=0.0)
    g.admit(gcs_heartbeat(), GCS_A)
    clock.t += 1e6
    assert g.admit(gcs_heartbeat(), GCS_B) is None
    h, _ = gate(fixed=GCS_B)
    assert h.admit(gcs_heartbeat(), GCS_B) is not None and not h.trust.may_take(GCS_A, 1e9)


def test_garbage_passes_from_the_trusted_peer_only_and_frames_are_cut_not_the_datagram():
    g, _ = gate(envelope=ENV)
    junk = b"\x00\x01\x02hello"
    assert g.admit(junk, GCS_A) is junk
    assert g.admit(junk, ROGUE) is None
    bad = sp(p=(math.nan, 0.0, -5.0))
    out = g.admit(gcs_heartbeat() + bad + junk, GCS_A)
    assert out == gcs_heartbeat() + junk


def test_a_setpoint_hidden_in_a_bad_frame_is_found_and_judged():
    """The fast case (one frame, no start marker past byte 0) never hides a frame: a
    HEARTBEAT header whose length covers a NaN setpoint (bad CRC, so the vehicle's parser
    resyncs into it) goes through the full split, and the setpoint is cut out."""
    g, _ = gate(envelope=ENV)
    g.admit(gcs_heartbeat(), GCS_A)  # trusted already: the fast case applies
    inner = sp(p=(math.nan, 0.0, -5.0))
    outer = bytearray(gcs_heartbeat())
    outer[1] = 9 + len(inner)  # payload length now spans the setpoint; CRC bad
    crafted = bytes(outer[:19]) + inner + bytes(outer[19:])
    out = g.admit(crafted, GCS_A)
    assert out is not None and 84 not in msgids(out) and inner not in out
    assert g.ledger.keys == {("envelope", "127.0.0.1:40001", "x"): 1}


# -- mavlink-router's filters ---------------------------------------------------------------

# (key, value, (msgid, sysid, compid) that must be dropped, one that must pass)
FILTER_TABLE = [
    ("AllowMsgIdOut", [0, 84], (76, 255, 190), (84, 255, 190)),
    ("BlockMsgIdOut", [76], (76, 255, 190), (84, 255, 190)),
    ("AllowSrcCompOut", [190], (0, 255, 1), (0, 255, 190)),
    ("BlockSrcCompOut", [1], (0, 255, 1), (0, 255, 190)),
    ("AllowSrcSysOut", [255], (0, 7, 190), (0, 255, 190)),
    ("BlockSrcSysOut", [7], (0, 7, 190), (0, 255, 190)),
    ("AllowMsgIdIn", [0, 32], (30, 1, 1), (32, 1, 1)),
    ("BlockMsgIdIn", [30], (30, 1, 1), (32, 1, 1)),
    ("AllowSrcCompIn", [1], (0, 1, 154), (0, 1, 1)),
    ("BlockSrcCompIn", [154], (0, 1, 154), (0, 1, 1)),
    ("AllowSrcSysIn", [1], (0, 2, 1), (0, 1, 1)),
    ("BlockSrcSysIn", [2], (0, 2, 1), (0, 1, 1)),
]


def test_the_table_covers_every_key():
    assert sorted(k for k, *_ in FILTER_TABLE) == sorted(FILTER_KEYS)


@pytest.mark.parametrize("key, value, dropped, passes", FILTER_TABLE, ids=[r[0] for r in FILTER_TABLE])
def test_each_filter_key(key, value, dropped, passes):
    fs = FilterSet({key: value})
    reason = fs.out_reason if key.endswith("Out") else fs.in_reason
    other = fs.in_reason if key.endswith("Out") else fs.out_reason
    assert reason(*dropped) == key
    assert reason(*passes) is None
    assert other(*dropped) is None  # an Out key says nothing about the other direction


def test_allow_and_block_combine_with_and_as_in_mavlink_router():
    fs = FilterSet({"AllowMsgIdOut": [0, 76], "BlockMsgIdOut": [76]})
    assert fs.out_reason(76, 255, 190) == "BlockMsgIdOut"  # in both: dropped
    assert fs.out_reason(0, 255, 190) is None
    assert fs.out_reason(11, 255, 190) == "AllowMsgIdOut"
    fs = FilterSet({"AllowSrcSysOut": [255], "BlockMsgIdOut": [23]})  # the README's example
    assert fs.out_reason(0, 255, 190) is None
    assert fs.out_reason(23, 255, 190) == "BlockMsgIdOut"
    assert fs.out_reason(0, 3, 190) == "AllowSrcSysOut"
    assert not FilterSet({}).active


def test_filters_on_both_links_through_the_gates():
    fs = FilterSet.from_section(FilterSection(BlockMsgIdOut="76", BlockMsgIdIn=[30]))
    g, _ = gate(filters=fs)
    assert g.admit(DISARM, GCS_A) is None
    assert g.ledger.document()["dropped"] == {"filter": {"127.0.0.1:40001": 1}}
    v = VehiclePolicy(PeerTrust(), filters=fs, clock=Clock())
    att = pack(M.MAVLink_attitude_message(0, 0, 0, 0, 0, 0, 0))
    assert v.admit(att + lpn(1.0), VEH) == lpn(1.0)


# -- the vehicle side -----------------------------------------------------------------------

def test_vehicle_side_accepts_its_vehicle_only_and_its_sysid():
    v = VehiclePolicy(PeerTrust(), sysid=1, clock=Clock())
    hb = heartbeat()
    assert v.admit(hb, VEH) is hb
    assert v.admit(heartbeat(), ROGUE) is None  # spoofed telemetry from elsewhere
    assert v.admit(heartbeat(sysid=2) + lpn(1.0), VEH) == lpn(1.0)
    doc = v.ledger.document()["dropped"]
    assert doc == {"untrusted_vehicle_peer": {"127.0.0.1:50000": 1}, "vehicle_sysid": {"127.0.0.1:14540": 1}}


class UdpIn:  # stands in for links.UdpIn: PolicyLink chooses the peer it sends to by this name
    def __init__(self, datagrams=()):
        self.sent = []
        self.queue = list(datagrams)
        self.tx_datagrams = self.tx_bytes = self.tx_errors = 0
        outer = self

        class Sock:
            def sendto(self, data, addr):
                outer.sent.append((addr, data))
        self.sock = Sock()

    def recv(self, limit=64):
        out, self.queue = self.queue[:limit], self.queue[limit:]
        return out

    def send(self, data):
        for a in (GCS_A, ROGUE):
            self.sent.append((a, data))

    def counters(self):
        return {"rx_foreign": 0}


@pytest.mark.parametrize("others, receivers", [("drop", [GCS_A]), ("read-only", [GCS_A, ROGUE])])
def test_telemetry_goes_to_the_trusted_gcs_only_unless_read_only(others, receivers):
    g, _ = gate(others=others)
    t = UdpIn([(gcs_heartbeat(), GCS_A), (DISARM, ROGUE), (sp(), GCS_A)])
    link = PolicyLink(t, g, only_trusted=others == "drop")
    assert msgids(link.recv_one()) == [0]
    assert msgids(link.recv_one()) == [84]  # the rogue's disarm was skipped over
    assert link.recv_one() is None
    link.send(b"telemetry")
    assert [a for a, _ in t.sent] == receivers


# -- the envelope -----------------------------------------------------------------------------

ENV = SetpointEnvelope(EnvelopeSection())
BAD_SETPOINTS = [
    ("nan x", sp(p=(math.nan, 0.0, -5.0)), "x"),
    ("inf vz", sp(v=(0.0, 0.0, math.inf)), "vz"),
    ("nan afy", sp(a=(0.0, math.nan, 0.0)), "afy"),
    ("1e9 x", sp(p=(1e9, 0.0, -5.0)), "x,y"),
    ("z +500 underground", sp(p=(0.0, 0.0, 500.0)), "z"),
    ("z -20000", sp(p=(0.0, 0.0, -20000.0)), "z"),
    ("150 m/s", sp(v=(150.0, 0.0, 0.0)), "velocity"),
    ("150 m/s^2", sp(a=(0.0, 0.0, -150.0)), "acceleration"),
    ("yaw rate 100", sp(mask=3072 & ~0x800, yaw_rate=100.0), "yaw_rate"),
    ("nan yaw", sp(mask=3072 & ~0x400, yaw=math.nan), "yaw"),
    ("offset frame, 1e9 m/s", sp(frame=7, mask=0xDC7, v=(1e9, 0.0, 0.0)), "velocity"),
]
GOOD_SETPOINTS = [
    ("hover", sp()),
    ("NaN in ignored fields (MAVSDK)", sp(p=(1.0, 2.0, -3.0), v=(math.nan,) * 3, a=(math.nan,) * 3, mask=0xDF8)),
    ("ignored absurd velocity", sp(v=(1e9, 0.0, 0.0), mask=0xDF8)),
    ("offset frame far away (no fence: relative)", sp(p=(5e4, 0.0, 0.0), frame=7, mask=0xDF8)),
    ("force setpoint (other units)", sp(a=(0.0, 0.0, -500.0), mask=0xE3F)),
    ("9.9 km out at 99 m/s", sp(p=(9900.0, 0.0, -100.0), v=(99.0, 0.0, 0.0))),
]


@pytest.mark.parametrize("name, frame, field", BAD_SETPOINTS, ids=[r[0] for r in BAD_SETPOINTS])
def test_envelope_rejects_and_names_the_field(name, frame, field):
    why = ENV.check(parse_frame(frame))
    assert why is not None and why.field == field and field.split(",")[0] in why.text


@pytest.mark.parametrize("name, frame", GOOD_SETPOINTS, ids=[r[0] for r in GOOD_SETPOINTS])
def test_envelope_accepts(name, frame):
    assert ENV.check(parse_frame(frame)) is None


def test_box_fence_and_the_other_setpoint_forms():
    box = SetpointEnvelope(EnvelopeSection(fence="box", box_min=[-10, -20], box_max=[10, 20]))
    assert box.check(parse_frame(sp(p=(9.0, -19.0, -5.0)))) is None
    assert box.check(parse_frame(sp(p=(9.0, 21.0, -5.0)))).field == "y"
    g = pack(M.MAVLink_set_position_target_global_int_message(0, 1, 1, 6, 0xFF8, 473977420, 85455940, math.nan,
                                                              0, 0, 0, 0, 0, 0, 0, 0), 255, 190)
    assert ENV.check(parse_frame(g)).field == "alt"
    a = pack(M.MAVLink_set_attitude_target_message(0, 1, 1, 0, [1.0, math.nan, 0.0, 0.0], 0, 0, 0, 0.5), 255, 190)
    assert ENV.check(parse_frame(a)).field == "q[1]"
    assert not SetpointEnvelope(EnvelopeSection(enabled=False)).check(parse_frame(sp(p=(math.nan, 0, 0))))


def test_a_bad_setpoint_from_the_trusted_gcs_is_dropped_and_counted_per_vehicle():
    g, _ = gate(envelope=ENV)
    assert g.admit(sp(p=(0.0, 0.0, 500.0)), GCS_A) is None
    assert g.ledger.envelope_by_target == {1: 1}
    assert g.ledger.keys == {("envelope", "127.0.0.1:40001", "z"): 1}


# -- the guard's own setpoints never leave the envelope ---------------------------------------

class FakeCompensate:
    enabled = True
    key = None

    def __init__(self, out):
        self.out = out
        self.guard = None

    def transform(self, sp_, now):
        return self.out


class SP:
    def __init__(self, raw):
        self.frame = parse_frame(raw)


@pytest.mark.parametrize("out, clipped", [
    (sp(p=(2e4, 0.0, 500.0), v=(0.0, 300.0, 0.0), a=(0.0, 0.0, -400.0)), ["x", "z", "velocity", "acceleration"]),
    (sp(p=(3.0, 4.0, -5.0), v=(1.0, 0.0, 0.0), a=(0.0, 0.0, -30.0)), []),
], ids=["outside", "inside"])
def test_compensation_rewrites_are_clipped_into_the_envelope(out, clipped):
    told = []
    comp = ClippingCompensation(FakeCompensate(out), ENV, notify=lambda *a: told.append(a))
    new = comp.transform(SP(sp()), 0.0)
    assert ENV.check(parse_frame(new)) is None
    if clipped:
        assert told[0][1] == clipped
        f = local_ned_fields(parse_frame(new))
        assert math.hypot(f[1], f[2]) <= 1e4 and -f[3] >= -200.0
        assert math.dist(f[4:7], (0, 0, 0)) <= 100.0 and math.dist(f[7:10], (0, 0, 0)) <= 100.0
        assert f[5] > 0 and f[4] == f[6] == 0 and f[9] < 0 and f[7] == f[8] == 0  # directions kept
    else:
        assert new is out and not told


def test_a_non_finite_rewrite_is_not_sent_and_the_vehicle_fails_open():
    h = Harness([])
    h.from_vehicle(heartbeat())
    failed = []
    h.guard.fail_open = lambda v, reason: failed.append((v.sysid, reason))
    fc = FakeCompensate(sp(a=(math.nan, 0.0, 0.0)))
    fc.guard = h.guard
    told = []
    comp = ClippingCompensation(fc, ENV, notify=lambda *a: told.append(a))
    assert comp.transform(SP(sp()), 0.0) is None
    assert failed and failed[0][0] == 1 and told[0][1] == ["non-finite"]


def test_the_guards_refresh_is_clipped_through_guard_outgoing():
    stage = PolicyStage(*_gates(), envelope=ENV)
    h = Harness([stage, AlertStage(None)])
    h.from_vehicle(heartbeat())
    msg = M.MAVLink_set_position_target_local_ned_message(0, 1, 1, 1, 3072, 0.0, 0.0, 900.0, 0, 0, 0,
                                                          0.0, 0.0, -250.0, 0.0, 0.0)
    data = h.guard.send(VEHICLE, msg)
    assert ENV.check(parse_frame(data)) is None
    stage.tick(h.clock())
    ev = h.events("compensation_clipped")
    assert ev and ev[0]["clipped"] == ["z", "acceleration"] and ev[0]["before"]["p"][2] == 900.0


# -- the rate limit ----------------------------------------------------------------------------

def test_token_bucket_per_peer_in_bytes():
    g, clock = gate(others="forward", rate=1000.0, burst=300.0)
    frame = sp()  # 65 bytes
    passed = [g.admit(frame, GCS_A) is not None for _ in range(6)]
    assert passed == [True] * 4 + [False] * 2  # 4 x 65 = 260 <= 300 < 325
    assert g.admit(gcs_heartbeat(), ROGUE) is not None  # another peer has its own bucket
    clock.t += 0.065  # 65 bytes at 1000 B/s
    assert g.admit(frame, GCS_A) is not None and g.admit(frame, GCS_A) is None
    assert g.ledger.document()["dropped"] == {"rate_limit": {"127.0.0.1:40001": 3}}


def test_a_flood_cannot_exceed_a_57600_baud_radio():
    rate = 57600 / 10 * 0.8  # bytes/s: 8N1, leaving 20 % for the vehicle's own acks
    g, clock = gate(rate=rate, burst=1000.0)
    sent = 0
    for i in range(20000):  # 10 s of a 2000 frames/s flood
        clock.t = 100.0 + i * 5e-4
        out = g.admit(sp(), GCS_A)
        sent += 0 if out is None else len(out)
    assert sent <= rate * 10 + 1000


# -- the stage: alerts naming the peer, the status document --------------------------------------

def _gates(**kw):
    ledger = Ledger()
    clock = kw.pop("clock", Clock(1000.0))
    g = GcsPolicy(PeerTrust(), ledger=ledger, clock=clock, envelope=ENV, **kw)
    v = VehiclePolicy(PeerTrust(), ledger=ledger, clock=clock)
    return g, v


def test_the_stage_alerts_each_kind_of_drop_naming_the_peer_and_summarises_repeats():
    g, v = _gates()
    stage = PolicyStage(g, v, envelope=ENV)
    h = Harness([stage, AlertStage(None)], clock=g.clock)
    h.from_vehicle(heartbeat())
    g.admit(gcs_heartbeat(), GCS_A)
    for frame in [sp(p=(70.0, 0.0, -5.0))] * 5 + [DISARM, SET_MODE_CMD, PARAM_SET]:
        g.admit(frame, ROGUE)
    g.admit(sp(p=(0.0, 0.0, 500.0)), GCS_A)
    stage.tick(h.clock())
    drops = h.events("link_drop")
    texts = [e["text"] for e in drops]
    assert any("SET_POSITION_TARGET_LOCAL_NED" in t and "127.0.0.1:50000" in t for t in texts)
    assert any("MAV_CMD_COMPONENT_ARM_DISARM" in t and "forced" in t for t in texts)
    assert any("MAV_CMD_DO_SET_MODE" in t for t in texts)
    assert any("PARAM_SET MPC_XY_P" in t for t in texts)
    assert all(e["severity"] == 2 and e["safety_critical"] for e in drops)
    rej = h.events("setpoint_rejected")
    assert len(rej) == 1 and rej[0]["field"] == "z" and "below min_altitude" in rej[0]["text"]
    sent = [m for d, m in h.decoded_outbox() if d == GCS]
    assert any(m.get_type() == "STATUSTEXT" and "BLOCKED" in m.text for m in sent)
    # the 4 repeated setpoints: one summary a second later, not 4 alerts
    h.clock.t += 1.0
    stage.tick(h.clock())
    more = [e for e in h.events("link_drop") if e["text"].startswith("mavguard: 4 more")]
    assert len(more) == 1 and more[0]["count"] == 4
    doc = {}
    stage.status(doc)
    assert doc["link"]["dropped"]["untrusted_peer"] == {"127.0.0.1:50000": 8}
    assert doc["link"]["dropped"]["envelope"] == {"127.0.0.1:40001": 1}
    assert doc["link"]["gcs"]["trusted"] == "127.0.0.1:40001"
    json.dumps(doc)
    summary = h.guard.summary(h.guard.vehicles[1])
    assert summary["envelope"] == {"setpoints_dropped": 1, "compensation_clipped": 0}


def test_trust_changes_are_events():
    g, v = _gates(clock=Clock(0.0))
    stage = PolicyStage(g, v, envelope=ENV)
    h = Harness([stage, AlertStage(None)], clock=g.clock)
    g.admit(gcs_heartbeat(), GCS_A)
    g.clock.t = 11.0
    g.admit(gcs_heartbeat(), GCS_B)
    stage.tick(h.clock())
    assert [e["event"] for e in h.events() if e["event"].startswith("gcs_")] == ["gcs_trusted", "gcs_retrusted"]
    assert h.events("gcs_retrusted")[0]["previous"] == "127.0.0.1:40001"


# -- configuration ---------------------------------------------------------------------------

@pytest.mark.parametrize("doc, message", [
    ({"link": {"others": "all"}}, "link.others must be one of drop, read-only, forward"),
    ({"link": {"gcs_address": "host:99999"}}, "link.gcs_address"),
    ({"link": {"gcs_sysid": 300}}, "link.gcs_sysid"),
    ({"link": {"retrust_after": -1}}, "link.retrust_after"),
    ({"link": {"rate_burst": 500}}, "needs link.rate_limit"),
    ({"link": {"rate_limit": 1000, "rate_burst": 10}}, "one MAVLink 2 frame"),
    ({"link": {"typo": 1}}, "unknown key(s) in [link]: typo"),
    ({"envelope": {"fence": "sphere"}}, "envelope.fence"),
    ({"envelope": {"max_speed": math.inf}}, "envelope.max_speed"),
    ({"envelope": {"center": [1, 2, 3]}}, "envelope.center"),
    ({"envelope": {"min_altitude": 10, "max_altitude": 5}}, "min_altitude must be below"),
    ({"filter": {"BlockMsgIdOut": "76,x"}}, "filter.BlockMsgIdOut"),
    ({"filter": {"AllowSrcSysIn": [256]}}, "filter.AllowSrcSysIn"),
    ({"filter": {"blockmsgidout": [1]}}, "unknown key(s) in [filter]"),
])
def test_config_mistakes_are_one_line(doc, message):
    with pytest.raises(ConfigError) as e:
        GuardConfig.from_dict(doc)
    assert message in str(e.value) and "\n" not in str(e.value)


class _NoLink:
    def __init__(self, url):
        self.url = url

    def counters(self):
        return {}


def test_install_defaults_and_a_config_that_cannot_apply():
    cfg = GuardConfig.from_dict({})
    gcs, veh, stage, info = install(cfg, _NoLink("udpin:127.0.0.1:0"), _NoLink("udpout:127.0.0.1:1"))
    assert info["link"]["others"] == "drop" and info["link"]["gcs_address"] == "first peer"
    assert info["envelope"]["min_altitude"] == -200.0 and info["envelope"]["fence"] == "cylinder"
    assert isinstance(gcs, PolicyLink) and gcs.url == "udpin:127.0.0.1:0"
    with pytest.raises(ValueError, match="cannot resolve host"):
        install(GuardConfig.from_dict({"link": {"gcs_address": "no-such-host.invalid:14550"}}),
                _NoLink("a"), _NoLink("b"))
