"""The stacked linear system of the engine: observers, response lags and the lag-aware
filter's prediction in one model, sampled exactly per step length.

The observers, the response lags and the lag-aware filter's prediction are all linear
in the measured state y and the two commands u_fwd, u_0, so their continuous-time
models (uio.py, interval.py, rao.py, model.lag_model, lagaware.axis_model) stack into
one system X' = M X + N w, w = [y; u_fwd; u_0; 1], sampled exactly for each measured
step with a first-order hold on the inputs (the lags feed the observers inside the
system, so their outputs are not interpolated):

    X_k = phi X_k-1 + (g0 - g1) w_k-1 + g1 w_k.

The lag-aware filter's measurement update (steady-state gain K for the step length)
is folded into the same recursion: X+ = (I - K C) X- + K z, so a step is
X_k = Apost phi X_k-1 + Apost b_k + K z_k.  Its horizontal measurement z comes from
ATTITUDE through the vertical estimate and the lagged command, which depend on the
lags and the vertical filter only: those go first ("pre"), over the same steps.

``advance`` takes one step (1-D inputs, the live step) or a run of steps of one length
(rows of inputs, the batch path) with the same code.
"""

from __future__ import annotations

import numpy as np

from .equations import (aud_correction, hold_input, interval_excess, kf_estimate, lag_output, rao_estimate, recur,
                        uio_error)
from .lagaware import attitude_accel
from .linalg import columns, expm
from .model import B, lag_model


class _Step:
    """The sampled system for one step length (and the filter's folds, made on demand)."""

    def __init__(self, phi, g0, g1):
        self.phi = phi
        self.g0T = np.ascontiguousarray(g0.T)
        self.g1T = np.ascontiguousarray(g1.T)
        self.folds: dict = {}


OUT = {"F_hat": slice(0, 3), "x_tilde": slice(3, 9), "excess": slice(9, 21), "g": slice(21, 24),
       "u_aud": slice(24, 27)}  # the columns of StackedSystem.outputs


class StackedSystem:
    def __init__(self, model, uio, interval, rao, kf):
        self.model, self.uio, self.interval, self.rao, self.kf = model, uio, interval, rao, kf
        self.blocks: dict[str, slice] = {}
        self.n = 0
        add = self._add
        s_uio, s_up, s_lo = add("uio", 6), add("upper", 6), add("lower", 6)
        lagged, Ml, Nl, Cl, Dl = lag_model(model.lag)
        nl = Ml.shape[0]
        s_lf, s_lr = add("lag_fwd", nl), add("lag_ref", nl)
        s_rao = add("rao", 9) if rao is not None else None
        s_kf = [add(f"kf{i}", ax.n) for i, ax in enumerate(kf)] if kf else []
        n = self.n
        M = np.zeros((n, n))
        N = np.zeros((n, 13))
        Y, UF, U0, ONE = slice(0, 6), slice(6, 9), slice(9, 12), slice(12, 13)
        # response lags (model.lag_model): l' = Ml l + Nl u;  a = Cl l + Dl u
        self.lagged = lagged
        self.ClT, self.DlT = np.ascontiguousarray(Cl.T), np.ascontiguousarray(Dl.T)
        M[s_lf, s_lf] = Ml
        N[s_lf, UF] = Nl
        M[s_lr, s_lr] = Ml
        N[s_lr, U0] = Nl

        def feed_a(rows: slice, Ba: np.ndarray) -> None:
            """Rows driven by Ba a, with a the forwarded command through the lag."""
            M[rows, s_lf] += Ba @ Cl
            N[rows, UF] += Ba @ Dl

        # UIO (Theorem 1): z' = (RA - L) z + ((RA - L) H + L) y
        M[s_uio, s_uio] = uio.M
        N[s_uio, Y] = uio.M @ uio.H + uio.L
        # interval observer (Theorem 2): x' = Psi x + L y + B a + w
        iv = interval
        for s, w in ((s_up, iv.w_upper), (s_lo, iv.w_lower)):
            M[s, s] = iv.Psi
            N[s, Y] = iv.L
            N[s, ONE] = w[:, None]
            feed_a(s, B)
        # RAO (Theorem 3): xi' = M xi + [[B], [0]] a + [[L'], [Gamma H2]] y
        if rao is not None:
            M[s_rao, s_rao] = rao.M
            N[s_rao, Y] = np.vstack([rao.L + B @ rao.GH1, rao.GH2])
            feed_a(s_rao, np.vstack([B, np.zeros((3, 3))]))
            self.GH1T = np.ascontiguousarray(rao.GH1.T)
        # lag-aware filter, prediction part: s' = M_k s + N_k a_i
        for i, (s, ax) in enumerate(zip(s_kf, kf or [])):
            M[s, s] = ax.M
            e = np.zeros((1, 3))
            e[0, i] = 1.0
            feed_a(s, ax.Nvec[:, None] @ e)
        self.M, self.N = M, N
        self.s_uio, self.s_up, self.s_lo, self.s_lf, self.s_lr = s_uio, s_up, s_lo, s_lf, s_lr
        self.s_rao, self.s_kf = s_rao, s_kf
        self.RT = np.ascontiguousarray(uio.R.T)
        self._cache: dict[int, _Step] = {}
        if kf:
            self._kf_indices()

    def _add(self, name: str, size: int) -> slice:
        s = slice(self.n, self.n + size)
        self.blocks[name] = s
        self.n += size
        return s

    def _kf_indices(self) -> None:
        s, ax = self.s_kf, self.kf
        at = lambda key: np.array([s[i].start + ax[i].idx[key] for i in range(3)])  # noqa: E731
        harmonic = "h" in ax[0].idx
        self.iF, self.ih = at("F"), (at("h") if harmonic else None)
        # the predicted attack (kf_predicted): F, F', h, h', omega
        self.pred_idx = (self.iF, at("Fd"), self.ih, at("hd") if harmonic else None, ax[0].omega)
        # "pre": the lags and the vertical filter, which depend on nothing else
        pre = np.zeros(self.n, bool)
        pre[self.s_lf] = True
        pre[s[2]] = True
        idx = np.flatnonzero(pre)
        if np.any(self.M[np.ix_(pre, ~pre)]):
            raise AssertionError("the lags or the vertical filter depend on other states")
        self.pre = idx
        loc = {j: q for q, j in enumerate(idx)}
        self.pre_z = np.array([loc[j] for j in range(s[2].start, s[2].stop)])
        self.pre_lf = np.array([loc[j] for j in range(self.s_lf.start, self.s_lf.stop)], dtype=np.int64)
        self.pre_iF = self.pre_z[ax[2].idx["F"]]
        self.pre_ih = self.pre_z[ax[2].idx["h"]] if harmonic else None
        # what the attitude measurement needs of the lags and the vertical filter (which
        # needs both horizontal axes lagged): the forwarded command through the lag on x
        # and y, the vertical acceleration a_z + F_z and the rates of the lagged x and y
        # commands -- linear in (P, w1), so the same functions evaluated on a basis give
        # one product q = P MP + w1 MW
        rate = {i: 2 * j + 1 for j, i in enumerate(self.lagged)}
        if 0 in rate and 1 in rate:
            I_p, I_w = np.eye(idx.size), np.eye(13)
            a_p = lag_output(I_p[:, self.pre_lf], np.zeros((idx.size, 3)), self.ClT, self.DlT)
            a_w = lag_output(np.zeros((13, self.pre_lf.size)), I_w[:, 6:9], self.ClT, self.DlT)
            f_p = kf_estimate(I_p, self.pre_iF, self.pre_ih)
            r_p = I_p[:, self.pre_lf[[rate[0], rate[1]]]]
            self.att_P = np.column_stack([a_p[:, 0], a_p[:, 1], a_p[:, 2] + f_p, r_p])
            self.att_W = np.column_stack([a_w, np.zeros((13, 2))])

    # -- sampling -------------------------------------------------------------------
    def discrete(self, dt: float) -> _Step:
        key = int(round(dt * 1e6))
        hit = self._cache.get(key)
        if hit is not None:
            return hit
        h = key * 1e-6
        n, m = self.N.shape
        z = np.zeros((n + 2 * m, n + 2 * m))
        z[:n, :n] = self.M * h
        z[:n, n:n + m] = self.N * h
        z[n:n + m, n + m:] = np.eye(m)
        e = expm(z)
        phi, g0, g1 = e[:n, :n].copy(), e[:n, n:n + m].copy(), e[:n, n + m:].copy()
        # x1 = phi x0 + g0 w0 + g1 (w1 - w0) = phi x0 + (g0 - g1) w0 + g1 w1
        out = _Step(phi, g0 - g1, g1)
        if len(self._cache) > 64:
            self._cache.clear()
        self._cache[key] = out
        return out

    def _fold(self, d: _Step, dt: float, rows: int) -> dict:
        """The lag-aware filter's updates folded into the step: X+ = Apost (phi X + b) + K z
        with b = (g0 - g1) w0 + g1 w1 (``rows`` = 4: the horizontal axes measure g, g'
        from ATTITUDE too).  The parts of z that are inputs (p, v) fold into the input
        matrices: X+ = phi_f X + w0 Q0 + w1 Q1 (+ z_g K_g), rows from the left."""
        f = d.folds.get(rows)
        if f is not None:
            return f
        n, sz = self.n, self.s_kf[2]
        sxy = slice(self.s_kf[0].start, self.s_kf[1].stop)
        kx, ky, kz = self.kf
        Kz, Cz = kz.steady_gain(dt, 2)
        rx, ry = (rows if kx.lagged else 2), (rows if ky.lagged else 2)
        (Kx, Cx), (Ky, Cy) = kx.steady_gain(dt, rx), ky.steady_gain(dt, ry)
        K = np.zeros((kx.n + ky.n, rx + ry))
        C = np.zeros((rx + ry, kx.n + ky.n))
        K[:kx.n, :rx], K[kx.n:, rx:] = Kx, Ky
        C[:rx, :kx.n], C[rx:, kx.n:] = Cx, Cy
        Apost = np.eye(n)
        Apost[sxy, sxy] -= K @ C
        Apost[sz, sz] -= Kz @ Cz
        # z = [p_x, v_x, (g_x, g_x',) p_y, v_y, (g_y, g_y')]: which are inputs (w columns)
        # and which come from ATTITUDE (the columns of z_g)
        zw = [0, 3] + ([None, None] if rx == 4 else []) + [1, 4] + ([None, None] if ry == 4 else [])
        Kxy = np.zeros((13, n))  # w1's measurement columns -> the state
        Kg = np.zeros((zw.count(None), n))
        g = 0
        for c, wcol in enumerate(zw):
            if wcol is None:
                Kg[g, sxy] = K[:, c]
                g += 1
            else:
                Kxy[wcol, sxy] = K[:, c]
        Kxy[2, sz], Kxy[5, sz] = Kz[:, 0], Kz[:, 1]  # the vertical filter measures p_z, v_z
        idx, zl = self.pre, self.pre_z
        Ap = np.eye(idx.size)
        Ap[np.ix_(zl, zl)] -= Kz @ Cz
        Kp = np.zeros((13, idx.size))
        Kp[2, zl], Kp[5, zl] = Kz[:, 0], Kz[:, 1]
        T = np.ascontiguousarray
        f = {"phi": Apost @ d.phi, "Q0": T(d.g0T @ Apost.T), "Q1": T(d.g1T @ Apost.T + Kxy), "Kg": T(Kg),
             "pre_phi": Ap @ d.phi[np.ix_(idx, idx)]}
        if rows == 4:
            # one product pair for the whole step, the pre part and q's share of w1
            # (``advance``): columns [X | pre | q]
            f["Q0c"] = T(np.hstack([f["Q0"], d.g0T[:, idx] @ Ap.T, np.zeros((13, self.att_W.shape[1]))]))
            f["Q1c"] = T(np.hstack([f["Q1"], d.g1T[:, idx] @ Ap.T + Kp, self.att_W]))
        d.folds[rows] = f
        return f

    # -- the chain over its steps -----------------------------------------------------
    def initial(self, x: np.ndarray, u_fwd: np.ndarray, u_0: np.ndarray) -> np.ndarray:
        """The state at a (re)start: the observers at the first sample, the lags holding
        the commands, no attack estimated."""
        X = np.zeros(self.n)
        X[self.s_uio] = self.uio.R @ x
        X[self.s_up] = x + self.interval.n_bar + self.interval.init_margin  # Eq. 26, C = I
        X[self.s_lo] = x - self.interval.n_bar - self.interval.init_margin
        for j, i in enumerate(self.lagged):
            X[self.s_lf.start + 2 * j] = u_fwd[i]
            X[self.s_lr.start + 2 * j] = u_0[i]
        if self.s_rao is not None:
            X[self.s_rao.start:self.s_rao.start + 6] = x
        for i, (s, ax) in enumerate(zip(self.s_kf, self.kf or [])):
            X[s.start + ax.idx["p"]] = x[i]
            X[s.start + ax.idx["v"]] = x[3 + i]
        return X

    def estimate(self, X: np.ndarray, x: np.ndarray) -> np.ndarray:
        """F_hat from the state (one sample or rows)."""
        if self.kf is None:
            return rao_estimate(x, X[..., self.s_rao], self.GH1T)  # (29)
        return kf_estimate(X, self.iF, self.ih)

    def output_map(self, aud_gainT, compensation: bool) -> None:
        """The chain's outputs after a step, linear in the state X and the inputs w at the
        step's end, as one map Y = X MX + w MW: F_hat (29, or the filter's F + h),
        x_tilde (18), the interval excess (Property 4's linear part) and, when
        compensating, the integrand of sigma g = a_0 + u_aud and u_aud (``OUT``).  The
        matrices are the same functions evaluated on the basis vectors, so each
        equation stays written once; one product pair replaces a dozen small ones."""
        def outputs(X, w):
            x = w[:, :6]
            x_tilde = uio_error(x, X[:, self.s_uio], self.RT)  # (18)
            cols = [self.estimate(X, x), x_tilde, interval_excess(x, X[:, self.s_up], X[:, self.s_lo])]
            if compensation:
                a0 = lag_output(X[:, self.s_lr], w[:, 9:12], self.ClT, self.DlT)  # u_0 through the lag
                u_aud = aud_correction(x_tilde, aud_gainT) if aud_gainT is not None else np.zeros_like(a0)
                cols += [a0 + u_aud, u_aud]
            return np.concatenate(cols, axis=1)
        n = self.n
        self.MX = np.ascontiguousarray(outputs(np.eye(n), np.zeros((n, 13))))
        self.MW = np.ascontiguousarray(outputs(np.zeros((13, n)), np.eye(13)))
        probe = np.random.default_rng(0)
        X, w = probe.normal(size=(2, n)), probe.normal(size=(2, 13))
        if not np.allclose(outputs(X, w), X @ self.MX + w @ self.MW, rtol=1e-12, atol=1e-9):
            raise AssertionError("the chain's outputs are not linear in (X, w)")

    def outputs(self, X: np.ndarray, w: np.ndarray) -> np.ndarray:
        """Y = X MX + w MW (``output_map``) for one sample or rows; columns ``OUT``."""
        return X @ self.MX + w @ self.MW

    def advance(self, X: np.ndarray, dt: float, w0: np.ndarray, w1: np.ndarray, attitude=None) -> tuple:
        """The steps of length ``dt`` from state ``X``: w0, w1 the inputs at the start and
        the end of each step (one step: 1-D; a run: rows), ``attitude`` the ATTITUDE at
        each end (or None).  Returns the states after each step (``outputs`` reads them)."""
        d = self.discrete(dt)
        if self.kf is None:
            return recur(X, d.phi, hold_input(w0, w1, d.g0T, d.g1T))  # X_k = phi X_k-1 + b_k
        kx, ky = self.kf[0], self.kf[1]
        use_att = attitude is not None and kx.lagged and ky.lagged
        f = self._fold(d, dt, 4 if use_att else 2)
        if not use_att:
            return recur(X, f["phi"], hold_input(w0, w1, f["Q0"], f["Q1"]))  # the step and the updates
        n, npre = self.n, self.pre.size
        Cc = hold_input(w0, w1, f["Q0c"], f["Q1c"])
        C = Cc[..., :n]  # the step and the updates on p, v
        # the lags and the vertical filter first: the horizontal measurement needs them
        P = recur(X[self.pre], f["pre_phi"], Cc[..., n:n + npre])
        xp, (a_x, a_y, a_zF, r_x, r_y) = columns(P @ self.att_P + Cc[..., n + npre:])
        ax, ay, adx, ady = attitude_accel(attitude, a_zF)
        # z_g = [g_x, g_x', g_y, g_y']: the attack's share of the achieved acceleration
        # (ATTITUDE's less the expected, the forwarded command through the lag) and its rate
        return recur(X, f["phi"], C + xp.stack([ax - a_x, adx - r_x, ay - a_y, ady - r_y]) @ f["Kg"])
