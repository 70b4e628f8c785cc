"""Ten vehicles behind one guard (issue: "several vehicles on one link", scale).

    GCS (FleetGcs) --> mavguard proxy --monitor --> mux --+--> vehicle 1 ... vehicle 10

Ten mock PX4 vehicles (the paper's rigid body, 50 Hz telemetry, sysids 1-10) fly the
paper's circle together, 2 m apart, no attacker.  Every sample reaches the estimator
(stepped, or handed over while it waits for the GCS and OFFBOARD: none missed), none is
dropped from the guard's queue, no flag is raised, each vehicle's telemetry stays at
50 Hz, and the guard process stays under half a core.  ``python bench/scale.py`` flies
the longer version and prints the figures (docs/proxy.md, "Several vehicles").
"""

from __future__ import annotations

import pytest

from mavguard.testing_fleet import scale_flight

pytestmark = pytest.mark.slow

N = 10
SECONDS = 5.0


def test_ten_vehicles_every_sample_estimated_nothing_dropped():
    res = scale_flight(N, SECONDS, mode="monitor")
    g, veh = res["guard"], res["vehicles"]
    print(f"\n{N} vehicles, {SECONDS:g} s: guard {100 * g['cpu_share']:.1f} % of one core, "
          f"estimator {res['cost_mean_us']:.0f} us a step (p99 {res['cost_p99_us']:.0f}), "
          + ", ".join(f"{s}: {v['steps']}/{v['samples']}" for s, v in veh.items()))
    assert sorted(veh) == list(range(1, N + 1))
    for s, v in veh.items():
        assert v["missed"] == 0, f"vehicle {s}: {v['missed']} samples neither estimated nor paused"
        assert v["steps"] >= 0.8 * SECONDS * 50, f"vehicle {s}: only {v['steps']} estimator steps"
        assert v["flags"] == 0, f"vehicle {s}: a false alarm"
        assert v["rate_hz"] == pytest.approx(50.0, rel=0.05)
        assert v["fail_open"] is None
        assert v["gcs_samples"] >= 0.8 * SECONDS * 50  # the GCS got the telemetry too
    assert g["entries_dropped"] == 0 and g["stage_errors"] == 0 and g["fail_open_events"] == 0
    assert res["mux"]["frames_unknown_target"] == 0 and res["mux"]["send_errors"] == 0
    assert g["cpu_share"] < 0.5
