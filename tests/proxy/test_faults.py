"""Faults on the link through the real stack: the guard survives each with no false flag,
no crash, recordings that read back, and the vehicle's tracking error Upsilon_p as
without the fault.

    scripted GCS -> guard -> fault relay -> mock PX4 vehicle (the paper's rigid body)

Each flight is the paper's circle at ``--speed 1``, no attack, no AUD (every attack or AUD
flag is a false alarm), the guard compensating.  The faults (``mavguard.faults``):
(a) 20 % loss, 20 % reordering (5-40 ms) and 20 % duplication of the telemetry between
vehicle and guard; (b) a vehicle reboot (the mock stopped and started again where it was,
its clock from 0, the GCS taking OFFBOARD again); (c) the GCS restarted on a new port;
(d) the guard restarted on its ports; (e) the vehicle's telemetry silent for 10 s, and
the whole vehicle link silent for 10 s.

Upsilon_p is compared with the same flight without the fault over the flight, and where a
fault stops the vehicle's setpoints (b, d, the link silent both ways) outside the fault
and the vehicle's return to the circle (``EXCLUDE_AFTER``): a vehicle that did not get
its setpoints did not follow them, whoever guards the link.

    python -m pytest tests/proxy/test_faults.py -q -s      (prints the figures)
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest

from mavguard.recording import iter_mcap_records
from mavguard.faults.gcs import FaultGcs, mission_samples
from mavguard.faults.recordings import check_recordings
from mavguard.faults.stack import start_fault_stack

pytestmark = pytest.mark.slow

SPEED = 1.0
T_END = 22.0  # flight time [s]: the circle from t0 = 3 s
FAULT_AT = 7.0
EXCLUDE_AFTER = 5.0  # s after the setpoints came back: PX4 left OFFBOARD after 1 s without them (COM_OF_LOSS_T) and returns to the circle
TOLERANCE = 0.02  # m


class Fault:
    """Triggered once from the GCS's loop at flight time ``at``; ``action`` runs in a thread
    (a process restart must not stop the GCS's stream)."""

    def __init__(self, at: float, action):
        self.at = at
        self.action = action
        self.thread = None
        self.result: dict = {}
        self.error = None

    def hook(self, t: float) -> None:
        if self.thread is None and t >= self.at:
            self.result["t_fault"] = t
            self.result["wall_fault"] = time.monotonic()
            self.thread = threading.Thread(target=self._run, daemon=True)
            self.thread.start()

    def _run(self):
        try:
            self.action(self.result)
        except BaseException as exc:  # reported by the test
            self.error = exc

    def join(self):
        if self.thread is not None:
            self.thread.join(30)
            assert not self.thread.is_alive(), "the fault's action did not finish in 30 s"
        if self.error is not None:
            raise self.error


def fly(work, fault_factory=None, *, t_end=T_END, gcs_factory=None, **stack_kw) -> dict:
    """One flight; ``fault_factory(stack, gcs_box) -> Fault``.  Returns the figures."""
    st = start_fault_stack(work, speed=SPEED, duration=t_end + 5, **stack_kw)
    box = {}
    try:
        fault = fault_factory(st, box) if fault_factory is not None else None
        gcs = FaultGcs(st.gcs_url, speed_hint=SPEED)
        box["gcs"] = gcs
        hook = (lambda t: fault.hook(t)) if fault is not None else (lambda t: None)
        try:
            log = gcs.fly_with(st.lead_in.at, t_end, hook)
            if fault is not None:
                fault.join()
        finally:
            gcs.close()
    finally:
        final = st.stop()
    samples = mission_samples(log.samples, gcs.clock)
    flags = [f for s in final["guards"] for f in (s or {}).get("flags", [])]
    recs = [check_recordings(mcap, tlog, s) for (g, mcap, tlog), s in zip(st.guards, final["guards"])]
    return {"stack": st, "final": final, "log": log, "samples": samples, "flags": flags,
            "false_flags": [f for f in flags if f["flag"] != 0], "recordings": recs,
            "fault": None if fault is None else fault.result, "t0": st.t0, "t_end": t_end,
            "lead": st.lead_in}


def upsilon(res, start=None, end=None, exclude=()) -> float:
    """Mean |p - p_d| over the GCS's samples from ``start`` (t0 + 1) to ``end``, outside ``exclude``."""
    lead = res["lead"]
    a = res["t0"] + 1.0 if start is None else start
    b = res["t_end"] if end is None else end
    err = [math.dist(p, lead.at(t)[0]) for t, p, *_ in res["samples"]
           if a <= t <= b and not any(x0 <= t <= x1 for x0, x1 in exclude)]
    assert len(err) > 100, f"only {len(err)} samples to judge"
    return float(np.mean(err))


def error_profile(res, a, b, step=1.0) -> str:
    """Mean |p - p_d| per ``step`` s from a to b (where a fault's effect shows)."""
    lead, out = res["lead"], []
    k = a
    while k < b:
        e = [math.dist(p, lead.at(t)[0]) for t, p, *_ in res["samples"] if k <= t < k + step]
        out.append(f"{k:g}:{np.mean(e):.3f}" if e else f"{k:g}:-")
        k += step
    return " ".join(out)


def assert_guard_healthy(res):
    for s in res["final"]["guards"]:
        assert s is not None, "a guard gave no stopped line (crashed?)"
        assert s["reason"].startswith("signal"), s["reason"]
        assert s["guard"]["stage_errors"] == 0
    for g, _, _ in res["stack"].guards:
        assert g.proc.returncode == 0, (g.proc.returncode, g.stderr_text()[-2000:])
        assert "Traceback" not in g.stderr_text()
    assert res["false_flags"] == [], res["false_flags"]


@pytest.fixture(scope="module")
def baseline(tmp_path_factory):
    res = fly(tmp_path_factory.mktemp("baseline"))
    assert_guard_healthy(res)
    res["upsilon"] = upsilon(res)
    print(f"\nbaseline: Upsilon_p {res['upsilon']:.4f} m, flags {res['flags']}, recordings {res['recordings']}")
    return res


def _report(name, res, base, exclude=()):
    u = upsilon(res)
    ub = base["upsilon"] if not exclude else upsilon(base, exclude=exclude)
    ue = upsilon(res, exclude=exclude) if exclude else u
    v = res["final"]["guards"][-1]["vehicles"].get("1", {})
    print(f"\n{name}: flags {[(f['t'], f['flag']) for f in res['flags']]}; Upsilon_p {u:.4f} m "
          f"(baseline {base['upsilon']:.4f})" + (f", outside {exclude}: {ue:.4f} m (baseline {ub:.4f})" if exclude else "")
          + f"; telemetry {v.get('telemetry_rate_hz')} Hz; recordings {res['recordings']}; fault {res['fault']}")
    print("  error by second: " + error_profile(res, res["t0"], res["t_end"]))
    return ue, ub


def test_telemetry_loss_reordering_and_duplication(baseline, tmp_path):
    def fault(st, box):
        return Fault(FAULT_AT, lambda r: r.update(st.relay.faults(a2b={"loss": 0.2, "reorder": 0.2, "dup": 0.2})))

    res = fly(tmp_path, fault)
    relay = res["final"]["relay"]["counters"]["a2b"]
    ue, ub = _report("loss/reorder/dup", res, baseline)
    print(f"relay: {relay}; guard vehicle 1: out_of_order {res['final']['guards'][0]['vehicles']['1'].get('out_of_order')}")
    assert_guard_healthy(res)
    assert relay["lost"] > 300 and relay["reordered"] > 300 and relay["duplicated"] > 300
    assert abs(ue - ub) <= TOLERANCE


def test_vehicle_reboot_mid_flight(baseline, tmp_path):
    def fault(st, box):
        def reboot(r):
            gcs = box["gcs"]
            last = gcs.log.samples[-1]
            r["stopped"], r["ready"] = st.reboot_vehicle(last[1])
            r["restart_s"] = round(r["ready"] - r["stopped"], 3)
        return Fault(FAULT_AT, reboot)

    res = fly(tmp_path, fault)
    f = res["fault"]
    t_back = f["t_fault"] + (f["ready"] - f["wall_fault"]) * SPEED
    exclude = [(f["t_fault"], t_back + EXCLUDE_AFTER)]
    ue, ub = _report("vehicle reboot", res, baseline, exclude)
    s = res["final"]["guards"][0]
    v = s["vehicles"]["1"]
    print(f"guard: reboots {v.get('reboots')}, vehicle back {t_back - f['t_fault']:.2f} s after the fault")
    assert_guard_healthy(res)
    assert v.get("reboots", 0) >= 1
    assert abs(ue - ub) <= TOLERANCE


def test_gcs_restart_from_a_new_port(baseline, tmp_path):
    """The GCS's process ends (its socket closes) and a new one starts on a new port.
    ``gcs_address = "127.0.0.1"``: a port of this host may take over, ``retrust_after``
    0.5 s after the old one went silent (the default 10 s is a 10 s outage: docs/security.md)."""
    # the flight in two GCS lives: fly until the fault, then a new GCS flies to the end
    st = start_fault_stack(tmp_path, speed=SPEED, duration=T_END + 5,
                           config_sections={"link": {"gcs_address": "127.0.0.1", "retrust_after": 0.5}})
    try:
        g1 = FaultGcs(st.gcs_url, speed_hint=SPEED)
        t_fault = {}
        log1 = g1.fly(st.lead_in.at, FAULT_AT)
        t_fault["t"], t_fault["wall"] = g1.clock.now(time.monotonic()), time.monotonic()
        old_port = g1.link.local_address[1]
        g1.close()
        g2 = FaultGcs(st.gcs_url, speed_hint=SPEED)
        new_port = g2.link.local_address[1]
        log2 = g2.fly(st.lead_in.at, T_END)
        g2.close()
    finally:
        final = st.stop()
    res = {"stack": st, "final": final, "flags": [f for s in final["guards"] for f in s.get("flags", [])],
           "t0": st.t0, "t_end": T_END, "lead": st.lead_in,
           "samples": log1.samples + log2.samples}
    res["false_flags"] = [f for f in res["flags"] if f["flag"] != 0]
    res["recordings"] = [check_recordings(m, t, s) for (g, m, t), s in zip(st.guards, final["guards"])]
    t_back = log2.samples[0][0]
    res["fault"] = {"t_fault": t_fault["t"], "old_port": old_port, "new_port": new_port,
                    "new_gcs_served_after_s": round(t_back - t_fault["t"], 3)}
    exclude = [(t_fault["t"], t_back + EXCLUDE_AFTER)]
    ue, ub = _report("GCS restart", res, baseline, exclude)
    link = final["guards"][0].get("link", {})
    print(f"guard link: {link.get('gcs')}")
    assert_guard_healthy(res)
    assert link["gcs"]["trusted"] == f"127.0.0.1:{new_port}"
    assert t_back - t_fault["t"] <= 0.5 + 1.5  # retrust_after, then the new GCS's next HEARTBEAT (1 Hz)
    assert abs(ue - ub) <= TOLERANCE


def test_guard_restart_mid_flight_resumes_within_2_s(baseline, tmp_path):
    def fault(st, box):
        def restart(r):
            r["stopped"], r["ready"] = st.restart_guard()
            r["restart_s"] = round(r["ready"] - r["stopped"], 3)
        return Fault(FAULT_AT, restart)

    res = fly(tmp_path, fault)
    st, f = res["stack"], res["fault"]
    old = [d["t_vehicle"] for _, _, d in iter_mcap_records(st.guards[0][1], ["/guard/estimate"])]
    new = [d["t_vehicle"] for _, _, d in iter_mcap_records(st.guards[1][1], ["/guard/estimate"])]
    resume = new[0] - old[-1]
    f["resume_s"] = round(resume, 3)
    t_back = f["t_fault"] + (f["ready"] - f["wall_fault"]) * SPEED
    exclude = [(f["t_fault"], t_back + EXCLUDE_AFTER)]
    ue, ub = _report("guard restart", res, baseline, exclude)
    assert_guard_healthy(res)
    assert resume <= 2.0
    assert abs(ue - ub) <= TOLERANCE


@pytest.mark.parametrize("both_ways", [False, True], ids=["telemetry", "both-ways"])
def test_vehicle_link_silent_for_10_s(baseline, tmp_path, both_ways):
    def fault(st, box):
        def silence(r):
            doc = {"silent": True}
            st.relay.faults(a2b=doc, **({"b2a": doc} if both_ways else {}))
            r["silent_from"] = time.monotonic()
            deadline = time.monotonic() + 10.0 / SPEED
            while time.monotonic() < deadline:  # bounded: the silence's own length
                time.sleep(min(0.05, max(0.0, deadline - time.monotonic())))
            doc = {"silent": False}
            st.relay.faults(a2b=doc, **({"b2a": doc} if both_ways else {}))
            r["silent_s"] = round(time.monotonic() - r["silent_from"], 3)
        return Fault(FAULT_AT - 2.0, silence)

    t_end = T_END + (4.0 if both_ways else 0.0)
    res = fly(tmp_path, fault, t_end=t_end)
    f = res["fault"]
    exclude = [(f["t_fault"], f["t_fault"] + 10.0 + EXCLUDE_AFTER)] if both_ways else []
    ue, ub = _report(f"vehicle link silent 10 s ({'both ways' if both_ways else 'telemetry'})", res, baseline,
                     exclude)
    assert_guard_healthy(res)
    assert abs(ue - ub) <= TOLERANCE
