"""Live and replay agree: a guarded flight through the real stack, recorded to MCAP and tlog,
replayed from each file, gives the live flag transitions at the same vehicle timestamps and
the same F_hat to floating-point round-off."""

import numpy as np
import pytest

from mavguard.testing import fly_scenario, replay_against_live, start_stack, transitions

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    d = tmp_path_factory.mktemp("live")
    st = start_stack(scenario="paper-bias", speed=5.0, mode="compensate", work_dir=d,
                     record=d / "g.mcap", tlog=d / "g.tlog")
    try:
        res = fly_scenario(st)
    finally:
        summary = st.stop()
    return d, res, summary


@pytest.mark.parametrize("which", ["g.mcap", "g.tlog"])
def test_replay_reproduces_the_live_guard(recorded, which):
    d, res, summary = recorded
    r = replay_against_live(d / "g.mcap", d / which)
    live_flags, got = r["live"], r["replay"]
    assert len(live_flags) > 1000
    assert r["mode"] == "compensate"
    assert len(got) == len(live_flags)  # every sample the live guard estimated on, no more
    assert transitions(got) == transitions(live_flags)
    assert [t for t, *_ in got] == [t for t, *_ in live_flags]
    np.testing.assert_allclose(r["replay_F_hat"], r["live_F_hat"], rtol=1e-9, atol=1e-9)
