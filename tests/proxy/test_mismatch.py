"""The mismatch stage: attack evidence with the vehicle flying exactly what the guard sent is
the model's error, said once; an echo that shows tampering keeps it an attack
(proxy/mismatch.py, docs/echo.md "Model mismatch").

In process, no socket: the stage's decision on hand-made echo verdicts and estimates, and one
short lockstep flight of the daemon's guard against the mock with a wrong model and with an
attack (tests/evaluate has the suites' figures).
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from mavguard.proxy.detect import Estimator, Estimators
from mavguard.proxy.echo import EchoStage
from mavguard.proxy.mismatch import WITHHELD, MismatchStage, reported_flag


class _Guard:
    def __init__(self):
        self.events: list = []

    def event(self, kind, text, severity="info", v=None, statustext=False, **kw):
        self.events.append({"event": kind, "text": text, "severity": severity, "statustext": statustext, **kw})


def _out(t, flag=0, compensating=False):
    return SimpleNamespace(t=t, flag=flag, compensating=compensating, compensated=False,
                           F_hat=np.zeros(3), restarted=False)


class _Rig:
    """Estimators with one estimator, an echo stage fed verdicts by hand, the mismatch stage."""

    def __init__(self, echo=True):
        self.ests = Estimators(lambda mode: SimpleNamespace(restarts=0), "compensate")
        self.est = self.ests.new(1)
        self.est.started_t = 0.0
        self.echo = EchoStage(10.0, 0.1) if echo else None
        self.stage = MismatchStage(self.ests, self.echo, warmup=1.0)
        self.guard = _Guard()
        self.stage.attach(self.guard)
        self.v = SimpleNamespace(sysid=1)
        if echo:
            self.echo._state(self.v)

    def echoes(self, t0, t1, status="match", every=0.1):
        st = self.echo._state(self.v)
        n = int(round((t1 - t0) / every))
        for k in range(n + 1):
            st.recent.append((round(t0 + k * every, 6), status))

    def step(self, t, flag=0, compensating=False):
        out = _out(t, flag, compensating)
        self.est.out = out
        self.est.active = True
        self.stage.estimate(self.v, out, None)
        return reported_flag(self.ests, 1, flag)


def test_coverage_reads_the_judged_echoes():
    r = _Rig()
    r.echoes(0.0, 3.0)
    assert r.echo.coverage(r.v, 1.0, 2.95, 0.3) == "clean"
    assert r.echo.coverage(r.v, 1.0, 3.05, 0.3) == "pending"  # the next echo decides
    assert r.echo.coverage(r.v, 1.0, 3.5, 0.3) == "uncovered"  # the stream stopped
    assert r.echo.coverage(r.v, 3.5, 3.6, 0.3) == "uncovered"  # nothing at the span's start
    st = r.echo._state(r.v)
    st.recent.append((3.1, "timing"))  # a delivery outside the window: a delay attack looks so
    assert r.echo.coverage(r.v, 1.0, 3.0, 0.3) == "tampered"
    r2 = _Rig()
    r2.echoes(0.0, 1.0)
    r2.echoes(1.5, 3.0)  # a gap of 0.5 s (echoes skipped: a pause of the stream)
    assert r2.echo.coverage(r2.v, 0.5, 2.9, 0.3) == "uncovered"
    assert r2.echo.coverage(r2.v, 1.6, 2.9, 0.3) == "clean"
    assert r2.echo.coverage(r2.v, 0.5, 2.9, 0.3, since=1.9) == "clean"  # the gap is before ``since``
    r2.echo._state(r2.v).recent.appendleft((0.2, "mismatch"))
    assert r2.echo.coverage(r2.v, 0.5, 2.9, 0.3, since=1.9) == "clean"  # before t0 - gap
    r2.echo._state(r2.v).recent.insert(5, (0.55, "mismatch"))
    assert r2.echo.coverage(r2.v, 0.5, 2.9, 0.3, since=1.9) == "tampered"  # in the window
    r2.echo._state(r2.v).evidence = True
    assert r2.echo.coverage(r2.v, 1.6, 2.9, 0.3) == "tampered"


def test_clean_echo_makes_the_evidence_a_mismatch_said_once_and_withholds_compensation():
    r = _Rig()
    r.echoes(0.0, 5.0)
    assert r.step(2.0) == 0 and r.est.withheld is None
    # the evidence begins (compensation engaging on F_hat, then flag 1) with the echo matched to 5 s
    assert r.step(4.0, 0, compensating=True) == 0
    assert r.est.withheld == WITHHELD and not r.est.compensating
    assert r.step(4.02, 1, compensating=True) == 0  # reported without its attack part
    assert r.step(4.04, 3, compensating=True) == 2  # the AUD part stays
    said = [e for e in r.guard.events if e["event"] == "model_mismatch"]
    assert len(said) == 1 and said[0]["statustext"] and said[0]["severity"] == "warning"
    assert "MODEL MISMATCH" in said[0]["text"]
    # a later episode: not said again, still no attack, compensation still withheld
    r.step(4.5)
    assert r.est.withheld == WITHHELD  # the verdict stands between episodes
    r.echoes(5.1, 8.0)
    assert r.step(7.0, 1) == 0
    assert len([e for e in r.guard.events if e["event"] == "model_mismatch"]) == 1
    doc: dict = {}
    r.stage.describe(r.v, doc)
    mm = doc["model_mismatch"]
    assert mm["standing"] and mm["episodes"]["mismatch"] == 2 and mm["suppressed_s"] > 0


def test_an_echo_that_shows_tampering_keeps_it_an_attack_also_after_a_mismatch():
    r = _Rig()
    r.echoes(0.0, 3.0)
    r.echoes(3.1, 3.1, "mismatch")
    assert r.step(3.3, 1) == 1 and r.est.withheld is None
    assert not [e for e in r.guard.events if e["event"] == "model_mismatch"]
    # a mismatch verdict first, then the echo shows a changed setpoint during the same episode
    r = _Rig()
    r.echoes(0.0, 5.0)
    assert r.step(4.0, 1) == 0
    r.echoes(5.1, 5.1, "mismatch")
    assert r.step(5.2, 1) == 1  # an attack now: never the reverse
    assert r.step(5.3, 1) == 1
    # compensation stays withheld: the model is wrong, the echo alerts on its own
    assert r.est.withheld == WITHHELD


def test_pending_waits_for_the_next_echo_and_an_echo_that_stops_leaves_the_models_verdict():
    r = _Rig()
    r.echoes(0.0, 3.0)
    # the next echo is due at 3.1: the alert waits for it, the correction does not
    assert r.step(3.05, 1, compensating=True) == 0 and r.est.withheld is None and r.est.compensating
    r.echoes(3.1, 3.1)
    assert r.step(3.12, 1) == 0 and r.est.withheld == WITHHELD
    r = _Rig()
    r.echoes(0.0, 3.0)
    assert r.step(3.05, 1) == 0
    assert r.step(3.2, 1) == 0  # still within the wait (two periods and the window)
    assert r.step(3.4, 1) == 1 and r.est.withheld is None  # no echo came: the model's verdict
    assert not [e for e in r.guard.events if e["event"] == "model_mismatch"]


def test_without_echo_or_coverage_the_flag_is_the_models():
    r = _Rig(echo=False)
    assert r.step(3.0, 1, compensating=True) == 1 and r.est.withheld is None
    r = _Rig()  # echo stage, but no judged echo (the vehicle does not stream it)
    assert r.step(3.0, 1) == 1 and r.est.withheld is None
    r = _Rig()
    r.echoes(0.0, 3.0)
    assert r.step(0.5, 1) == 1  # the detector's warm-up: no verdict is judged
    assert r.est.withheld is None


def test_the_verdict_clears_on_a_reboot_and_on_a_new_model():
    r = _Rig()
    r.echoes(0.0, 5.0)
    r.step(4.0, 1)
    assert r.stage.standing(1)
    r.stage.reboot(r.v)
    assert not r.stage.standing(1) and r.est.withheld is None
    assert [e["event"] for e in r.guard.events] == ["model_mismatch", "model_mismatch_cleared"]
    r.step(4.2)
    r.step(4.5, 1)
    assert r.stage.standing(1)
    r.ests._models[1] = ({"kp": [1.0, 1.0, 1.0]}, {"kp": "vehicle:MPC_XY_P"})  # the params stage's new model
    r.step(4.6)
    assert not r.stage.standing(1) and r.est.withheld is None
    assert r.guard.events[-1]["event"] == "model_mismatch_cleared"


def test_the_estimator_withholds_compensation_while_withheld():
    est = Estimator(SimpleNamespace(), "compensate")
    est.out = _out(1.0, 1, compensating=True)
    assert est.compensating
    est.withheld = WITHHELD
    assert not est.compensating


@pytest.mark.parametrize("autopilot", ["px4"])
def test_the_daemons_guard_puts_the_stage_before_the_refresh_and_the_alert(autopilot):
    from mavguard.evaluate.lockstep import daemon_args, daemon_guard

    guard, comp, alert, fwd = daemon_guard(daemon_args("compensate"), lambda line: None)
    try:
        names = [type(s).__name__ for s in guard.stages]
        i = names.index("MismatchStage")
        assert names.index("DetectStage") < i < names.index("CompensateStage") < names.index("AlertStage")
        assert guard.stages[i].echo_stage is guard.stages[names.index("EchoStage")]
    finally:
        fwd.close()


def test_a_gap_in_the_echo_more_than_a_second_before_the_evidence_does_not_uncover_it():
    r = _Rig()
    r.echoes(0.0, 2.0)
    r.echoes(2.8, 5.0)  # a pause of the GCS's stream: no echo judged from 2.0 to 2.8
    assert r.step(4.0, 1) == 0 and r.stage.standing(1)
    r = _Rig()
    r.echoes(0.0, 2.0)
    r.echoes(3.5, 5.0)
    assert r.step(4.0, 1) == 1  # the gap ends within a second of the evidence: uncovered


def test_once_said_an_uncovered_episode_is_no_attack_but_a_tampered_one_is():
    r = _Rig()
    r.echoes(0.0, 5.0)
    assert r.step(4.0, 1) == 0
    r.step(4.5)
    # the GCS paused: no echo judged after 5.0 s, evidence at 6 s
    assert r.step(6.0, 1) == 0  # the model is known wrong: not an attack on its evidence alone
    assert r.step(6.5, 1) == 0
    r.step(6.6)
    r.echoes(6.7, 6.7, "mismatch")
    assert r.step(6.8, 1) == 1


def test_the_status_line_says_the_mismatch_and_the_flag_without_its_attack_part():
    from mavguard.proxy.status import StatusStage

    r = _Rig()
    r.echoes(0.0, 5.0)
    r.step(4.0, 1)
    lines: list = []
    st = StatusStage(r.ests, 1.0, write=lines.append)
    v = SimpleNamespace(sysid=1, name="px4", mode="offboard")

    class G:
        vehicles = {1: v}
        counters = {"fail_open_events": 0}

        def link_stats(self):
            return {}

        def summary(self, veh):
            doc = {"telemetry_rate_hz": 50.0}
            r.stage.describe(veh, doc)
            return doc

        def dispatch(self, hook, doc):
            pass

    st.attach(G())
    doc = st.emit()
    assert "| MODEL MISMATCH" in lines[0] and "flag 0 safe" in lines[0]
    assert doc["vehicles"]["1"]["model_mismatch"]["standing"] is True


def _wrong_model_config(tmp_path, line: str):
    from mavguard.paths import shipped

    base = open(shipped("guard.toml")).read()
    anchor = "# kp = [6.0, 6.0, 6.0]\n"
    assert base.count(anchor) == 1
    path = tmp_path / "wrong.toml"
    path.write_text(base.replace(anchor, anchor + line + "\n"))
    return str(path)


def _step_flight(seed: int = 3):
    from mavguard.evaluate.flights import Flight, Segment

    return Flight(index=0, seed=seed, vehicle="paper", autopilot="px4", duration=22.0, rate=25.0, phase=0.004,
                  altitude=4.0, segments=[Segment("enter", 2.0), Segment("step", 4.0, vector=(3.0, 0.0, 0.0)),
                                          Segment("hover", 2.0)])


def test_a_wrong_model_is_said_once_in_status_statustext_and_recording_with_no_attack_flag(tmp_path):
    """Issue 10's "wrong model", in process: the paper's vehicle, a guard told kp x2; the daemon's
    guard against the mock in lockstep (its echo included), one 3 m step."""
    from mavguard.evaluate.lockstep import fly
    from mavguard.proxy.record import RecordStage
    from mavguard.recording import iter_mcap_records

    class Record(RecordStage):  # as the daemon wires its recorder: the estimators for /guard/flag
        def bind(self, estimators, warmup):
            self.estimators = estimators

    rec = Record(str(tmp_path / "g.mcap"))
    keep: dict = {}
    res = fly(_step_flight(), config=_wrong_model_config(tmp_path, "kp = [12.0, 12.0, 12.0]"), stages=[rec],
              keep=keep).result
    t_step = res["t_fly"] + 2.0
    assert res["model_mismatch_t"] is not None and t_step <= res["model_mismatch_t"] <= t_step + 2.0, res
    assert res["false_attack_flags"] == 0
    assert res["rewritten_setpoints"] + res["guard_setpoints"] <= 10  # corrected only until the verdict (~0.1 s)
    said = [x for x in res["guard_statustext"] if "MODEL MISMATCH" in x[2]]
    assert len(said) == 1 and said[0][1] == 4  # once, MAV_SEVERITY_WARNING
    assert not [x for x in res["guard_statustext"] if "ATTACK on" in x[2] or "attack comp" in x[2]]
    assert res["model_mismatch"]["standing"] and res["echo"]["mismatched"] == 0
    events = [doc for _, _, doc in iter_mcap_records(tmp_path / "g.mcap", topics=["/guard/events"])]
    assert [e["kind"] for e in events if e.get("kind", "").startswith("model_mismatch")] == ["model_mismatch"]
    flags = [doc for _, _, doc in iter_mcap_records(tmp_path / "g.mcap", topics=["/guard/flag"])]
    assert any(f.get("withheld") == "model mismatch" for f in flags)


@pytest.mark.slow  # two in-process flights: the full suite runs it, the quick loop stays under a minute
def test_the_same_flight_with_the_right_model_says_nothing_and_an_attack_stays_an_attack():
    from mavguard.evaluate.lockstep import fly
    from sitl_mock.attacks import Step

    res = fly(_step_flight()).result
    assert res["model_mismatch_t"] is None and res["false_attack_flags"] == 0
    # a 3 m shift of the setpoints between the guard and the vehicle from the hover on: the echo
    # shows it, so the model's flag is an attack, never a mismatch
    att = fly(_step_flight(), attack=Step(magnitude=(3.0, 0.0, 0.0), onset=res["t_fly"] + 6.5)).result
    assert att["attacker"] > 0 and att["echo"]["mismatched"] > 0
    assert att["model_mismatch_t"] is None and att["model_mismatch"]["episodes"]["mismatch"] == 0
    assert att["false_attack_flags"] >= 1 and att["rewritten_setpoints"] > 0
