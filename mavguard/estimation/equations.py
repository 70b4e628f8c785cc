"""The chain's equations, each written once, for one sample or for a run of samples.

``Engine.step`` evaluates them on one telemetry sample (1-D arrays: a state x (6,), a
command u (3,), the stacked state X (n,)), the batch path (batch.py) on a run of m
samples (the same quantities as rows: (m, 6), (m, 3), (m, n)).  Each function indexes
the last axis (``x[..., :3]``), reduces over it (``axis=-1``) and multiplies rows from
the left (``x @ M.T``), so one body serves both; where one sample is held as Python
floats for speed (``linalg.columns``), the formula is still written once.  The batch
path may differ from ``step`` only by the round-off of reassociated products (a gemm
instead of a gemv, a cumulative sum instead of a running one): docs/theory.md, section
"One engine, two evaluations".

Elsewhere, written the same way: Eq. 5 (``model.control``), the envelope
(``Envelope.excess``), the attitude measurement (``lagaware.attitude_accel``) and the
detector's filters (``detector.Detector.filtered``).
"""

from __future__ import annotations

import math

import numpy as np

from .linalg import Scalar, columns


def recur(X0: np.ndarray, phi: np.ndarray, C: np.ndarray) -> np.ndarray:
    """The sampled stacked system over its steps: X_k = phi X_k-1 + c_k from X0, for one
    step (C of one row, 1-D: the state after it) or for the rows of C in order (the
    states after each).  The only sequential part of the linear chain."""
    if C.ndim == 1:
        return phi @ X0 + C
    m = C.shape[0]
    if m < RECUR_BLOCKED_FROM:
        out = np.empty_like(C)
        X = X0
        for k in range(m):
            X = phi @ X + C[k]
            out[k] = X
        return out
    return _recur_blocked(X0, phi, C)


RECUR_BLOCKED_FROM = 128  # rows: below this the plain loop is as fast


def _recur_blocked(X0: np.ndarray, phi: np.ndarray, C: np.ndarray) -> np.ndarray:
    """``recur`` over m rows in blocks of B, as the detector's low-pass (theory section 12,
    "Tolerance"): within block b (state S_b before it)
        X_bB+i = phi^i S_b + Z_b,i,   Z_b,i = phi Z_b,i-1 + c_bB+i,  Z_b,0 = 0,
    Z for all blocks at once (B products of rows), S_b+1 = X_bB+B one block after the
    other (m / B products), then phi^i S_b for every block and i in one product: about
    2 sqrt(m) Python steps instead of m.  The same sums, reassociated: a stable phi keeps
    the difference at round-off (tests/estimation/test_equations.py)."""
    m, n = C.shape
    B = min(64, max(8, int(math.isqrt(m))))
    nb = -(-m // B)
    Cb = np.zeros((nb * B, n))
    Cb[:m] = C
    Cb = Cb.reshape(nb, B, n)
    phiT = phi.T
    Z = np.empty_like(Cb)
    z = Cb[:, 0]
    Z[:, 0] = z
    for i in range(1, B):
        z = z @ phiT + Cb[:, i]
        Z[:, i] = z
    pows = np.empty((n, B, n))  # (phi^1 .. phi^B)^T side by side: pows[:, i] = (phi^(i+1))^T
    P = phiT
    pows[:, 0] = P
    for i in range(1, B):
        P = P @ phiT
        pows[:, i] = P
    S = np.empty((nb, n))  # the state before each block
    s = X0
    for b in range(nb):
        S[b] = s
        s = s @ P + Z[b, B - 1]
    # X_bB+i = S_b (phi^(i+1))^T + Z_b,i  (row i of block b, i from 0), all in one product
    X = (S @ pows.reshape(n, B * n)).reshape(nb, B, n) + Z
    return X.reshape(nb * B, n)[:m]


def hold_input(w0: np.ndarray, w1: np.ndarray, g0T: np.ndarray, g1T: np.ndarray) -> np.ndarray:
    """The inputs' share of a step with first-order hold between the inputs at its start
    (w0) and at its end (w1): X_k = phi X_k-1 + (g0 - g1) w0 + g1 w1 (system.py)."""
    return w0 @ g0T + w1 @ g1T


def lag_output(l: np.ndarray, u: np.ndarray, ClT: np.ndarray, DlT: np.ndarray) -> np.ndarray:
    """The command through the response lag: a = Cl l + Dl u (model.lag_model); a = u
    without lag."""
    return u if ClT.shape[0] == 0 else l @ ClT + u @ DlT


def uio_error(x: np.ndarray, z: np.ndarray, RT: np.ndarray) -> np.ndarray:
    """The UIO's error from its state z."""
    # x_tilde = x - x_hat, x_hat = z + H x: x_tilde = (I - H) x - z = R x - z   (18)
    return x @ RT - z


def interval_excess(x: np.ndarray, upper: np.ndarray, lower: np.ndarray) -> np.ndarray:
    """How far the measurement lies beyond each bound of the interval observer:
    [y - xu, xl - y] (12), the linear part of Property 4."""
    return np.concatenate([x - upper, lower - x], axis=-1)


def interval_residual(excess: np.ndarray, n_bar: np.ndarray):
    """The interval residual from ``interval_excess`` (r > 0: attack evidence): a 0-d
    array for one sample, (m,) for rows."""
    # r = max{max(y - n - xu), max(xl - y - n)}   (Property 4)
    return (np.maximum(excess[..., :6], excess[..., 6:]) - n_bar).max(axis=-1)


def rao_estimate(x: np.ndarray, xi: np.ndarray, GH1T: np.ndarray) -> np.ndarray:
    """The RAO's attack estimate from its state xi = [x_hat; F_I] (rao.py)."""
    # F_hat = Gamma H1 z_y + F_I,  z_y = y - x_hat   (29, integrated)
    return (x - xi[..., :6]) @ GH1T + xi[..., 6:]


def kf_estimate(X: np.ndarray, iF: np.ndarray, ih) -> np.ndarray:
    """The lag-aware filter's attack estimate: the command-level attack F, plus the
    harmonic h where the filter models one (lagaware.py).  ``iF``, ``ih``: the indices
    of F and h in X for each axis."""
    return X[..., iF] + X[..., ih] if ih is not None else X[..., iF]


def kf_predicted(X: np.ndarray, idx: tuple, tau, full: bool) -> np.ndarray:
    """F_hat carried over ``tau`` seconds along the filter's model: the ramp F + Fd tau
    (``full``), the harmonic h cos(w tau) + h'/w sin(w tau).  ``tau``: a float, or a
    column (m, 1) for rows."""
    iF, iFd, ih, ihd, w = idx
    f = X[..., iF] + (X[..., iFd] * tau if full else 0.0)
    if ih is not None:
        f = f + X[..., ih] * np.cos(w * tau) + X[..., ihd] / w * np.sin(w * tau)
    return f


def aud_correction(x_tilde: np.ndarray, gainT: np.ndarray) -> np.ndarray:
    """The AUD's component outside span(B), cancelled as a velocity-setpoint shift
    delivered as the equivalent acceleration: kv (RA - L)_p x_tilde (engine.EngineConfig)."""
    return x_tilde @ gainT


def engage_force(F_hat: np.ndarray, threshold: tuple):
    """|F_hat| beyond the engage threshold on some axis: compensation starts before the
    interval residual confirms (EngineConfig.engage_threshold; a bool, or a list for rows)."""
    xp, (f0, f1, f2) = columns(F_hat)
    big = (abs(f0) > threshold[0]) | (abs(f1) > threshold[1]) | (abs(f2) > threshold[2])
    return big if xp is Scalar else big.tolist()


def integral(int0: np.ndarray, g_prev: np.ndarray, g: np.ndarray, dt) -> np.ndarray:
    """int_t0^t u_0, the trapezoid over each measured step from ``int0``: g_prev is the
    integrand at the start of the first step, g the integrand at each sample (one
    sample 1-D, or rows), dt the step length (a float or a column (m, 1))."""
    if g.ndim == 1:
        return int0 + 0.5 * dt * (g_prev + g)
    prev = np.concatenate([g_prev[None, :], g[:-1]])
    return int0 + np.cumsum(0.5 * dt * (prev + g), axis=0)


def sliding_variable(v: np.ndarray, v0: np.ndarray, integ: np.ndarray) -> np.ndarray:
    """The ISMSC's sliding variable in its measured-velocity form (Compensator)."""
    # sigma = W e - W e(t0) - W int A_bar e = (v - v(t0)) - int_t0^t u_0   (38)
    return (v - v0) - integ


def ismsc_control(F_pred: np.ndarray, u_aud, sigma: np.ndarray, rho: float, phi: float) -> np.ndarray:
    """The correction: cancel the (predicted) attack, add the AUD correction, and, with
    rho > 0, the switching term with a boundary layer phi against chattering."""
    u = -F_pred if u_aud is None else u_aud - F_pred
    if rho > 0:
        xp, (s0, s1, s2) = columns(sigma)
        # u_c = -rho (W B)^-1 sigma / max(|sigma|, phi) - F_hat,  W B = I   (39)
        u = u - rho * sigma / xp.col(xp.maximum(xp.sqrt(s0 * s0 + s1 * s1 + s2 * s2), phi))
    return u


def limited(u: np.ndarray, u_max: float) -> np.ndarray:
    """``u`` scaled down to |u| <= u_max (the same direction); unchanged, exactly, below."""
    xp, (u0, u1, u2) = columns(u)
    s = u_max / xp.maximum(xp.sqrt(u0 * u0 + u1 * u1 + u2 * u2), u_max)
    return u if xp is Scalar and s == 1.0 else u * xp.col(s)
