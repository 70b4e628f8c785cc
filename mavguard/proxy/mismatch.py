"""Mismatch: the model is wrong, not the link.  Said once; no attack flag and no rewrite on it.

The estimator's attack evidence (flag 1 or 3, or compensation engaging on F_hat) says the
vehicle does not move as the model predicts from the setpoints the guard sent.  Two things
explain that: something between the guard and the vehicle changed the setpoints (an
attack), or the vehicle does not follow the model (wrong parameters, wind, a payload, an
unmodelled controller structure).  The vehicle's echo (``echo.EchoStage``,
docs/echo.md) tells them apart without a model: it reports the setpoint the vehicle's
position controller runs on.  Per episode of attack evidence (from its first sample past
the detector's warm-up until the evidence is gone):

* **tampered** -- an echo in the episode's window (``lookback`` vehicle s before its start,
  never before the estimator's start, up to now) mismatched or was late (a timing verdict:
  a delay attack), or the echo's evidence stands: an attack, reported and compensated as
  today.  An episode is re-judged at every sample: an echo that shows tampering later in the
  episode makes it an attack (a mismatch episode can become an attack, never the reverse);
* **uncovered** -- no judged echo stream covers the window (the vehicle does not stream the
  echo, the echo was not judged there: a pause, an offset frame, the first second): the
  model's verdict, as without the echo -- until a mismatch was said: from then on the model
  is known wrong and its evidence alone is no attack;
* **clean** -- none of that, and matched echoes cover the last ``covered`` vehicle s before
  the episode (from the estimator's start if that is later) with no gap longer than ``gap``,
  the newest stamped at or after the episode's first sample: the vehicle flies exactly what
  the guard sent, so the model is wrong: "model mismatch".  (Over the whole window a gap is
  common: the echo is not judged in a pause of the GCS's stream longer than 0.5 s, while the
  estimator runs on for 1 s; an attack confined to such a gap and flagged more than
  ``covered`` after it ended would be taken for a mismatch);
* **pending** -- covered so far, but no echo yet stamped at or after the episode's start
  (the echo comes every 1 / rate s, a round trip late): the attack flag waits for it, at most
  ``wait`` vehicle s, after which the episode is uncovered; the compensation does not wait
  (a correction held for one echo period at an attack's onset doubled the demo's Upsilon_p
  over its first 10 s), so a wrong model is corrected on until its first verdict, about
  0.1 s.

The first clean episode gives the verdict: a ``model_mismatch`` event (WARNING, STATUSTEXT,
``/guard/events``), ``model_mismatch`` in the vehicle's summary (``/guard/status``, the
status line), and from then on the estimator's compensation is withheld
(``Estimator.withheld``) until the verdict is cleared: by a reboot or by a new model in
force (the params stage rebuilt the estimator on the vehicle's parameters).  Every episode
judged clean is reported without its attack part (``reported_flag``: flag 1 -> 0, 3 -> 2;
the AUD part stays), to the alert stage, the status and the evaluation; the engine's own
flag stays in ``/guard/flag``.  Tampering detection goes on in the echo stage, which alerts
on its own (``echo_mismatch``), and a tampered episode is reported as an attack.

What this cannot tell (docs/echo.md, "Model mismatch"; docs/security.md): an attacker
whose change the echo does not show (it also rewrites the echo, or delays the setpoints by
less than the echo's window) and who makes the model flag is taken for a model mismatch.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

from .vehicle import VehicleState

__all__ = ["MismatchStage", "reported_flag", "WITHHELD"]

#: what ``Estimator.withheld`` says while the verdict stands
WITHHELD = "model mismatch"


def reported_flag(estimators, sysid: int, flag: int) -> int:
    """The flag the guard reports for the engine's ``flag``: without its attack part while the
    estimator's evidence is judged a model mismatch (or waits for the echo) on ``sysid``."""
    stage = getattr(estimators, "mismatch", None)
    return flag if stage is None else stage.reported(sysid, flag)


@dataclass
class _State:
    verdict_t: Optional[float] = None  # vehicle s of the verdict (None: no mismatch said)
    verdict_model: Optional[dict] = None  # the model's values in force when it was said
    episode_t: Optional[float] = None  # first sample of the current evidence episode
    episode: Optional[str] = None  # "attack" | "mismatch" | "pending"
    episodes: dict = None  # judged episodes by class
    suppressed_s: float = 0.0  # vehicle s of evidence reported without its attack part
    last_t: Optional[float] = None
    cleared: int = 0
    first_excess: Optional[str] = None  # why the first episode was judged as it was

    def __post_init__(self):
        if self.episodes is None:
            self.episodes = {"attack": 0, "mismatch": 0, "uncovered": 0}


class MismatchStage:
    """Between the detect stage and the others (its ``estimate`` hook runs before the
    compensation's refresh and the alert): ``echo`` is the ``echo.EchoStage`` (None: no
    echo, nothing changes)."""

    def __init__(self, estimators, echo, warmup: float = 1.0, lookback: float = 5.0, covered: float = 1.0,
                 gap: Optional[float] = None, wait: Optional[float] = None):
        self.estimators = estimators
        self.echo_stage = echo
        self.warmup = float(warmup)
        self.lookback = float(lookback)  # vehicle s before the evidence: any tampering seen there counts
        self.covered = float(covered)  # vehicle s before the evidence the echo must cover without a gap
        period = 1.0 / echo.rate if echo is not None else 0.1
        # three echo periods: one echo lost or skipped is no gap; a pause of the stream is
        self.gap = float(gap) if gap is not None else 3.0 * period
        # one echo period, the round trip (the echo's window) and a period's margin
        self.wait = float(wait) if wait is not None else 2.0 * period + (echo.window if echo is not None else 0.1)
        self.guard = None
        self._st: dict[int, _State] = {}
        estimators.mismatch = self  # read by ``reported_flag``

    def attach(self, guard) -> None:
        self.guard = guard

    def _state(self, sysid: int) -> _State:
        st = self._st.get(sysid)
        if st is None:
            st = self._st[sysid] = _State()
        return st

    # -- what the others read -------------------------------------------------------------
    def reported(self, sysid: int, flag: int) -> int:
        st = self._st.get(sysid)
        if st is None or st.episode is None or st.episode == "attack" or flag not in (1, 3):
            return flag
        return flag & 2

    def standing(self, sysid: int) -> bool:
        st = self._st.get(sysid)
        return st is not None and st.verdict_t is not None

    def _values(self, sysid: int) -> Optional[dict]:
        m = self.estimators.model(sysid)
        return None if m is None else m[0]

    # -- hooks ------------------------------------------------------------------------------
    def reboot(self, v: VehicleState) -> None:
        self._clear(v, "the vehicle rebooted")

    def _clear(self, v: VehicleState, why: str) -> None:
        st = self._st.get(v.sysid)
        if st is None:
            return
        if st.verdict_t is not None:
            st.cleared += 1
            self.guard.event("model_mismatch_cleared", f"mavguard: model mismatch cleared: {why}", "notice", v,
                             statustext=True, since=st.verdict_t, why=why)
        st.verdict_t = st.verdict_model = None
        st.episode = st.episode_t = None
        est = self.estimators.get(v.sysid)
        if est is not None:
            est.withheld = None

    def estimate(self, v: VehicleState, out, smp) -> None:
        est = self.estimators.get(v.sysid)
        if est is None:
            return
        st = self._state(v.sysid)
        if st.verdict_t is not None and self._values(v.sysid) != st.verdict_model:
            self._clear(v, "a new vehicle model is in force")
        t = float(out.t)
        dt = 0.0 if st.last_t is None else min(max(t - st.last_t, 0.0), 0.5)
        st.last_t = t
        started = est.started_t
        warm = started is None or t - started >= self.warmup
        evidence = warm and (out.flag in (1, 3) or bool(out.compensating))
        if not evidence:
            st.episode = st.episode_t = None
        elif self.echo_stage is not None:
            if st.episode is None:
                st.episode_t = t
            if st.episode != "attack":
                self._judge(v, est, st, t, started)
            if st.episode == "mismatch" and out.flag in (1, 3):
                st.suppressed_s += dt
        # while an episode waits for the echo the correction goes on (the attack is not ruled
        # out, and an attack that began after the last echo is corrected from its first
        # sample); only its alert waits
        est.withheld = WITHHELD if st.verdict_t is not None or st.episode == "mismatch" else None

    def _judge(self, v: VehicleState, est, st: _State, t: float, started: Optional[float]) -> None:
        t_ev = st.episode_t
        t0 = t_ev - self.lookback
        if started is not None:
            t0 = max(t0, started)
        how = self.echo_stage.coverage(v, t0, t_ev, self.gap, since=t_ev - self.covered)
        prev = st.episode
        if how == "pending" and t - t_ev > self.wait:
            how = "uncovered"  # the echo stopped coming
        if how == "tampered":
            st.episode = "attack"
        elif how == "uncovered":
            # before a verdict: the model's, as without the echo.  Once the verdict stands the
            # model is known wrong, so its evidence alone is no attack (the echo's is); and a
            # mismatch episode stays one (its window was covered) unless the echo shows tampering
            if prev in (None, "pending"):
                st.episodes["uncovered"] += 1
                st.episode = "mismatch" if st.verdict_t is not None else "attack"
                return
        elif how == "pending":
            if prev is None:
                st.episode = "pending"
            return
        elif prev != "mismatch":  # clean
            st.episode = "mismatch"
            st.episodes["mismatch"] += 1
            if st.verdict_t is None:
                self._verdict(v, st, t, t0, t_ev)
            return
        if st.episode == "attack" and prev != "attack":
            st.episodes["attack"] += 1

    def _verdict(self, v: VehicleState, st: _State, t: float, t0: float, t_ev: float) -> None:
        st.verdict_t = t
        st.verdict_model = self._values(v.sysid)
        model = st.verdict_model
        structure = None if model is None else model.get("structure")
        self.guard.event("model_mismatch", "mavguard: MODEL MISMATCH: the vehicle flies the setpoints sent but not "
                         "as modelled; no attack flag or correction on the model", "warning", v, statustext=True,
                         evidence_t=round(t_ev, 4), echo_from=round(t0, 4), structure=structure)

    def describe(self, v: VehicleState, doc: dict) -> None:
        st = self._st.get(v.sysid)
        if st is None or self.echo_stage is None:
            return
        doc["model_mismatch"] = {
            "standing": st.verdict_t is not None, "since_t": None if st.verdict_t is None else round(st.verdict_t, 4),
            "episode": st.episode, "episodes": dict(st.episodes), "suppressed_s": round(st.suppressed_s, 3),
            "cleared": st.cleared}
