import numpy as np
import pytest
import scipy.linalg as sl
from scipy.integrate import solve_ivp

from mavguard.estimation.linalg import Discretizer, ShapeError, as_matrix, expm


def test_expm_matches_scipy_on_random_matrices():
    rng = np.random.default_rng(1)
    for scale in (0.01, 1.0, 30.0):
        M = rng.standard_normal((9, 9)) * scale
        ref = sl.expm(M)
        np.testing.assert_allclose(expm(M), ref, rtol=1e-10, atol=1e-12 * np.abs(ref).max())


def test_first_order_hold_discretization_is_exact_for_linear_inputs():
    rng = np.random.default_rng(2)
    M, N = rng.standard_normal((5, 5)), rng.standard_normal((5, 2))
    h, x0 = 0.37, rng.standard_normal(5)
    w0, w1 = rng.standard_normal(2), rng.standard_normal(2)
    sol = solve_ivp(lambda t, x: M @ x + N @ (w0 + (w1 - w0) * t / h), (0, h), x0, rtol=1e-12, atol=1e-12)
    phi, g0, g1 = Discretizer(M, N)(h)
    np.testing.assert_allclose(phi @ x0 + g0 @ w0 + g1 @ (w1 - w0), sol.y[:, -1], atol=1e-9)


def test_as_matrix_names_the_matrix_and_the_expected_shape():
    with pytest.raises(ShapeError, match=r"UIO L must be 6x6, got 5x6"):
        as_matrix(np.zeros((5, 6)), (6, 6), "UIO L")
    with pytest.raises(ShapeError, match="non-finite"):
        as_matrix([[np.nan]], None, "X")
