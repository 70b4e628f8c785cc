"""Live and replay agree: a guarded flight through the real stack, recorded to MCAP and tlog,
replayed from each file, gives the live flag transitions at the same vehicle timestamps and
the same F_hat to floating-point round-off."""

import json

import numpy as np
import pytest

from mavguard.config import GuardConfig
from mavguard.estimation.gains import load_gains
from mavguard.paths import shipped
from mavguard.recording import iter_mcap_records
from mavguard.replay.run import replay
from mavguard.replay.source import mcap_metadata
from mavguard.testing import fly_scenario, start_stack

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


def _live(mcap):
    flags, fh = [], []
    for topic, _, doc in iter_mcap_records(mcap, topics=["/guard/flag", "/guard/estimate"]):
        if topic == "/guard/flag":
            flags.append((doc["t_vehicle"], doc["flag"], doc["compensated"]))
        else:
            fh.append((doc["t_vehicle"], doc["F_hat"]))
    return flags, fh


def _transitions(seq):
    out, last = [], None
    for t, f, c in seq:
        if (f, c) != last:
            out.append((t, f, c))
            last = (f, c)
    return out


@pytest.mark.parametrize("which", ["g.mcap", "g.tlog"])
def test_replay_reproduces_the_live_guard(recorded, which):
    d, res, summary = recorded
    live_flags, live_fh = _live(d / "g.mcap")
    assert len(live_flags) > 1000
    meta = mcap_metadata(str(d / "g.mcap"))["mavguard"]
    cfg = GuardConfig.from_dict(json.loads(meta["config_toml"]))
    gains = load_gains(shipped("gains/default.json"))
    configs = {"monitor": cfg.engine_config(gains, compensation="none"),
               "compensate": cfg.engine_config(gains, compensation=cfg.compensation.mode)}
    rep = replay(str(d / which), lambda m: configs[m])
    assert rep.mode == "compensate"
    tr = rep.vehicles[1].track
    got = list(zip(tr.t.tolist(), tr.flag.tolist(), tr.compensated.tolist()))
    assert len(got) == len(live_flags)  # every sample the live guard estimated on, no more
    assert _transitions(got) == _transitions(live_flags)
    assert [t for t, *_ in got] == [t for t, *_ in live_flags]
    live = np.array([f for _, f in live_fh])
    np.testing.assert_allclose(tr.F_hat, live, rtol=1e-9, atol=1e-9)
