"""The echo as evidence through the real stack: scripted GCS -> mavguard -> attacker -> mock vehicle.

Real processes on loopback with ephemeral ports (``mavguard.testing.start_stack``), stopped by
the stack.  Each flight is a few seconds: the paper's circle at ``--speed 2``, the paper's bias
attack on the setpoints from 1 s after the circle starts, the telemetry untampered.  The guard
asks for the echo at its default 10 Hz.  Acceptance (issue 11): the tampering is flagged by the
echo within two echo periods of onset, none before; nothing in an untampered flight; the
recording shows the echo evidence (``/guard/echo``) apart from the model's (``/guard/flag``).

    python -m pytest tests/proxy/test_echo_e2e.py -q -s     # prints the figures

At ``--speed 5`` the PX4 flights failed in 2 of 6 runs on an idle machine: one stage batch
of the guard's own of ~170 ms wall (docs/echo.md, the timing verdicts) is 0.85 s of vehicle
time there, a stale setpoint stream PX4 nearly drops out of OFFBOARD for; at 2x it is 0.34
s, and 8 of 8 runs passed (2 of them with a busy loop on each core).
"""

from __future__ import annotations

import json
import time

import pytest

from mavguard.recording import iter_mcap_records
from mavguard.testing import fly_scenario, start_stack

pytestmark = pytest.mark.slow

SPEED = 2.0  # at 5x, a stage batch of ~170 ms (the guard's own, docs/echo.md) was 0.85 s of vehicle time: flaky
ECHO_PERIOD = 0.1  # the guard's default --echo-rate 10 Hz
ONSET = 1.0  # paper seconds after the circle starts
# each face's stock controller (sitl_mock.px4, sitl_mock.arducopter): the echo is theirs
# (PX4's vehicle_local_position_setpoint, ArduCopter's moving guided target)
PLANTS = {"px4": "px4", "ardupilot": "arducopter"}
SCENARIO = """
name = "echo-{kind}"
description = "the paper's circle for 3 s; the paper's bias attack from 1 s ({kind})"
frame = "enu"
duration = 3.0
plant = "rigid-body"

[trajectory]
kind = "circle"
radius = 0.75
omega = 0.6283185307179586
center = [0.0, 0.0, 1.0]
fields = "pva"
rate = 50.0
{attack}
"""
ATTACK = """
[attack]
onset = {onset}
kind = "bias"
varpi = [0.5, 0.6, 0.0]
delta_inf = [5.0, 5.0, 5.0]
"""


@pytest.fixture(scope="module")
def flights(tmp_path_factory):
    cache = {}

    def fly(autopilot: str, tampered: bool):
        key = (autopilot, tampered)
        if key in cache:
            return cache[key]
        d = tmp_path_factory.mktemp(f"echo-{autopilot}-{'tampered' if tampered else 'clean'}")
        kind = "bias" if tampered else "none"
        sc = d / f"echo-{kind}.toml"
        sc.write_text(SCENARIO.format(kind=kind, attack=ATTACK.format(onset=ONSET) if tampered else ""))
        t_wall = time.monotonic()
        st = start_stack(scenario=str(sc), autopilot=autopilot, speed=SPEED,
                         mode="compensate" if tampered else "monitor", work_dir=d, record=d / "g.mcap",
                         vehicle_kwargs={"setpoint_log": str(d / "vehicle.jsonl"), "plant": PLANTS[autopilot]})
        try:
            res = fly_scenario(st)
        finally:
            st.stop()
        res["wall"] = time.monotonic() - t_wall
        res["dir"] = d
        res["echo"] = res["guard"]["vehicles"]["1"]["echo"]
        res["echo_records"] = [doc for _, _, doc in iter_mcap_records(d / "g.mcap", topics=["/guard/echo"])]
        res["flag_records"] = [doc for _, _, doc in iter_mcap_records(d / "g.mcap", topics=["/guard/flag"])]
        if tampered:
            res["first_applied"] = _first_tampered_setpoint_applied(d / "attack.jsonl", d / "vehicle.jsonl")
        cache[key] = res
        return res

    return fly


def _first_tampered_setpoint_applied(attack_log, vehicle_log) -> float:
    """The vehicle time at which the vehicle took the first tampered setpoint: the attacker
    logs the float32 values it sent, the vehicle the values it received, with its own clock."""
    tampered = set()
    for line in open(attack_log):
        rec = json.loads(line)
        if rec.get("event") == "tamper":
            tampered.add((rec["sysid"], rec["compid"], rec["seq"], rec["tampered"]["x"]))
    for line in open(vehicle_log):
        rec = json.loads(line)
        if (rec["sysid"], rec["compid"], rec["seq"], rec.get("x")) in tampered and rec["accepted"]:
            return rec["t"]
    raise AssertionError("no tampered setpoint reached the vehicle")


def _report(res) -> str:
    e = res["echo"]
    return (f"{res['autopilot']} {res['mode']} ({res['wall']:.1f} s wall): echoes {e['echoes']} at "
            f"{e['measured_hz']} Hz, matched {e['matched']}, mismatched {e['mismatched']}, timing {e['timing']} "
            f"(delay up to {e['timing_delay_max_s']:.3f} s), skipped {e['skipped']}, "
            f"first mismatch {e['first_mismatch_t']}, delay {e['delay_ms']} ms, max excess {e['max_excess']:.4g}")


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_untampered_flight_has_no_echo_mismatch(flights, autopilot):
    res = flights(autopilot, False)
    print("\n" + _report(res))
    e = res["echo"]
    # (a setpoint the loaded mock took late is "timing", a warning, not a change: docs/echo.md)
    assert e["mismatched"] == 0 and e["evidence"] is False
    assert 8.0 <= e["measured_hz"] <= 12.0  # the guard asked for 10 Hz and got it
    # most of the flight judged: about 0.8 s of lead-in before the first setpoint is in the window
    assert e["matched"] >= 0.5 * (res["t0"] + 3.0) / ECHO_PERIOD, e
    assert not any(r["status"] == "mismatch" for r in res["echo_records"])
    assert not any("CHANGED ON THE LINK" in str(s) for s in res["statustext"])


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_setpoint_tampering_is_flagged_by_the_echo_within_two_periods_and_not_before(flights, autopilot):
    res = flights(autopilot, True)
    print("\n" + _report(res) + f"; first tampered setpoint applied at {res['first_applied']:.3f}, "
          f"scheduled onset {res['onset']:.3f}")
    e = res["echo"]
    first_applied = res["first_applied"]
    first = e["first_mismatch_t"]
    assert first is not None and e["evidence"] is True
    mism = [r for r in res["echo_records"] if r["status"] == "mismatch"]
    assert min(r["t_vehicle"] for r in mism) == first
    assert first >= first_applied  # none before the first tampered setpoint reached the vehicle
    assert first - first_applied <= 2 * ECHO_PERIOD
    assert first - res["onset"] <= 2 * ECHO_PERIOD
    # every echo judged after the tampering reached the vehicle is a mismatch (compensating or not)
    after = [r for r in res["echo_records"] if r["t_vehicle"] >= first and r["status"] in ("match", "mismatch")]
    assert after and all(r["status"] == "mismatch" for r in after)
    assert any("CHANGED ON THE LINK" in str(s) for s in res["statustext"])  # the GCS was told


def test_recording_shows_the_echo_evidence_apart_from_the_models(flights):
    res = flights("px4", True)
    echo, flag = res["echo_records"], res["flag_records"]
    assert echo and flag
    assert {"status", "evidence", "excess", "candidates", "t_vehicle", "sysid"} <= set(echo[0])
    assert "flag" not in echo[0] and "evidence" not in flag[0]  # two channels, two kinds of evidence
    first = res["echo"]["first_mismatch_t"]
    standing = [r for r in echo if r["t_vehicle"] >= first]
    assert standing[0]["status"] == "mismatch" and standing[0]["excess"] > 0.0
    assert all(r["evidence"] for r in standing)
    # the model's flag is there too, on its own channel and its own clock
    assert any(r["flag"] in (1, 3) for r in flag)


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_an_attack_the_echo_shows_is_never_taken_for_a_model_mismatch(flights, autopilot):
    """proxy/mismatch.py: the model's attack evidence with an echo that shows the change stays
    an attack, through the real stack; the untampered flight says no mismatch either."""
    for tampered in (True, False):
        res = flights(autopilot, tampered)
        events = [doc for _, _, doc in iter_mcap_records(res["dir"] / "g.mcap", topics=["/guard/events"])]
        assert not [e for e in events if e.get("kind") == "model_mismatch"]
        assert not any("MODEL MISMATCH" in str(s) for s in res["statustext"])
        mm = res["guard"]["vehicles"]["1"]["model_mismatch"]
        assert not mm["standing"] and mm["episodes"]["mismatch"] == 0 and mm["suppressed_s"] == 0.0
        if tampered:  # the model flagged it, and it was reported as an attack
            assert mm["episodes"]["attack"] >= 1
            assert not any(r.get("withheld") for r in res["flag_records"])
            assert any("attack" in str(s).lower() for s in res["statustext"])
