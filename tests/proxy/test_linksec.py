"""Link security in process: the key file, the stored timestamp, the GCS gate, against
pymavlink's signing (the independent implementation) and MAVProxy's passphrase hashing."""

from __future__ import annotations

import os
import random

import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from mavguard.config import GuardConfig
from mavguard.protocol import Verifier, mavlink_timestamp, sign_frame
from mavguard.protocol.signing import TICKS_PER_SECOND
from mavguard.proxy.guard import Guard, GuardOptions
from mavguard.proxy.linksec import (
    LINK_ON_BEHALF,
    GatedLink,
    GcsGate,
    SigningError,
    SigningState,
    VehicleGate,
    load_key_file,
    margin_ticks,
    passphrase_to_key,
    setup,
    start_timestamp,
)

KEY = bytes(range(32))
OTHER = bytes(32)


def pymav(key=KEY, link_id=0, sysid=255, compid=190, ts=None):
    """A pymavlink end with signing set up (mavutil.setup_signing's fields)."""
    mav = M.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.sign_outgoing = True
        mav.signing.link_id = link_id
        mav.signing.timestamp = mavlink_timestamp() if ts is None else ts
    return mav


def setpoint(mav, x=1.0):
    return M.MAVLink_set_position_target_local_ned_message(0, 1, 1, 1, 0xDF8, x, 2.0, -5.0, 0, 0, 0, 0, 0, 0,
                                                           0, 0).pack(mav)


def setup_signing_frame(mav, key=b"\x5a" * 32):
    return M.MAVLink_setup_signing_message(1, 1, list(key), mavlink_timestamp()).pack(mav)


# -- the key ------------------------------------------------------------------------------

def test_passphrase_is_hashed_as_mavproxy_does(tmp_path):
    from MAVProxy.modules.mavproxy_signing import SigningModule

    for phrase in ("correct horse battery staple", "x", "42" * 31):
        assert passphrase_to_key(phrase) == SigningModule.passphrase_to_key(None, phrase)
        f = tmp_path / "k"
        f.write_text(phrase + "\n")
        f.chmod(0o600)
        assert load_key_file(str(f)) == (SigningModule.passphrase_to_key(None, phrase), [])


def test_hex_key_file_and_permission_warning(tmp_path):
    f = tmp_path / "key"
    f.write_text(KEY.hex().upper() + "\n")
    f.chmod(0o600)
    assert load_key_file(str(f)) == (KEY, [])
    f.chmod(0o640)
    key, warnings = load_key_file(str(f))
    assert key == KEY and len(warnings) == 1 and "readable by group" in warnings[0] and "chmod 600" in warnings[0]
    f.chmod(0o604)
    assert "others" in load_key_file(str(f))[1][0]


@pytest.mark.parametrize("content, what", [("", "empty"), ("a\nb\n", "more than one line"),
                                           ("pässword", "ASCII"), (None, "does not exist")])
def test_bad_key_files_are_one_line_errors(tmp_path, content, what):
    f = tmp_path / "key"
    if content is not None:
        f.write_text(content)
    with pytest.raises(SigningError, match=what) as exc:
        load_key_file(str(f))
    assert "\n" not in str(exc.value)


# -- the timestamp across restarts ----------------------------------------------------------

def test_state_file_round_trip_atomic_and_never_backwards(tmp_path):
    st = SigningState(str(tmp_path / "s"))
    assert st.load() is None
    assert st.save(1000) and SigningState(st.path).load() == 1000
    assert st.save(500) and SigningState(st.path).load() == 1000  # never written lower
    assert [p.name for p in tmp_path.iterdir()] == ["s"]  # no temporary left behind
    (tmp_path / "s").write_text("{not json")
    with pytest.raises(SigningError, match="remove it"):
        SigningState(st.path).load()


def test_start_timestamp_is_above_the_stored_one_even_if_the_clock_went_back():
    now = 10**12
    assert start_timestamp(None, 10.0, now) == now
    assert start_timestamp(now - 10**9, 10.0, now) == now  # stored long ago: the clock
    ahead = now + 3600 * TICKS_PER_SECOND  # the clock went back an hour since
    assert start_timestamp(ahead, 10.0, now) == ahead + margin_ticks(10.0)
    assert margin_ticks(10.0) == 11 * TICKS_PER_SECOND


def test_restarted_guard_signs_above_its_previous_timestamps(tmp_path):
    """Run 1 signs (its clock an hour ahead of run 2's, as after a clock step back), is
    killed between two writes; run 2 starts from the state file: every timestamp it
    signs is above every one run 1 signed, and pymavlink's receiver accepts run 2's."""
    from mavguard.protocol.build import encode_message
    from mavguard.proxy.linksec import SigningStage

    path = str(tmp_path / "state")
    clock1 = [mavlink_timestamp() + 3600 * TICKS_PER_SECOND]
    receiver = pymav(key=KEY)  # the vehicle: pymavlink's check_signature keeps (link, sys, comp) streams

    def run(start, clock, n, crash):
        guard = Guard(GuardOptions(signing_key=KEY, signing_timestamp=start), [])
        guard.signer_vehicle._clock = lambda: clock[0]
        stage = SigningStage(GcsGate(KEY), VehicleGate(), SigningState(path), interval=10.0)
        stage.attach(guard)
        stage.save()
        sent = []
        for i in range(n):
            clock[0] += 2000  # 20 ms
            if i == n // 2 and not crash:
                stage.save()
            data = encode_message(M.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3), sysid=255, compid=191,
                                  seq=i & 0xFF, signer=guard.signer_vehicle)
            sent.append(int.from_bytes(data[-12:-6], "little"))
            assert receiver.parse_char(data) is not None, "the receiver refused a frame"
        if not crash:
            stage.done()
        return sent

    st = SigningState(path)
    first = run(start_timestamp(st.load(), 10.0, clock1[0]), clock1, 200, crash=True)  # saved at start only
    clock2 = [mavlink_timestamp()]  # an hour behind run 1's clock
    second = run(start_timestamp(SigningState(path).load(), 10.0, clock2[0]), clock2, 200, crash=False)
    assert min(second) > max(first)
    assert receiver.signing.badsig_count == 0 and receiver.signing.goodsig_count == 400


# -- the gate against pymavlink --------------------------------------------------------------

def test_gate_passes_what_pymavlink_signs_and_drops_the_rest():
    gate = GcsGate(KEY)
    gcs = pymav()
    good = [setpoint(gcs, x=i) for i in range(50)]
    for g in good:
        assert gate(g) is g  # the same bytes object: nothing copied on the fast path
    forged = bytearray(setpoint(gcs))
    forged[-1] ^= 1
    tampered = bytearray(setpoint(gcs))
    tampered[14] ^= 0x40  # the payload: the CRC is redone by an attacker without the key
    from mavguard.protocol.crc import CRC_EXTRA, frame_crc
    stop = 10 + tampered[1]
    crc = frame_crc(bytes(tampered[1:stop]), CRC_EXTRA[84])
    tampered[stop:stop + 2] = bytes((crc & 0xFF, crc >> 8))
    wrong_key = setpoint(pymav(key=OTHER, ts=gcs.signing.timestamp + 10))
    unsigned = setpoint(pymav(key=None))
    bad = {"bad_signature": [bytes(forged), bytes(tampered), wrong_key], "replayed": good[:10],
           "unsigned": [unsigned], "setup_signing": [setup_signing_frame(gcs)]}
    for reason, frames in bad.items():
        for f in frames:
            assert gate(f) is None, reason
    d = gate.counts.dropped
    assert {k: d[k] for k in bad} == {k: len(v) for k, v in bad.items()}
    assert gate.counts.forwarded == 50
    # a datagram holding good and bad frames keeps only the good ones
    g1, g2 = setpoint(gcs), setpoint(gcs)
    assert gate(g1 + unsigned + b"junk" + good[0] + g2) == g1 + g2
    assert d["not_a_frame"] == 1


def test_old_new_stream_is_refused_and_streams_are_per_link_id():
    """The spec's stream is (link id, sysid, compid): two GCS links interleave without
    tripping each other's replay check; a replay on one is refused on that one only."""
    gate = GcsGate(KEY)
    now = mavlink_timestamp()  # the gate compares new streams with the wall clock: not mavlink_timestamp() (import time)
    a = pymav(link_id=0, ts=now)
    b = pymav(link_id=7, ts=now - 30 * TICKS_PER_SECOND)  # a slower clock, within a minute
    fa = [setpoint(a, i) for i in range(20)]
    fb = [setpoint(b, i) for i in range(20)]
    for x, y in zip(fa, fb):
        assert gate(x) is x and gate(y) is y
    assert gate.streams == 2
    assert gate(fa[-1]) is None and gate(fb[-1]) is None
    assert gate.counts.dropped["replayed"] == 2
    c = pymav(link_id=9, ts=now - 120 * TICKS_PER_SECOND)  # a new stream two minutes behind
    assert gate(setpoint(c)) is None and gate.counts.dropped["old_timestamp"] == 1
    assert gate(setpoint(a)) is not None  # stream a goes on


def test_forged_future_timestamp_cannot_lock_the_real_sender_out():
    gate = GcsGate(KEY)
    gcs = pymav()
    assert gate(setpoint(gcs)) is not None
    raw = bytearray(setpoint(gcs))
    raw[-12:-6] = (gcs.signing.timestamp + 10**9).to_bytes(6, "little")  # no key: the signature is stale
    assert gate(bytes(raw)) is None and gate.counts.dropped["bad_signature"] == 1
    assert gate(setpoint(gcs)) is not None


def test_unknown_link_ids_are_dropped_when_the_config_lists_them():
    gate = GcsGate(KEY, link_ids=(0, 1))
    assert gate(setpoint(pymav(link_id=1))) is not None
    assert gate(setpoint(pymav(link_id=5))) is None
    assert gate(setpoint(pymav(key=OTHER, link_id=5))) is None
    assert gate.counts.dropped["unknown_link"] == 1 and gate.counts.dropped["bad_signature"] == 1


def test_unsigned_policy_local_signs_for_a_local_gcs_and_pymavlink_accepts_it():
    vehicle = pymav(key=KEY, sysid=1, compid=1)  # a receiver with the key
    local = GcsGate(KEY, policy="local", local=True, initial_timestamp=mavlink_timestamp())
    out = local(setpoint(pymav(key=None)))
    assert out is not None and out[2] & 1 and out[-13] == LINK_ON_BEHALF
    msg = vehicle.parse_char(out)
    assert msg is not None and msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED"
    assert local.counts.signed_on_behalf == 1
    # signed frames are still checked, SETUP_SIGNING still dropped
    assert local(setpoint(pymav(key=OTHER))) is None
    assert local(setup_signing_frame(pymav(key=None))) is None
    # the same policy on a link other machines can reach: unsigned frames are dropped
    remote = GcsGate(KEY, policy="local", local=False)
    assert remote(setpoint(pymav(key=None))) is None and remote.counts.dropped["unsigned"] == 1
    # the default
    assert GcsGate(KEY)(setpoint(pymav(key=None))) is None


def test_setup_signing_is_dropped_from_both_sides_without_a_key_too():
    for gate in (GcsGate(None), VehicleGate()):
        mav = pymav(key=None)
        hb = M.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(mav)
        assert gate(hb) is hb
        ss = setup_signing_frame(mav)
        assert gate(ss) is None and gate(hb + ss + hb) == hb + hb
        broken = bytearray(ss)
        broken[20] ^= 1  # a damaged SETUP_SIGNING is garbage, but it holds key bytes: dropped too
        assert gate(hb + bytes(broken)) == hb
        assert gate.counts.dropped["setup_signing"] == 2 and gate.counts.dropped["not_a_frame"] == 1


def test_ten_thousand_bad_frames_none_pass_quickly():
    """The in-process half of the flood test (the process one is slow-marked)."""
    rng = random.Random(2024)
    gate = GcsGate(KEY)
    gcs = pymav()
    captured = [setpoint(gcs, i) for i in range(100)]
    for c in captured:
        assert gate(c) is not None
    bad = []
    for i in range(10_000):
        k = i % 4
        if k == 0:
            f = bytearray(setpoint(gcs, 999.0))
            gcs.signing.timestamp -= 1  # never sent: keep the GCS's own stream in step
            f[-rng.randint(1, 6)] ^= 1 << rng.randrange(8)
            bad.append(bytes(f))
        elif k == 1:
            bad.append(setpoint(pymav(key=OTHER, ts=mavlink_timestamp() + i), 999.0))
        elif k == 2:
            bad.append(rng.choice(captured))
        else:
            bad.append(setpoint(pymav(key=None), 999.0))
    assert all(gate(f) is None for f in bad)
    d = gate.counts.dropped
    assert d["bad_signature"] == 5000 and d["replayed"] == 2500 and d["unsigned"] == 2500


def test_gated_link_filters_and_counts():
    class Fake:
        def __init__(self, items):
            self.items = list(items)

        def recv_one(self):
            return self.items.pop(0) if self.items else None

        def recv(self, limit=64):
            out = [(d, ("127.0.0.1", 1)) for d in self.items[:limit]]
            del self.items[:limit]
            return out

        def counters(self):
            return {"rx_datagrams": 0}

    gcs = pymav()
    good = setpoint(gcs)
    link = GatedLink(Fake([setpoint(pymav(key=None))] * 3 + [good]), GcsGate(KEY))
    assert link.recv_one() == good and link.recv_one() is None
    assert link.counters()["dropped"]["unsigned"] == 3


# -- the set-up the daemon makes ----------------------------------------------------------------

def test_setup_from_config_relative_paths_and_state(tmp_path):
    (tmp_path / "guard.key").write_text("my passphrase\n")
    (tmp_path / "guard.key").chmod(0o600)
    cfg = GuardConfig.from_dict({"signing": {"key_file": "guard.key", "link_ids": [0, 3]}})
    sig = setup(None, None, None, cfg.signing, str(tmp_path), local_link=True)
    assert sig.key == passphrase_to_key("my passphrase") and sig.warnings == []
    assert sig.state.path == str(tmp_path / "guard.key.state") and os.path.exists(sig.state.path)
    assert sig.gcs_gate.link_ids == {0, 3} and sig.gcs_gate.policy == "reject"
    info = sig.info()
    assert "my passphrase" not in repr(info) and KEY.hex() not in repr(info)
    again = setup(None, None, None, cfg.signing, str(tmp_path), local_link=True)
    assert again.start_timestamp >= sig.start_timestamp + margin_ticks(10.0)
    with pytest.raises(SigningError, match="not both"):
        setup("00" * 32, str(tmp_path / "guard.key"), None, cfg.signing, None, True)
    hexed = setup("00" * 32, None, None, GuardConfig().signing, None, True)
    assert hexed.state is None and any("no signing state" in w for w in hexed.warnings)
    none = setup(None, None, None, GuardConfig().signing, None, True)
    assert none.key is None and none.gcs_gate.verifier is None


def test_verifier_state_is_per_stream_tuple():
    v = Verifier(KEY)
    for link in (0, 1, 2):
        assert v.verify(sign_frame(setpoint(pymav(key=None)), KEY, link, mavlink_timestamp())).value == "ok"
    assert set(v.streams) == {(255, 190, 0), (255, 190, 1), (255, 190, 2)}
