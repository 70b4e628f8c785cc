"""Two vehicles on one link, one of them attacked: only that one is flagged and compensated.

    GCS (FleetGcs, sysid 255) --> mavguard proxy --compensate --> mux --+--> vehicle 1
                                                                        +--> attacker --> vehicle 2

One guard endpoint towards the vehicles; the multiplexer (``mavguard.testing_fleet``) hands each
frame from the guard to the vehicle of its target_system and everything from the
vehicles to the guard.  Both vehicles (PX4 face, the paper's rigid body, sysids 1 and 2)
fly the paper's circle (vehicle 1 one metre further north); the attacker on vehicle 2's
leg adds the paper's bias from 5 s.  Run with ``-s`` for the figures:

    python -m pytest tests/proxy/test_two_vehicles.py -q -s
"""

from __future__ import annotations

import time

import pytest

from mavguard import sched
from mavguard.gcs import LeadIn, tracking_metrics
from mavguard.recording import iter_mcap_records
from mavguard.proxy.daemon import last_transitions
from mavguard.proxy.detect import Estimators
from mavguard.proxy.status import StatusStage
from mavguard.testing import DEFAULT_RAMP, default_t0, flag_sequence, shifted_scenario, start_guard
from sitl_mock.scenario import load_scenario
from sitl_mock.testing import start_attacker, start_vehicle

from .helpers import Harness, heartbeat, lpn
from mavguard.testing_fleet import FleetGcs, Router, read_capture, start_mux

SPEED = 3.0
END = 12.0  # paper s: the bias from 5 s acts alone (paper-bias's disturbance starts at 15 s)
NORTH = 1.0  # vehicle 1's circle is this far north of vehicle 2's


class _Shifted:
    def __init__(self, lead: LeadIn, dx: float):
        self.lead, self.dx = lead, dx

    def at(self, t):
        p, v, a = self.lead.at(t)
        return (p[0] + self.dx, p[1], p[2]), v, a


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["monitor", "compensate"])
def test_two_vehicles_one_attacked_only_it_is_flagged_and_compensated(mode, tmp_path):
    t0 = default_t0(SPEED)
    sc = load_scenario("paper-bias")
    sc_file = shifted_scenario("paper-bias", t0, tmp_path)
    lead2 = LeadIn(sc.trajectory, t0, DEFAULT_RAMP)
    lead1 = _Shifted(lead2, NORTH)
    onset = sc.attack.onset + t0
    t_end = t0 + END
    capture = tmp_path / "mux.jsonl"
    mcap = tmp_path / "g.mcap"
    procs: dict = {}
    final: dict = {}
    w0 = time.monotonic()
    try:
        procs["guard"] = start_guard("udpin:127.0.0.1:0", mode=mode, record=mcap, realtime=10)
        procs["mux"] = mux = start_mux(procs["guard"].vehicle_port, [1, 2], capture)
        procs["attacker"] = atk = start_attacker(
            "udpin:127.0.0.1:0", upstream=f"udpout:127.0.0.1:{mux.leg_port(2)}", scenario=str(sc_file),
            log=tmp_path / "attack.jsonl", speed_hint=SPEED)
        down = int(atk.ready["downstream"].rsplit(":", 1)[1])
        for sysid, link in ((1, mux.leg_port(1)), (2, down)):
            procs[f"vehicle{sysid}"] = start_vehicle(
                "px4", speed=SPEED, link=f"udpout:127.0.0.1:{link}", scenario=str(sc_file), airborne=True,
                initial_position=(lead2.start_position[0] + (NORTH if sysid == 1 else 0.0),
                                  *lead2.start_position[1:]),
                extra_args=["--sysid", str(sysid)])
        rt = sched.realtime(10) is None
        try:
            with FleetGcs(procs["guard"].client_url, speed_hint=SPEED) as gcs:
                fleet = gcs.fly({1: (lead1.at, t_end), 2: (lead2.at, t_end)}, timeout=45.0)
        finally:
            if rt:
                sched.normal()
    finally:
        for name in ("vehicle1", "vehicle2", "attacker", "mux", "guard"):
            if name in procs:
                final[name] = procs[name].stop()
    wall = time.monotonic() - w0

    g = final["guard"]
    assert g is not None, "the guard gave no summary"
    flags = {s: [f for f in g["flags"] if f["sysid"] == s] for s in (1, 2)}
    veh = g["vehicles"]
    assert set(veh) == {"1", "2"}
    sent = {s: [d for _, d in fleet[s].sent] for s in (1, 2)}
    got = read_capture(capture)
    same1 = sum(1 for d in got.get(1, []) if d in set(sent[1]))
    sent2 = set(sent[2])
    changed2 = sum(1 for d in got.get(2, []) if d not in sent2)
    m = {s: tracking_metrics(fleet[s].log.samples, lambda t, L=(lead1 if s == 1 else lead2): L.at(t)[0],
                             onset, t_end) for s in (1, 2)}
    first2 = next((f["t"] for f in flags[2] if f["flag"] in (1, 3) and f["t"] >= onset), None)
    rec_flags = {}
    for _, _, doc in iter_mcap_records(mcap, ["/guard/flag"]):
        rec_flags.setdefault(doc["sysid"], set()).add(doc["flag"])
    atk_c = final["attacker"]["counters"]
    texts = {s: [t for _, _, t, _, c in fleet[s].log.statustext if c == 191] for s in (1, 2)}
    rates = {s: veh[str(s)]["telemetry_rate_hz"] for s in (1, 2)}
    kp_src = {s: (veh[str(s)].get("model") or {}).get("kp", {}).get("source") for s in (1, 2)}
    print(f"\ntwo vehicles, one link, {mode} ({wall:.1f} s wall, speed {SPEED:g}): "
          f"vehicle 1 flags {[(round(f['t'] - t0, 2), f['flag']) for f in flags[1]]}, "
          f"{veh['1']['steps']} estimator steps, {veh['1']['rewritten']} rewritten, "
          f"{same1}/{len(got.get(1, []))} setpoints at its leg byte-identical to the GCS's ({len(sent[1])} sent), "
          f"Y_p {m[1]['mae_p']:.4f} m; vehicle 2 flags "
          f"{[(round(f['t'] - t0, 2), f['flag'], f['compensated']) for f in flags[2]]}, detected "
          f"{None if first2 is None else round(first2 - onset, 2)} s after onset, {veh['2']['rewritten']} rewritten, "
          f"{changed2}/{len(got.get(2, []))} setpoints at its leg not the GCS's, attacker tampered "
          f"{atk_c.get('setpoints_tampered')}, Y_p from onset {m[2]['mae_p']:.4f} m; recorded flags {rec_flags}; "
          f"guard STATUSTEXT as each vehicle {texts}; telemetry {rates} Hz; kp from {kp_src}; "
          f"mux {final['mux']['counters'] if final['mux'] else None}")

    # vehicle 1: never flagged, never touched; every setpoint the GCS sent it reached it as sent
    assert [f["flag"] for f in flags[1] if f["flag"] != 0] == []
    assert veh["1"]["steps"] > 100 and veh["1"]["rewritten"] == 0
    assert len(got[1]) >= len(sent[1]) - 2 and same1 == len(got[1]), "vehicle 1 got setpoints the GCS did not send"
    assert rec_flags.get(1, {0}) == {0}
    assert m[1]["mae_p"] < 0.05
    assert not [t for t in texts[1] if "attack" in t.lower()], "vehicle 1 was reported attacked"
    # vehicle 2: attacked, flagged within 1 s; compensated, or (monitoring) carried away
    assert atk_c["setpoints_tampered"] > 100
    assert flag_sequence(flags[2]) == [0, 1]
    assert first2 is not None and first2 - onset <= 1.0
    assert 1 in rec_flags.get(2, set())
    assert any("attack" in t.lower() for t in texts[2]), "the GCS got no alert as vehicle 2"
    if mode == "compensate":
        assert any(f["compensated"] for f in flags[2])
        assert veh["2"]["rewritten"] > 100 and changed2 > 100
        assert m[2]["mae_p"] <= 0.05
    else:
        assert veh["2"]["rewritten"] == 0 and changed2 == 0
        assert m[2]["mae_p"] >= 1.0
    # both: the guard's telemetry requests reached each vehicle (routed by target_system)
    for s in (1, 2):
        assert rates[s] == pytest.approx(50.0, rel=0.05)
    assert final["mux"]["counters"]["frames_unknown_target"] == 0
    assert g["guard"]["stage_errors"] == 0


# --------------------------------------------------------------------------------------
# in process: the multiplexer's rule, the status and the summary with several vehicles
# --------------------------------------------------------------------------------------

def test_router_sends_each_frame_to_its_target_system_and_broadcasts_the_rest():
    from .helpers import pack, setpoint
    from pymavlink.dialects.v20 import ardupilotmega as M

    r = Router([1, 2])
    to1, to2 = setpoint(target=1), setpoint(target=2)
    hb = heartbeat(sysid=255, mav_type=6, autopilot=8)
    req = pack(M.MAVLink_param_request_read_message(2, 1, b"MPC_XY_P", -1), 255, 191)
    (leg, data, _), = r.route(to1)
    assert leg == 1 and data is to1  # a datagram for one vehicle passes as it is
    legs = {s: data for s, data, _ in r.route(to1 + hb + to2 + req)}
    assert legs == {1: to1 + hb, 2: hb + to2 + req}
    assert r.route(setpoint(target=7)) == [] and r.counters["frames_unknown_target"] == 1


def test_status_reports_the_worst_vehicle_at_top_and_each_under_vehicles():
    """Vehicle 1 at 50 Hz, vehicle 2 at 10 Hz: the document's rate is 10 Hz (before: the
    first vehicle's, 50 Hz, which hid the starving one)."""
    lines = []
    est = Estimators(lambda mode: None, "monitor")
    st = StatusStage(est, 0.0, write=lines.append)
    h = Harness([st])
    h.from_vehicle(heartbeat(sysid=1), heartbeat(sysid=2))
    for k in range(150):
        t = 1.0 + k * 0.02
        frames = [lpn(t, sysid=1)] + ([lpn(t, sysid=2)] if k % 5 == 0 else [])
        h.from_vehicle(*frames)
    doc = st.emit()
    assert doc["vehicles"]["1"]["telemetry_rate_hz"] == pytest.approx(50.0)
    assert doc["vehicles"]["2"]["telemetry_rate_hz"] == pytest.approx(10.0)
    assert doc["telemetry_rate_hz"] == pytest.approx(10.0)
    assert "sys 1 " in lines[-1] and "sys 2 " in lines[-1]


def test_summary_keeps_each_vehicles_newest_transitions():
    """A vehicle whose flag flickers 600 times must not push the other's one transition out."""
    trs = [(2, 1.0, 1, False)] + [(1, 2.0 + k, k % 2, False) for k in range(600)]
    kept = last_transitions(trs, keep=500)
    assert kept[0] == (2, 1.0, 1, False)
    assert len(kept) == 501 and kept[1:] == trs[101:]
