"""What the guard saw in a flight, recorded for the baselines to run on offline.

``Recorder`` is a passive stage appended after the daemon's (``lockstep.fly(stages=...)``).
It keeps, for one vehicle, every telemetry sample the estimator stepped on (vehicle
time, position, velocity), the proposed chain's verdict on it (flag, r, whether the
detector was past its warm-up), every setpoint the vehicle was sent as the guard
interpreted it (the GCS's as forwarded, and the guard's own corrections) with the
vehicle time it was sent, and where the estimator (re)started.  The baselines
(``baselines/``) are fed exactly this: the same samples and the same setpoints in force,
through the same in-force rule as the engine (``calllog.take``), so they cost no
second flight.
"""

from __future__ import annotations

from typing import Optional

import numpy as np

from mavguard.proxy.mismatch import reported_flag

__all__ = ["Recorder", "Recording"]


class Recording:
    """One flight's record as arrays: ``t``, ``p`` (m x 3), ``v`` (m x 3), ``flag``
    (as the guard reports it: proxy/mismatch.py), ``engine_flag`` (the engine's own), ``echo``
    (bool: the echo's evidence of a changed setpoint stands), ``r``, ``armed`` (bool),
    ``start`` (bool: the estimator (re)started at this sample),
    ``sent`` [(t, Reference)], ``model`` (the guard's VehicleModel), ``envelope``,
    ``sigma`` (the noise the guard was told: sigma_p, sigma_v), ``design`` (its lag-aware
    filter's LagAwareDesign), ``u_max`` (its limit on the correction)."""

    def __init__(self, t, p, v, flag, r, armed, start, sent, model, envelope, sigma, warmup, design=None,
                 u_max=150.0, engine_flag=None, echo=None):
        self.t, self.p, self.v = t, p, v
        self.flag, self.r, self.armed, self.start = flag, r, armed, start
        self.sent, self.model, self.envelope, self.sigma, self.warmup = sent, model, envelope, sigma, warmup
        self.design, self.u_max = design, u_max
        self.engine_flag = flag if engine_flag is None else engine_flag
        self.echo = np.zeros(len(t), bool) if echo is None else echo

    def __len__(self) -> int:
        return len(self.t)

    def in_force(self) -> list:
        """The setpoint in force over the step that ends at each sample (None before the
        first): the last one sent up to the step's middle (``calllog.take``)."""
        from mavguard.estimation.calllog import take

        out = []
        queue = list(self.sent)
        fwd = None
        for k, t in enumerate(self.t):
            t_mid = t if k == 0 or self.start[k] else 0.5 * (self.t[k - 1] + t)
            if queue:
                fwd, queue = take(queue, t_mid, fwd)
            out.append(fwd)
        return out


class Recorder:
    def __init__(self):
        self.estimators = None
        self.warmup = 1.0
        self._t: list = []
        self._p: list = []
        self._v: list = []
        self._flag: list = []
        self._engine_flag: list = []
        self._echo: list = []
        self._r: list = []
        self._armed: list = []
        self._start: list = []
        self._sent: list = []
        self._started = None
        self.model = None
        self.envelope = None
        self.sigma = (0.0, 0.0)
        self.design = None
        self.u_max = 150.0

    def bind(self, estimators, warmup: float) -> None:
        self.estimators, self.warmup = estimators, float(warmup)

    # -- hooks ------------------------------------------------------------------------
    def estimate(self, v, out, smp) -> None:
        est = self.estimators.get(v.sysid)
        started = None if est is None else est.started_t
        if self.model is None and est is not None:
            cfg = est.engine.cfg
            self.model, self.envelope, self.sigma = cfg.model, cfg.envelope, (cfg.sigma_p, cfg.sigma_v)
            self.design, self.u_max = cfg.lagaware, float(cfg.u_max)
        self._start.append(started != self._started or bool(out.restarted))
        self._started = started
        self._t.append(float(smp.t))
        self._p.append(smp.p)
        self._v.append(smp.v)
        # the flag as the guard reports it (without the attack part of a model mismatch), the
        # engine's own, and whether the vehicle's echo shows a changed setpoint (proxy/echo.py)
        self._flag.append(int(reported_flag(self.estimators, v.sysid, out.flag)))
        self._engine_flag.append(int(out.flag))
        self._echo.append(self._echo_evidence(v))
        self._r.append(float(out.r))
        self._armed.append(started is None or out.t - started >= self.warmup - 1e-9)

    def _echo_evidence(self, v) -> bool:
        stage = getattr(self.estimators, "mismatch", None)
        echo = None if stage is None else stage.echo_stage
        st = None if echo is None else echo._st.get(v.sysid)
        return bool(st is not None and st.evidence)

    def forwarded(self, v, sp, wall: float) -> None:
        ref, _ = sp.sent_interpretation(v.autopilot)
        if ref is not None:
            self._sent.append((v.clock.now(wall), ref))

    def guard_setpoint(self, v, msg, wall: float) -> None:
        from mavguard.proxy.autopilot import interpret_setpoint

        ref, _ = interpret_setpoint(msg, v.autopilot)
        if ref is not None:
            self._sent.append((v.clock.now(wall), ref))

    def recording(self) -> Optional[Recording]:
        a = np.asarray
        return Recording(a(self._t, float), a(self._p, float).reshape(-1, 3), a(self._v, float).reshape(-1, 3),
                         a(self._flag, int), a(self._r, float), a(self._armed, bool), a(self._start, bool),
                         list(self._sent), self.model, self.envelope, self.sigma, self.warmup, self.design,
                         self.u_max, a(self._engine_flag, int), a(self._echo, bool))
