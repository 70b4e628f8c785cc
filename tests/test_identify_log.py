"""``mavguard identify FILE``'s fit (mavguard/identify_log.py): the model recovered from
flights of the mock's plants with known gains and lag."""

from __future__ import annotations

import numpy as np
import pytest

from mavguard.estimation.calllog import CallLog
from mavguard.estimation.model import Reference
from mavguard.identify_log import config_text, fit_log
from sitl_mock.dynamics import Setpoint, make_plant


def _nominal_calls(plant_kind: str, seconds: float = 60.0, seed: int = 1):
    """Position steps and velocity commands (small enough that the tilt limit rarely
    cuts), sampled at 50 Hz as the guard's calls."""
    rng = np.random.default_rng(seed)
    plant = make_plant(plant_kind, None, position=(0.0, 0.0, -6.0), yaw=0.0)
    plan, t = [], 0.0
    while t < seconds:
        if rng.random() < 0.5:
            plan.append((t, Setpoint(position=tuple(rng.uniform(-1, 1, 3) + np.array([0.0, 0.0, -6.0])))))
        else:
            plan.append((t, Setpoint(velocity=tuple(rng.uniform(-0.7, 0.7, 3) * np.array([1.0, 1.0, 0.3])))))
        t += rng.uniform(3.0, 6.0)
    dt, k, i, cur, calls = 0.002, 0, 0, None, []
    while k * dt < seconds:
        while i + 1 < len(plan) and plan[i + 1][0] <= k * dt:
            i += 1
        sp = plan[i][1]
        if sp is not cur:
            plant.set_setpoint(sp)
            cur, ref = sp, Reference(sp.position, sp.velocity, sp.acceleration)
        plant.step(dt)
        k += 1
        if k % 10 == 0:
            st = plant.state
            calls.append((k * dt, tuple(st.position), tuple(st.velocity), ref, None))
    return CallLog.from_calls(calls)


@pytest.mark.slow  # a long in-process flight: the full suite runs it, the quick loop stays under a minute
def test_the_point_mass_gains_are_recovered():
    f = fit_log(_nominal_calls("point-mass"))
    # the paper's kp 6, kv (8, 8, 15), no lag
    for ax, kv in zip("xyz", (8.0, 8.0, 15.0)):
        a = f.axes[ax]
        assert a.kp == pytest.approx(6.0, rel=0.05) and a.kv == pytest.approx(kv, rel=0.05), (ax, a)
        assert a.wn == 0.0, (ax, a)  # faster than 50 Hz telemetry resolves


@pytest.mark.slow  # a long in-process flight: the full suite runs it, the quick loop stays under a minute
def test_the_rigid_bodys_gains_and_lag_are_recovered_horizontally():
    f = fit_log(_nominal_calls("rigid-body"))
    # kp 6, kv 8; the lag `mavguard identify --plant rigid-body` steps out: 15.17 / 0.648, 15.15 / 0.666
    for ax, wn in (("x", 15.17), ("y", 15.15)):
        a = f.axes[ax]
        assert a.kp == pytest.approx(6.0, rel=0.1) and a.kv == pytest.approx(8.0, rel=0.1), (ax, a)
        assert a.wn == pytest.approx(wn, rel=0.1) and a.explained > 0.98, (ax, a)
    # (z: the rigid body's vertical acceleration carries the thrust's tilt coupling, which
    # Eq. 5 does not have; docs/identify.md)
    text = config_text(f)
    import tomllib

    doc = tomllib.loads(text)
    assert set(doc) == {"vehicle", "telemetry"} and len(doc["vehicle"]["kp"]) == 3


def test_the_command_reads_a_recording_and_writes_a_config_the_guard_loads(tmp_path, capsys):
    from mavguard.cli import main
    from mavguard.config import GuardConfig
    from mavguard.replay.synth import SynthOptions, write_flight_tlog

    tlog = tmp_path / "f.tlog"
    write_flight_tlog(str(tlog), SynthOptions(scenario="paper-bias", duration=8.0, compensate=False))
    out = tmp_path / "model.toml"
    assert main(["identify", str(tlog), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "sysid 1:" in text and "explains" in text and f"wrote {out}" in text
    cfg = GuardConfig.load(str(out))  # the guard loads it
    # a circle does not excite the loops: the gains are not written, and the command says so
    assert "gains not usable" in text and not cfg.is_explicit("vehicle", "kp")
    assert cfg.is_explicit("telemetry", "sigma_p")
    # user mistakes: one line, exit 2
    assert main(["identify", str(tmp_path / "none.tlog")]) == 2
    assert "no such file" in capsys.readouterr().err
    assert main(["identify", "--out", str(out)]) == 2
    assert "--out and --kd need FILE" in capsys.readouterr().err


@pytest.mark.slow  # a long in-process flight (120 s of the PX4 mock at 500 Hz)
def test_the_stock_px4s_gains_and_lag_are_recovered_with_its_d_gain_given():
    # PX4 v1.14 defaults on the mock's x500: kp = MPC_XY_P MPC_XY_VEL_P_ACC = 1.71, kv = 1.8
    # (z: 4, 4); the lag `mavguard identify --plant px4` steps out: 11.75 rad/s, zeta 0.857
    f = fit_log(_nominal_calls("px4", 120.0), "px4", kd=[0.2, 0.2, 0.0])
    for ax, kp, kv in (("x", 1.71, 1.8), ("y", 1.71, 1.8), ("z", 4.0, 4.0)):
        a = f.axes[ax]
        assert a.kp == pytest.approx(kp, rel=0.1) and a.kv == pytest.approx(kv, rel=0.1), (ax, a)
    for ax in "xy":
        assert f.axes[ax].wn == pytest.approx(11.75, rel=0.2), f.axes[ax]
    assert "ki = [" in config_text(f) and "kd = [0.2, 0.2, 0]" in config_text(f)
