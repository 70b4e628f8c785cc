"""The chain's shared equations (equations.py) against their definitions."""

import numpy as np
import pytest

from mavguard.estimation.equations import RECUR_BLOCKED_FROM, recur


def _sequential(X0, phi, C):
    out, X = np.empty_like(C), X0
    for k in range(C.shape[0]):
        X = phi @ X + C[k]
        out[k] = X
    return out


@pytest.mark.parametrize("n", [1, 6, 8, 42])
@pytest.mark.parametrize("m", [RECUR_BLOCKED_FROM - 1, RECUR_BLOCKED_FROM, 129, 777, 2048, 3001])
def test_recur_is_the_recursion_to_round_off(n, m):
    """X_k = phi X_k-1 + c_k: the blocked evaluation (long runs) and the loop (short ones)
    give the sequential recursion's states, for a stable phi with eigenvalues up to
    0.999 (the observers' slow modes), to within 1e-12 of the states' scale."""
    rng = np.random.default_rng(1000 * n + m)
    Q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    lam = rng.uniform(-0.999, 0.999, n)
    lam[0] = 0.999
    # eigenvalues lam exactly (a triangular core), not normal: transients grow before they decay
    phi = Q @ (np.diag(lam) + 0.3 * np.triu(rng.normal(size=(n, n)), 1) / max(1, n)) @ Q.T
    assert np.abs(np.linalg.eigvals(phi)).max() < 1.0
    C = rng.normal(size=(m, n))
    X0 = rng.normal(size=n) * 10.0
    want = _sequential(X0, phi, C)
    got = recur(X0, phi, C)
    assert got.shape == want.shape
    scale = max(1.0, float(np.abs(want).max()))
    assert float(np.abs(got - want).max()) <= 1e-12 * scale


def test_recur_one_step():
    rng = np.random.default_rng(3)
    phi, X0, c = rng.normal(size=(5, 5)), rng.normal(size=5), rng.normal(size=5)
    np.testing.assert_array_equal(recur(X0, phi, c), phi @ X0 + c)
