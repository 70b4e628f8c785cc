"""The batch path: ``Engine.run_log`` evaluates the chain on runs of samples as arrays.

Between the events that make the chain nonlinear -- the envelope clipping, the step
length changing, the attitude appearing or going, a restart -- the chain is one
linear time-invariant recursion driven by known inputs (the samples and the setpoints
in force), so a run of samples is computed with its inputs, commands and outputs as
rows: the same functions ``Engine.step`` evaluates on one sample (Eq. 5 in
model.control, the stacked system's ``advance``, ``Engine.conclude``), one matrix
product per sample where the recursion is sequential, and the same state machines
(``Engine.decide``) one sample at a time.  Anything else goes through ``step`` as
usual, from the exact state before it.  Only the bookkeeping lives here: which
samples make a run, the setpoints in force over each step (the queue rule of
``engine.take``), the references as a table, and the engine's state after the run.
"""

from __future__ import annotations

import copy
from itertools import chain
from typing import Optional

import numpy as np

from .calllog import COAST_REF, RESTART, CallLog
from .delivery import over
from .model import Reference, control, position_error
from .outputs import RunResult
from .system import OUT
from .validity import shrink


class RefTable:
    """A CallLog's references as a table of Eq. 5's terms (``ControlTerms.rows``), plus
    any Reference the engine already held (appended on first sight)."""

    def __init__(self, log: CallLog, engine):
        self.log, self.terms = log, engine.terms
        self.P, self.V, self.A = log.ref_p, log.ref_v, log.ref_a
        self._ids = {id(r): i for i, r in log._refs.items()}
        self._extra: dict[int, Reference] = {}
        self._prepare()

    def _prepare(self) -> None:
        self.rows = self.terms.rows(self.P, self.V, self.A)

    def ref(self, i: int) -> Reference:
        r = self._extra.get(i)
        if r is None:
            r = self.log.reference(i)
            self._ids[id(r)] = i
        return r

    def index(self, ref: Optional[Reference]) -> Optional[int]:
        """The row of ``ref`` (by identity), appended if it is not in the log."""
        if ref is None:
            return None
        i = self._ids.get(id(ref))
        if i is None:
            row = lambda x: np.full((1, 3), np.nan) if x is None else np.asarray(x, float)[None, :]  # noqa: E731
            i = self.P.shape[0]
            self.P = np.vstack([self.P, row(ref.position)])
            self.V = np.vstack([self.V, row(ref.velocity)])
            self.A = np.vstack([self.A, row(ref.acceleration)])
            self._prepare()
            self._ids[id(ref)] = i
            self._extra[i] = ref
        return i

    def at(self, rows: np.ndarray) -> tuple:
        """The terms of Eq. 5 for each sample's setpoint row."""
        return tuple(a[rows] for a in self.rows)


def run_log(engine, log: CallLog) -> RunResult:
    """``Engine.run_log``: the calls of ``log`` in order through ``engine`` (an Engine),
    runs of samples as arrays."""
    log.check()
    m = len(log)
    res = RunResult.empty(m)
    tab = RefTable(log, engine)
    X6 = np.hstack([log.p, log.v]) if m else np.zeros((0, 6))
    T = log.t.tolist()
    # plain lists: the per-sample loops below index them one element at a time
    evb, evr, evt = log.ev_before.tolist(), log.ev_ref.tolist(), log.ev_t.tolist()
    lists = (T, evb, evr, evt, (~np.isnan(log.att[:, 0])).tolist() if m else [], log.ref.tolist())
    e, ne = 0, len(evt)
    k, hold = 0, 0
    while True:
        while e < ne and evb[e] == k:  # the calls before sample k
            i = evr[e]
            if i == RESTART:
                engine.restart()
            elif i == COAST_REF:
                x = log.ev_x[e]
                engine.coast(evt[e], x[:3], x[3:])
            else:
                te = evt[e]
                engine.forwarded(tab.ref(i), None if te != te else te)
            e += 1
        if k >= m:
            break
        j = k
        if hold <= 0 and engine.t is not None and engine._w is not None:
            j, e, stopped = _run(engine, log, tab, X6, lists, k, e, res)
            if j < m and stopped:
                # after a run that could not start or was cut short, step a few samples
                # before trying again
                hold = engine.FAST_MIN
        if j == k:
            res.put(k, engine.step(T[k], X6[k, :3], X6[k, 3:], tab.ref(lists[5][k]), log.attitude(k)))
            j = k + 1
            hold -= 1
        k = j
    return res


def _run(engine, log: CallLog, tab: RefTable, X6, lists, k0: int, e0: int, res) -> tuple:
    """A run of samples from ``k0`` on (the calls before ``k0`` are made): the next sample
    index, the next call index, and whether the run stopped short (nothing to run, or a
    clip ended it), after which ``run_log`` steps FAST_MIN samples before trying again."""
    cfg = engine.cfg
    if engine.loop is not None:
        # the autopilot's velocity loop (velloop.py: its integrator, anti-windup and
        # limits) is evaluated by step() alone, one sample at a time
        return k0, e0, True
    T, evb, evr, evt, with_att, R_all = lists
    t_prev = engine.t
    dt = T[k0] - t_prev
    if not 0 < dt <= cfg.max_gap:
        return k0, e0, True
    key = int(round(dt * 1e6))
    has_att = with_att[k0]
    # under attack evidence the allowance is frozen (13.4): the run assumes the state it
    # starts in holds throughout, and ends where the detector says otherwise
    frozen = engine.err is not None and (engine.detector.evidence or engine.detector.attack)
    nz = engine.noise
    if nz is not None and not nz.estimated:
        return k0, e0, True  # the first samples, until the first estimate: step() makes it
    # the steps of the run, and for each the setpoint in force over it (the last one
    # sent up to its middle, as step() takes them off the queue) at its start and end
    ne, n_all = len(evt), len(T)
    pending = [(te, tab.index(f)) for te, f in engine._events]
    fwd = tab.index(engine.fwd)
    gcs_prev = tab.index(engine._ref_prev)
    segs_l, g_start, g_end, snaps = [], [], [], []
    e, k, t_last = e0, k0, t_prev
    while k < n_all and k - k0 < engine.FAST_MAX:
        e1 = e
        if k > k0:
            while e1 < ne and evb[e1] == k and evr[e1] >= 0:
                e1 += 1
            if e1 < ne and evb[e1] == k:
                break  # a restart or a coast before sample k: run_log makes it
        tk = T[k]
        if int(round((tk - t_last) * 1e6)) != key or with_att[k] != has_att:
            break
        for q in range(e, e1):
            te = evt[q]
            pending.append((t_last if te != te else te, evr[q]))
        if pending:  # the arithmetic of step() (Engine._in_force_over), to the last bit
            segs, fwd, pending = over(pending, t_last, tk, fwd, cfg.latency, cfg.max_gap)
        else:
            segs = ((1.0, fwd),)
        gcs = R_all[k]
        segs_l.append(segs)
        g_start.append(gcs_prev)
        g_end.append(gcs)
        snaps.append((fwd, tuple(pending), e1))
        gcs_prev = gcs
        e, t_last = e1, tk
        k += 1
    m = len(segs_l)
    if m < engine.FAST_MIN:
        return k0, e0, True
    Xm = X6[k0:k0 + m]
    if not np.all(np.isfinite(Xm)):
        return k0, e0, True
    if nz is not None:
        # the noise estimate's pushes and updates over the rows (it depends on the samples
        # alone): the run goes through the updates that leave the noise in force as it is
        # and ends with the sample of the first that changes it, whose update is made after
        # that sample's conclusion, as in step() (the thresholds and the widening change
        # from the next sample on)
        r, nz_plan = nz.scan(log.t[k0:k0 + m], Xm)
        if r < m:
            m = r
            Xm = Xm[:m]
            del segs_l[m:], g_start[m:], g_end[m:]
    R = log.ref[k0:k0 + m]
    Xprev = np.vstack([engine._x[None, :], Xm[:-1]])  # the state at the start of each step
    rt = tab.at(R)
    U0 = control(Xm, rt)  # what the GCS's setpoints command   (5)
    S0 = None
    if cfg.envelope is not None:
        S0 = cfg.envelope.excess(U0)
        U0 = U0 - S0  # as the vehicle can follow it, as step() feeds the lag and the ISMSC
    UF, UA, Us = _over_steps(Xm, Xprev, segs_l, g_start, g_end, tab)  # at each step's end and start
    W = np.empty((m, 13))
    W[:, :6], W[:, 6:9], W[:, 9:12], W[:, 12] = Xm, UF, U0, 1.0
    Wp = np.empty((m, 13))
    Wp[0] = engine._w
    Wp[1:] = W[:-1]
    Wp[:, 6:9] = UA
    Xs = engine.sys.advance(engine.X, key * 1e-6, Wp, W, log.att[k0:k0 + m] if has_att else None)
    Y = engine.sys.outputs(Xs, W)
    Fh = Y[:, OUT["F_hat"]]
    Fev, val = Fh, None
    if engine.err is not None:
        Fev, val = _validity(engine, key * 1e-6, Xs, U0, S0, Y, Fh, frozen)
    # the envelope: the run ends before the first sample whose command (at the start or
    # the end of its step) the vehicle would clip; step() then feeds the estimators the
    # clipped command (Engine._expected)
    stop = m
    env = cfg.envelope
    if env is not None:
        # both ends use F_hat of the step before: as evidence (less nu) or whole while
        # compensating, which only conclude() decides, so a run stops where either clips
        bad = np.zeros(m, bool)
        # (under evidence, the whole F_hat: Engine._expected)
        for F, F0 in (((Fh, engine.F_hat),) if frozen else ((Fev, engine.F_ev), (Fh, engine.F_hat))):
            Fprev = np.vstack([F0[None, :], F[:-1]])
            for C, used in Us:  # each setpoint in force (step() clips each, then weighs)
                bad |= env.excess(C + Fprev).any(axis=1) if used is None else (
                    env.excess(C + Fprev).any(axis=1) & used)
        if bad.any():
            stop = int(np.argmax(bad))
    if stop == 0:
        return k0, e0, True
    m = stop
    Xm, Xs, Y, Fh, Fev = Xm[:m], Xs[:m], Y[:m], Fh[:m], Fev[:m]
    Tr = log.t[k0:k0 + m]
    dts = np.diff(np.concatenate([[t_prev], Tr])).tolist()  # the measured steps, as step() takes them
    EP = position_error(Xm, tuple(a[:m] for a in rt))
    det = engine.detector
    if engine.err is not None:
        saved = (_snapshot(det), _snapshot(engine.comp))
        det.trace = []
    try:
        flags, compd, on, x_tilde, r, uc, sig = engine.conclude(key * 1e-6, dts, Xm, Xs, Y, EP, Fev)
        if engine.err is not None:
            # the allowance of sample k assumed the evidence after sample k - 1: where that
            # changed, the run ends there and is concluded again on its valid part
            changed = [k for k in range(1, m) if det.trace[k - 1] != frozen]
            if changed:
                m = changed[0]
                det.__dict__.update(saved[0])
                engine.comp.__dict__.update(saved[1])
                det.trace = None
                Xm, Xs, Y, Fh, Fev = Xm[:m], Xs[:m], Y[:m], Fh[:m], Fev[:m]
                Tr, dts, EP = Tr[:m], dts[:m], EP[:m]
                flags, compd, on, x_tilde, r, uc, sig = engine.conclude(key * 1e-6, dts, Xm, Xs, Y, EP, Fev)
                stop = m  # cut short: step() takes the next sample
    finally:
        det.trace = None
    up, lo = Xs[:, engine.sys.s_up], Xs[:, engine.sys.s_lo]
    if val is not None:
        D, M6, P, PR = val
        up, lo = up + D[:m], lo - D[:m]
        n_taps = engine._hist.shape[0]
        hist = np.concatenate([engine._hist[::-1], M6[:m]])  # oldest first
        engine._hist = np.ascontiguousarray(hist[-n_taps:][::-1])
        engine._delta, engine._mu, engine._peak = D[m - 1].copy(), M6[m - 1, :3].copy(), P[m - 1].copy()
        engine._peak_rate = PR[m - 1].copy()
        engine.F_ev = Fev[m - 1]
    else:
        engine.F_ev = Fh[m - 1]
    res.put_many(k0, Tr, flags, compd, on, Fh, uc, EP, x_tilde, r, up, lo, sig)
    q = m - 1
    engine.X = Xs[q].copy()
    engine.t, engine.F_hat = float(Tr[q]), Fh[q]
    engine._w, engine._x = W[q].copy(), Xm[q].copy()
    engine._ref_prev = tab.ref(int(R[q]))
    engine._terms_prev = engine.terms.of(engine._ref_prev)
    # the setpoints the queue held after the last step: what step() would have left there
    f, pend, e_next = snaps[q]
    engine.fwd = None if f is None else tab.ref(f)
    engine._events = [(te, tab.ref(i)) for te, i in pend]
    engine.last = res.output(k0 + q)
    if nz is not None and nz.commit(nz_plan, m):
        engine.set_noise(*nz.held)  # the last sample's update changed the noise in force
    return k0 + m, e_next, stop < len(segs_l)


def _over_steps(X, Xprev, segs: list, g_start: list, g_end: list, tab) -> tuple:
    """The commands over each step of a run, at its end (the states ``X``, a row a step)
    and its start (``Xprev``), for the setpoints in force over it (``segs``: per step
    ((weight, table index or None), ...), in time order, delivery.over; None: the GCS's
    own, ``g_start`` / ``g_end`` at the two ends): their weighted means, as
    Engine._expected_over adds them, and each setpoint's command with the rows it is in
    force on ([(C, rows or None: all)]).  A step with one setpoint takes its command
    unweighted, as step() does."""
    n = max(map(len, segs))
    if n == 1:
        ie = [g if s[0][1] is None else s[0][1] for s, g in zip(segs, g_end)]
        ia = [g if s[0][1] is None else s[0][1] for s, g in zip(segs, g_start)]
        CF = control(X, tab.at(np.array(ie, dtype=np.intp)))
        CA = control(Xprev, tab.at(np.array(ia, dtype=np.intp)))
        return CF, CA, [(CF, None), (CA, None)]
    # flattened (weight, index) of every step's setpoints, then scattered into n columns;
    # a column a step does not use repeats its first setpoint with weight 0
    m = len(segs)
    cnt = np.fromiter(map(len, segs), dtype=np.intp, count=m)
    flat = list(chain.from_iterable(segs))
    Wf = np.fromiter((w for w, _ in flat), dtype=float, count=len(flat))
    Ff = np.fromiter((-1 if f is None else f for _, f in flat), dtype=np.intp, count=len(flat))
    row = np.repeat(np.arange(m), cnt)
    col = np.arange(len(flat)) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    mine = Ff < 0  # before the first report: the GCS's own, at each end
    Fe = np.where(mine, np.repeat(np.asarray(g_end, dtype=np.intp), cnt), Ff)
    Fa = np.where(mine, np.repeat(np.asarray(g_start, dtype=np.intp), cnt), Ff)
    first = col == 0
    IE = np.repeat(Fe[first][:, None], n, axis=1)
    IA = np.repeat(Fa[first][:, None], n, axis=1)
    IE[row, col], IA[row, col] = Fe, Fa
    W = np.zeros((m, n))
    W[row, col] = Wf
    used = W > 0.0
    single = (used.sum(axis=1) == 1)[:, None]
    out = []
    means = []
    for Xs, I in ((X, IE), (Xprev, IA)):
        U = None
        for j in range(n):
            C = control(Xs, tab.at(I[:, j]))
            out.append((C, used[:, j]))
            if j == 0:
                U = np.where(single, C, W[:, :1] * C)
            else:
                U = np.where(used[:, j:j + 1], U + W[:, j:j + 1] * C, U)
        means.append(U)
    return means[0], means[1], out


_SHARED = ("cfg", "_gains", "thresholds")  # the configuration and its caches: not state


def _snapshot(obj) -> dict:
    """A state machine's state, to undo a conclude(): its attributes, the mutable ones copied."""
    return {k: (v if k in _SHARED or isinstance(v, (bool, int, float, str, type(None)))
                else copy.deepcopy(v)) for k, v in obj.__dict__.items()}


def _validity(engine, dt: float, Xs, U0, S0, Y, Fh, frozen: bool) -> tuple:
    """The model-error allowance over a run (validity.py; Engine.step's block on rows):
    mu (13.1) at each sample, the bounds' widening Delta (13.2), the interval excess less
    Delta (in Y, in place), and F_hat less nu (13.3).  Returns (F_ev, (Delta, mu and its
    rate bound as rows of 6, the held transient))."""
    mu, P = engine.allowance(Xs, U0, S0, dt, engine._peak, frozen)
    wn = engine._w_noise
    mu = mu + wn[:3]  # the noise's share (section 14), constant over the run
    rate, PR = engine.rate_allowance(Xs, dt, engine._peak_rate, frozen)
    M6 = np.concatenate([mu, rate], axis=1)
    W9 = np.concatenate([mu, np.broadcast_to(wn[3:], (mu.shape[0], 6))], axis=1)
    W9p = np.vstack([np.concatenate([engine._mu, wn[3:]])[None, :], W9[:-1]])
    D = engine.widening.run(engine._delta, dt, W9p, W9)
    ex = OUT["excess"]
    Y[:, ex] -= np.concatenate([D, D], axis=1)
    # nu_j = sum_l sum_i |h_l,i,j| mu_k-l,i   (13.3): the last taps' history, then the run
    H = engine._H
    n_taps = H.shape[0]
    full = np.concatenate([engine._hist[::-1][1:], M6])  # the n_taps - 1 samples before, oldest first
    win = np.lib.stride_tricks.sliding_window_view(full, n_taps, axis=0)  # (m, 6, n_taps), oldest first
    newest = np.ascontiguousarray(win[:, :, ::-1].transpose(0, 2, 1)).reshape(win.shape[0], -1)  # (m, taps x 6)
    nu = newest @ engine._HT
    return shrink(Fh, nu), (D, M6, P, PR)
