"""The in-process reproduction against the acceptance figures (mavguard sim).

Every run is the full closed loop: plant at 500 Hz, guard at the telemetry rate,
attacker between them.  The strict tracking figures are taken over the attack-only
phase (from onset to the next event), the setting of the paper's Tables 6 and 7;
the whole sequences (with the AUD joining) are checked against the looser bounds
the real stack is held to.
"""

import dataclasses
import functools

import numpy as np
import pytest

from mavguard.config import GuardConfig
from mavguard.estimation.detector import ATTACK, AUD, AUD_AND_ATTACK, SAFE
from mavguard.paths import shipped
from mavguard.sim import run_arm, run_scenario
from mavguard.tables import column_scenario
from sitl_mock.attacks import DisturbanceSchedule, DisturbanceWindow, NoAttack
from sitl_mock.scenario import load_scenario

from .estimation.helpers import GAINS

PAPER = ["paper-bias", "paper-hybrid", "paper-aud-bias", "paper-aud-hybrid"]
EXPECTED = {"paper-bias": [SAFE, ATTACK, AUD_AND_ATTACK], "paper-hybrid": [SAFE, ATTACK, AUD_AND_ATTACK],
            "paper-aud-bias": [SAFE, AUD, AUD_AND_ATTACK], "paper-aud-hybrid": [SAFE, AUD, AUD_AND_ATTACK]}


def guard(plant):
    return GuardConfig.load(str(shipped("guard-point-mass.toml" if plant == "point-mass" else "guard.toml")))


@functools.lru_cache(maxsize=None)
def run(name, plant, rate=50.0, noise=False):
    return run_scenario(load_scenario(name), guard(plant), GAINS, plant=plant, rate=rate, noise=noise, jobs=2)


def sequence(flags):
    out = []
    for f in flags:
        if not out or out[-1] != f["flag"]:
            out.append(f["flag"])
    return out


def attack_phase(doc, arm):
    return doc["metrics"][arm]["phases"][0]["mae_p"]


@pytest.mark.slow
@pytest.mark.parametrize("plant", ["point-mass", "rigid-body"])
@pytest.mark.parametrize("name", PAPER)
def test_paper_flag_sequences(name, plant):
    doc = run(name, plant)
    sc = load_scenario(name)
    first_event = min([sc.attack.onset] + sc.disturbances.onsets())
    for arm, m in doc["metrics"].items():
        assert sequence(m["flags"]) == EXPECTED[name], (arm, m["flags"])
        assert m["false_flags_before_onset"] == 0
        assert all(f["t"] >= first_event for f in m["flags"] if f["flag"] != SAFE)
        # no "attack" at the AUD onset: the attack flags start after the attack does
        attack_flags = [f["t"] for f in m["flags"] if f["flag"] in (ATTACK, AUD_AND_ATTACK)]
        assert min(attack_flags) >= sc.attack.onset
        assert m["first_attack_flag"] - sc.attack.onset <= 0.5, (arm, m["first_attack_flag"])
        assert m["diverged_at"] is None and m["u_c_max"] <= guard(plant).compensation.u_max + 1e-9


def compensated_share(flags, start, end):
    """Fraction of [start, end) spent flagged 'under attack, compensated'."""
    total = 0.0
    for f, nxt in zip(flags, flags[1:] + [{"t": end}]):
        a, b = max(f["t"], start), min(nxt["t"], end)
        if b > a and f.get("compensated"):
            total += b - a
    return total / (end - start)


@pytest.mark.slow
@pytest.mark.parametrize("plant", ["point-mass", "rigid-body"])
@pytest.mark.parametrize("name", ["paper-bias", "paper-hybrid"])
def test_compensated_is_reported_while_compensation_runs(name, plant):
    flags = run(name, plant)["metrics"]["ismsc"]["flags"]
    assert compensated_share(flags, 6.0, 15.0) > 0.9


LIMITS = {("point-mass", "paper-bias"): 0.002, ("point-mass", "paper-hybrid"): 0.03,
          ("rigid-body", "paper-bias"): 0.05, ("rigid-body", "paper-hybrid"): 0.1}
#: how much worse than the same flight without attack or AUD the ISMSC may track [m]
EXCESS = {("point-mass", "paper-bias"): 0.002, ("point-mass", "paper-hybrid"): 0.01,
          ("rigid-body", "paper-bias"): 0.002, ("rigid-body", "paper-hybrid"): 0.005}


@functools.lru_cache(maxsize=None)
def clean_window(name, plant):
    """The tracking error of the same flight with neither attack nor AUD, over the attack phase."""
    sc = load_scenario(name)
    clean = dataclasses.replace(sc, attack=NoAttack(), disturbances=DisturbanceSchedule([]))
    trace = []
    run_arm(clean, guard(plant), GAINS, "none", plant=plant, trace=trace)
    t = np.array([x["t"] for x in trace])
    e = np.linalg.norm(np.array([x["p"] for x in trace]) - np.array([x["p_d"] for x in trace]), axis=1)
    end = min(sc.disturbances.onsets() + [sc.duration])
    return float(e[(t >= sc.attack.onset) & (t < end)].mean())


@pytest.mark.slow
@pytest.mark.parametrize("plant", ["point-mass", "rigid-body"])
@pytest.mark.parametrize("name", ["paper-bias", "paper-hybrid"])
def test_tracking_from_onset_at_50hz(name, plant):
    """The ISMSC restores the attack-free closed loop (its sliding variable measures the
    departure from it).  Estimate-only compensation (u_c = -F_hat) is worse except where
    it beats the attack-free flight itself: on the rigid body under the bias attack the
    lag-aware F_hat also absorbs part of the attitude lag's own tracking error on the
    circle (1.9 mm against 2.2 mm unattacked), which the ISMSC, by design, does not."""
    doc = run(name, plant)
    none, comp, ismsc = (attack_phase(doc, a) for a in ("none", "compensation", "ismsc"))
    clean = clean_window(name, plant)
    assert ismsc <= LIMITS[(plant, name)], ismsc
    assert none >= 1.0
    assert ismsc - clean <= EXCESS[(plant, name)], (ismsc, clean)
    assert comp <= none
    assert ismsc <= comp or comp < clean, (ismsc, comp, clean)


@pytest.mark.slow
@pytest.mark.parametrize("name,limit", [("paper-bias", 0.05), ("paper-hybrid", 0.1)])
def test_rigid_body_from_onset_over_the_whole_sequence(name, limit):
    """With the AUD joining at 15 s: the guard also cancels the AUD's component outside
    span(B) while it compensates (the UIO measures it), so the whole sequence holds."""
    doc = run(name, "rigid-body")
    assert doc["metrics"]["ismsc"]["mae_p"] <= limit
    assert doc["metrics"]["none"]["mae_p"] >= 1.0


@pytest.mark.slow
@pytest.mark.parametrize("plant,table,limit", [("point-mass", 6, 0.002), ("point-mass", 7, 0.03),
                                               ("rigid-body", 6, 0.05), ("rigid-body", 7, 0.1)])
def test_table_column_one_whole_run(plant, table, limit):
    doc = run_scenario(column_scenario(table, 0, plant), guard(plant), GAINS, plant=plant, jobs=2)
    assert doc["metrics"]["ismsc"]["mae_p"] <= limit
    assert doc["metrics"]["none"]["mae_p"] >= 1.0


@pytest.mark.slow
@pytest.mark.parametrize("name", ["paper-bias", "paper-hybrid"])
def test_rigid_body_stays_stable_at_10hz(name):
    doc = run(name, "rigid-body", rate=10.0)
    for arm, m in doc["metrics"].items():
        assert m["diverged_at"] is None
        assert m["u_c_max"] <= guard("rigid-body").compensation.u_max + 1e-9
    assert attack_phase(doc, "ismsc") < 0.1 * attack_phase(doc, "none")


@pytest.mark.slow
def test_with_noise_the_bias_attack_is_detected_and_cancelled():
    doc = run("paper-bias", "rigid-body", noise=True)
    assert doc["detection"]["delay"] <= 1.5
    assert attack_phase(doc, "ismsc") <= 0.05
    assert all(m["false_flags_before_onset"] == 0 for m in doc["metrics"].values())


@pytest.mark.slow
def test_ten_minutes_of_noisy_nominal_flight_with_bounded_auds_raise_no_attack_flag():
    rng = np.random.default_rng(20)
    sc = load_scenario("paper-bias")
    sc.duration = 600.0
    sc.attack = NoAttack()
    starts = np.sort(rng.uniform(5.0, 590.0, 12))
    sc.disturbances = DisturbanceSchedule([DisturbanceWindow(tuple(rng.uniform(-0.8, 0.8, 3)), s, s + rng.uniform(5, 40))
                                           for s in starts])
    from mavguard.sim import guard_for
    g = guard_for(sc, guard("rigid-body"), True, None)
    res = run_arm(sc, g, GAINS, "none", "rigid-body", noise=True)
    assert not [f for f in res.flags if f["flag"] in (ATTACK, AUD_AND_ATTACK)], res.flags[:10]


class _Stalled:
    """The scenario's trajectory with the GCS silent over [t0, t0 + gap): the vehicle
    holds the last setpoint (velocity feed-forward and all), then the reference jumps."""

    def __init__(self, traj, t0, gap):
        self.traj, self.t0, self.gap = traj, t0, gap

    def at(self, t):
        return self.traj.at(t)

    def setpoint(self, t):
        return self.traj.setpoint(self.t0 if self.t0 <= t < self.t0 + self.gap else t)


@pytest.mark.parametrize("plant", ["point-mass", "rigid-body"])
@pytest.mark.parametrize("gap", [0.25, 0.5])
def test_a_gap_in_the_gcs_setpoints_is_not_an_aud(plant, gap):
    """The vehicle did what it was told: no flag, although |e_p| exceeds eps (a
    tracking-error-only AUD verdict would flag it; docs/theory.md, section 6)."""
    sc = load_scenario("paper-bias")
    sc.duration = 8.0
    sc.attack = NoAttack()
    sc.trajectory = _Stalled(sc.trajectory, 3.0, gap)
    trace = []
    res = run_arm(sc, guard(plant), GAINS, "none", plant, trace=trace)
    worst = max(float(np.linalg.norm(s["e_p"])) for s in trace if s["t"] >= 3.0)
    assert worst > 2 * 0.05  # the gap does take the vehicle off the reference
    assert [f["flag"] for f in res.flags] == [SAFE], res.flags


def test_a_bounded_aud_along_the_input_channel_is_still_an_aud():
    """The other side of the F_hat condition: a force the vehicle did not command,
    small enough for the interval observer (r <= 0), raises flag 2."""
    sc = load_scenario("paper-bias")
    sc.duration = 8.0
    sc.attack = NoAttack()
    sc.disturbances = DisturbanceSchedule([DisturbanceWindow((0.6, -0.4, 0.0), 3.0, 8.0)])
    res = run_arm(sc, guard("rigid-body"), GAINS, "none", "rigid-body")
    assert sequence(res.flags) == [SAFE, AUD], res.flags
    assert res.flags[1]["t"] - 3.0 < 1.0
