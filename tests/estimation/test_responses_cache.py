"""The pulse responses kept across processes (responses.stored): the same arrays back, bit
for bit; another key, a damaged file or the cache off computes them again."""

import numpy as np

from mavguard.estimation import responses


def _compute(calls):
    def f():
        calls.append(1)
        return np.array([0.1, 1.0 / 3.0, -0.0]), np.arange(6.0).reshape(2, 3) * np.pi
    return f


def test_stored_reads_back_the_same_arrays(tmp_path, monkeypatch):
    monkeypatch.setenv(responses.CACHE_ENV, str(tmp_path))
    calls = []
    a = responses.stored("t", (1, "x", b"\x00"), _compute(calls))
    b = responses.stored("t", (1, "x", b"\x00"), _compute(calls))
    assert len(calls) == 1
    assert len(a) == len(b) == 2
    for x, y in zip(a, b):
        assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes()
    responses.stored("t", (2, "x", b"\x00"), _compute(calls))  # another configuration
    assert len(calls) == 2


def test_a_damaged_file_is_computed_again(tmp_path, monkeypatch):
    monkeypatch.setenv(responses.CACHE_ENV, str(tmp_path))
    calls = []
    responses.stored("t", (1,), _compute(calls))
    (f,) = tmp_path.glob("t-*.npz")
    f.write_bytes(b"not an npz")
    a = responses.stored("t", (1,), _compute(calls))
    assert len(calls) == 2 and a[1].shape == (2, 3)
    responses.stored("t", (1,), _compute(calls))  # written again, whole
    assert len(calls) == 2


def test_off_keeps_nothing(tmp_path, monkeypatch):
    monkeypatch.setenv(responses.CACHE_ENV, "off")
    calls = []
    responses.stored("t", (1,), _compute(calls))
    responses.stored("t", (1,), _compute(calls))
    assert len(calls) == 2


def test_the_key_takes_the_gains_by_value():
    import copy

    g = {"meta": {"design": {"solver": "scs"}, "wall_s": 1.5}, "uio": {"R": np.eye(3), "L": np.ones((3, 2))}}
    same = copy.deepcopy(g)  # other objects, the same values: the key of another process
    assert repr(responses._stable(g)) == repr(responses._stable(same))
    same["uio"]["L"][0, 0] = 2.0
    assert repr(responses._stable(g)) != repr(responses._stable(same))


def test_the_oldest_beyond_keep_are_removed(tmp_path, monkeypatch):
    monkeypatch.setenv(responses.CACHE_ENV, str(tmp_path))
    monkeypatch.setattr(responses, "KEEP", 3)
    for i in range(5):
        responses.stored("t", (i,), _compute([]))
    assert len(list(tmp_path.glob("*.npz"))) == 3


def test_a_file_of_nonfinite_or_nonfloat_arrays_is_computed_again(tmp_path, monkeypatch):
    monkeypatch.setenv(responses.CACHE_ENV, str(tmp_path))
    calls = []
    responses.stored("t", (1,), _compute(calls))
    (f,) = tmp_path.glob("t-*.npz")
    for bad in ({"a0": np.array([np.nan, 1.0]), "a1": np.zeros((2, 3))}, {"a0": np.array(["x"])}):
        np.savez(f, **bad)
        a = responses.stored("t", (1,), _compute(calls))
        assert np.all(np.isfinite(a[0])) and a[1].shape == (2, 3)
    assert len(calls) == 3


def test_equal_configurations_loaded_apart_share_the_in_process_response():
    from mavguard.config import GuardConfig
    from mavguard.estimation.engine import Engine, noise_response
    from mavguard.estimation.gains import load_gains
    from mavguard.paths import shipped

    def config():
        cfg = GuardConfig.load(str(shipped("guard.toml")))
        return cfg.engine_config(load_gains(shipped("gains/default.json")), compensation="none")

    a, b = config(), config()
    assert a.gains is not b.gains
    assert noise_response(a) is noise_response(b)  # one experiment, not one per load
    assert Engine(a) is not None
