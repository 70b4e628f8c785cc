"""mavguard evaluate: the flight generator, the lockstep flight and the command.

In process: the lockstep loop opens no socket (``daemon.build`` gets stand-in links);
only the test of real worker processes is marked slow.
"""

from __future__ import annotations

import json
import math

import pytest

from mavguard.cli import main
from mavguard.evaluate.cli import evaluate
from mavguard.evaluate.flights import (BOX, GAP_RANGE, KINDS, LIMITS, MANEUVERS, MAX_STEP, NOISE_MAX, PAUSE_RANGE,
                                       Flight, Segment, end_point, flight, generate, path_at, setpoint_at)
from mavguard.evaluate.lockstep import fly
from sitl_mock.attacks import Step


def _hover_flight(seed: int = 7) -> Flight:
    return Flight(index=0, seed=seed, vehicle="paper", autopilot="px4", duration=24.0, rate=25.0, phase=0.004,
                  altitude=4.0, segments=[Segment("enter", 2.0), Segment("hover", 10.0)])


# --- the generator ------------------------------------------------------------------------

def _nominal_end(seg: Segment, p):
    if seg.kind == "velocity":
        return tuple(p[i] + seg.vector[i] * (seg.cruise + seg.ramp) for i in range(3))
    if seg.kind == "accel":
        return tuple(p[i] + seg.vector[i] * seg.burst ** 2 for i in range(3))
    return end_point(seg, p)


@pytest.mark.parametrize("vehicle,autopilot", [("paper", "px4"), ("px4", "px4"), ("arducopter", "ardupilot")])
def test_generator_respects_its_limits(vehicle, autopilot):
    lim = LIMITS[vehicle]
    seen = set()
    for f in generate(11, 60, duration=60.0, vehicle=vehicle, autopilot=autopilot, noise="mixed"):
        assert 10 <= f.rate <= 50 and 0 <= f.phase < 1 / f.rate
        assert 0 <= f.sigma_p <= NOISE_MAX[0] and 0 <= f.sigma_v <= NOISE_MAX[1]
        assert f.segments[0].kind == "enter" and sum(s.duration for s in f.segments) < f.duration
        p = (0.0, 0.0, -f.altitude)
        for seg in f.segments:
            seen.add(seg.kind)
            assert seg.kind in KINDS
            if seg.kind == "pause":
                assert PAUSE_RANGE[0] <= seg.duration <= PAUSE_RANGE[1] and seg.gap is None
            if seg.gap is not None:
                off, length = seg.gap
                assert GAP_RANGE[0] <= length <= GAP_RANGE[1] and 0 < off and off + length < seg.duration
            if seg.kind == "step":
                assert 0 < math.dist(seg.vector, (0, 0, 0)) <= MAX_STEP + 1e-9
            # what the GCS sends, sampled at 50 Hz: within the vehicle's limits
            prev = None
            for k in range(int(seg.duration * 50) + 1):
                groups, sp, sv, sa = setpoint_at(seg, p, k / 50)
                if sv is not None:
                    assert math.hypot(sv[0], sv[1]) <= lim.speed_xy + 1e-6 and abs(sv[2]) <= lim.speed_z + 1e-6
                if sa is not None:
                    assert math.hypot(sa[0], sa[1]) <= lim.accel_xy + 1e-6 and abs(sa[2]) <= lim.accel_z + 1e-6
                if groups == "pva" and prev is not None:  # the feed-forward is the path's derivative
                    for i in range(3):
                        assert abs((sp[i] - prev[0][i]) * 50 - (sv[i] + prev[1][i]) / 2) < 0.1
                prev = (sp, sv) if groups == "pva" else None
            if seg.kind == "accel":  # the velocity the bang-bang reaches
                peak = [c * seg.burst for c in seg.vector]
                assert math.hypot(peak[0], peak[1]) <= lim.speed_xy + 1e-6 and abs(peak[2]) <= lim.speed_z + 1e-6
            p = _nominal_end(seg, p)
            assert all(BOX[i][0] - 1e-6 <= p[i] <= BOX[i][1] + 1e-6 for i in range(3)), (f.index, seg)
            if seg.kind == "trajectory":
                assert setpoint_at(seg, p, seg.duration)[2] is not None
    assert set(MANEUVERS) | {"enter", "hover"} <= seen


def test_generator_is_seeded_per_flight():
    a = generate(3, 5, vehicle="paper")
    b = generate(3, 2, vehicle="paper")
    assert [f.as_dict() for f in a[:2]] == [f.as_dict() for f in b]
    assert flight(3, 4).as_dict() == a[4].as_dict()
    assert flight(4, 0).as_dict() != a[0].as_dict()
    kinds = {s.kind for s in flight(3, 0, duration=60.0).segments}
    assert set(MANEUVERS) <= kinds  # a 60 s flight mixes every maneuver
    assert all(f.sigma_p == 0 for f in a) and all(f.sigma_p > 0 for f in generate(3, 5, noise="on"))


def test_trajectory_starts_and_stops_at_rest():
    seg = Segment("trajectory", 12.0, vector=(0.0, 1.0, 0.0), ramp=2.0, cruise=6.0, shape="circle", speed=3.0,
                  radius=4.0, turn=1)
    p0 = (1.0, 2.0, -5.0)
    p, v, a = path_at(seg, p0, 0.0)
    assert math.dist(p, p0) < 1e-12 and max(map(abs, v + a)) < 1e-12
    p, v, a = path_at(seg, p0, 5.0)  # cruising: speed 3 on the circle of radius 4 around (1, 6)
    assert abs(math.hypot(*v[:2]) - 3.0) < 1e-9 and abs(math.dist(p[:2], (1.0, 6.0)) - 4.0) < 1e-9
    assert abs(math.hypot(*a[:2]) - 9.0 / 4.0) < 1e-9
    p, v, a = path_at(seg, p0, 10.0)
    assert max(map(abs, v + a)) < 1e-12


# --- the lockstep flight ----------------------------------------------------------------------

@pytest.mark.slow  # a long in-process flight: the full suite runs it, the quick loop stays under a minute
def test_a_flight_is_deterministic():
    f = flight(5, 1, duration=40.0)
    r1, r2 = fly(f), fly(f)
    assert r1.result == r2.result
    res = r1.result
    assert res["end"] == "landed" and res["stage_errors"] == 0
    assert res["segments_flown"] == len(f.segments)
    assert res["gcs_setpoints"] > 0.8 * f.rate * res["fly_s"] - 50  # the stream, its pauses aside
    assert res["mock"]["setpoints"] >= res["gcs_setpoints"] and res["samples_estimated"] > 0


@pytest.mark.slow  # a long in-process flight: the full suite runs it, the quick loop stays under a minute
def test_a_3_m_attack_is_flagged_and_rewritten_a_legit_hover_is_not():
    keep: dict = {}
    legit = fly(_hover_flight()).result
    # while it hovers (the landing is another matter: docs/evaluation.md)
    assert not [a for a in legit["alarms"] if a["kind"] in ("enter", "hover")]
    assert legit["rewritten_setpoints"] == 0 and legit["end"] == "landed"
    attacked = fly(_hover_flight(), attack=Step(magnitude=(3.0, 0.0, 0.0), onset=9.0), keep=keep).result
    assert attacked["attacker"] > 0  # the relay shifted setpoints
    assert attacked["false_attack_flags"] >= 1
    first = next(a for a in attacked["alarms"] if a["type"] == "attack")
    assert 9.0 <= first["t"] < 10.0 and first["kind"] == "hover"
    assert first["text"] and "attack" in first["text"].lower()  # the STATUSTEXT the GCS got
    assert attacked["rewritten_setpoints"] > 0 and attacked["guard_setpoints"] > 0
    assert attacked["rewritten_by_kind"].get("hover", 0) > 0
    assert attacked["stage_errors"] == 0
    # the rewrites are on the wire: what the vehicle accepted from the GCS differs from what it sent
    assert keep["vehicle"].counters["setpoints"] > attacked["gcs_setpoints"]


@pytest.mark.slow  # a long in-process flight: the full suite runs it, the quick loop stays under a minute
def test_flights_do_not_depend_on_what_was_flown_before():
    """What makes --workers N give --workers 1's results: a flight's record depends on the
    flight alone, not on the flights flown before it in the same process."""
    fs = [flight(9, i, duration=22.0, noise="mixed") for i in range(2)]
    forward = [fly(f).result for f in fs]
    backward = [fly(f).result for f in reversed(fs)][::-1]
    assert forward == backward


@pytest.mark.slow
def test_two_workers_give_the_results_of_one():
    kw = dict(flights=4, duration=22.0, seed=2, vehicle="paper", autopilot="px4", noise="mixed")
    one = evaluate(workers=1, **kw)
    two = evaluate(workers=2, **kw)
    assert one["records"] == two["records"]


# --- the command ---------------------------------------------------------------------------

def test_command_json_document(tmp_path, capsys):
    out = tmp_path / "e.json"
    assert main(["evaluate", "--suite", "legit", "--flights", "1", "--duration", "20", "--seed", "4",
                 "--no-progress", "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert {"suite", "flights", "seed", "vehicle", "detectors", "per_flight"} <= set(doc)
    assert (doc["suite"], doc["flights"], doc["seed"], doc["vehicle"]) == ("legit", 1, 4, "paper")
    prop = doc["detectors"]["proposed"]
    for key in ("false_attack_flags", "false_attack_flags_per_hour", "false_aud_flags", "rewritten_setpoints",
                "detection_rate", "delay_median_s", "delay_p95_s", "by_kind"):
        assert key in prop
    assert prop["detection_rate"] is None and prop["stage_errors"] == 0
    assert len(doc["per_flight"]) == 1 and doc["per_flight"][0]["seed"] == flight(4, 0).seed
    text = capsys.readouterr().out
    assert "attack flags" in text and "paper (px4)" in text and "by maneuver" in text


@pytest.mark.parametrize("argv,msg", [
    (["--duration", "5"], "--duration must be at least"),
    (["--vehicle", "quadzilla"], "unknown vehicle 'quadzilla'"),
    (["--json", "no-such-dir/x.json"], "does not exist"),
    (["--config", "missing.toml"], "does not exist"),
])
def test_user_mistakes_are_one_line(argv, msg, capsys):
    assert main(["evaluate", "--flights", "1", *argv]) == 2
    err = capsys.readouterr().err
    assert msg in err and "Traceback" not in err and err.count("\n") == 1


@pytest.mark.parametrize("argv", [["--flights", "0"], ["--workers", "-1"], ["--noise", "loud"],
                                  ["--suite", "sabotage"]])
def test_bad_option_values_are_usage_errors(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["evaluate", *argv])
    assert exc.value.code == 2
    assert "Traceback" not in capsys.readouterr().err


def test_help_explains(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["evaluate", "--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    for word in ("--suite", "--flights", "--vehicle", "--noise", "--workers", "--json", "false alarm"):
        assert word in text
