"""Params: read the parameters the vehicle model needs from the vehicle, and follow them.

On the first HEARTBEAT of a vehicle's autopilot (and on the first one after a reboot)
this stage asks for every parameter ``vehicle_params`` names for that autopilot, one
PARAM_REQUEST_READ by name each (param_index -1), through ``Guard.send``.  A name not
answered is asked again every ``retry_interval`` wall seconds, at most ``tries`` times;
the read ends when every name was answered or after ``timeout`` wall seconds.  Names
still unanswered then are reported once (a warning event, and a STATUSTEXT): the keys
they feed keep the configuration's value, or the built-in default.

Every PARAM_VALUE of the vehicle's autopilot is followed, solicited or not (a GCS's
PARAM_SET is answered with one; the guard forwards it to the GCS like any frame, and
reads it on the way): when it changes the model, the detect stage's estimator for that
vehicle is rebuilt (``Estimators.set_model``), at most once per batch of events; while
that estimator is busy with an attack it is deferred until it is idle.

Precedence, per [vehicle] key: a key set in the configuration file (``GuardConfig.explicit``)
> the vehicle's value > the built-in default.  The structure: the file's, else (``auto``)
the one the HEARTBEAT's autopilot implies.  ``[vehicle] params = false``: no request,
PARAM_VALUE ignored; the file and the defaults only.

A replay runs this stage with ``request=False`` on the recorded frames: it sends
nothing and reads the PARAM_VALUEs the live guard read.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Optional

from mavguard import vehicle_params as vp
from mavguard.config import ConfigError, GuardConfig

from .guard import VEHICLE
from .vehicle import VehicleState

__all__ = ["ParamsStage", "config_model", "model_values_of", "resolve", "MODEL_DOC_KEYS"]

#: the [vehicle] keys the model document lists (the vehicle's, and the identified lag)
MODEL_DOC_KEYS = vp.MODEL_KEYS + ("lag_wn", "lag_zeta")


def _plain(x):
    """JSON-safe: non-finite numbers (an unlimited vel_max) become None."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, (list, tuple)):
        return [_plain(c) for c in x]
    return x


def _static_source(cfg: GuardConfig, key: str) -> str:
    return "config" if cfg.is_explicit("vehicle", key) else "default"


def config_model(cfg: GuardConfig) -> dict:
    """The model as the configuration alone gives it: structure and each value with its
    source ("config" or "default"), and whether the vehicle will be asked (``params``)."""
    v = cfg.vehicle
    doc = {"structure": {"value": v.structure, "source": _static_source(cfg, "structure")}}
    for k in MODEL_DOC_KEYS:
        doc[k] = {"value": _plain(getattr(v, k)), "source": _static_source(cfg, k)}
    doc["params"] = v.params
    return doc


def model_values_of(cfg: GuardConfig, mav_autopilot: Optional[int] = None) -> dict:
    """The [vehicle] values a configuration puts in force (the structure resolved): what
    ``Estimators.set_model`` receives, and its ``base_model``."""
    return {"structure": cfg.resolved_structure(mav_autopilot), **{k: getattr(cfg.vehicle, k) for k in MODEL_DOC_KEYS}}


def resolve(cfg: GuardConfig, autopilot: Optional[str], mav_autopilot: Optional[int],
            reported: dict) -> tuple[dict, dict]:
    """(the vehicle's values to apply, the source of every model key).

    ``autopilot``: "px4" | "ardupilot" | None (no table: nothing to derive);
    ``reported``: parameter name -> value.  The first dict holds only what comes from
    the vehicle and is not overridden by the file (plus the structure, when "auto");
    sources are "vehicle:NAME,NAME..." (the parameters a value is derived from),
    "vehicle:HEARTBEAT" (the structure), "config" or "default"."""
    values, sources = {}, {}
    derived = vp.model_values(autopilot, reported) if autopilot in vp.TABLES else {}
    names = vp.sources(autopilot) if autopilot in vp.TABLES else {}
    if cfg.vehicle.structure != "auto":  # (a file that says "auto" asks the vehicle too)
        sources["structure"] = _static_source(cfg, "structure")
    elif mav_autopilot is None:
        sources["structure"] = "default"
    else:
        s = cfg.resolved_structure(mav_autopilot)
        # the autopilot's structure beyond Eq. 5 once the vehicle reports its velocity
        # loop (its I gains: every PX4 and ArduCopter has them); a vehicle that reports
        # only Eq. 5's gains, whatever its HEARTBEAT, is modelled by Eq. 5
        if s != "paper" and "ki" not in derived and not cfg.is_explicit("vehicle", "ki"):
            values["structure"] = "paper"
            sources["structure"] = "vehicle:HEARTBEAT (no velocity-loop parameters reported)"
        else:
            values["structure"] = s
            sources["structure"] = "vehicle:HEARTBEAT" + (",".join([""] + list(names.get("ki", ()))) if "ki" in derived else "")
    for k in MODEL_DOC_KEYS:
        if cfg.is_explicit("vehicle", k):
            sources[k] = "config"
        elif k in derived:
            values[k] = derived[k]
            sources[k] = "vehicle:" + ",".join(names[k])
        else:
            sources[k] = "default"
    return values, sources


def _param_id(pid) -> str:
    if isinstance(pid, (bytes, bytearray)):  # a reader that decoded the raw char[16]
        pid = bytes(pid).split(b"\x00", 1)[0].decode("utf-8", errors="replace")
    return pid


@dataclass
class _Read:
    autopilot: Optional[str] = None  # "px4" | "ardupilot" | None (no table)
    mav_autopilot: Optional[int] = None
    reported: dict = field(default_factory=dict)  # name -> value (every PARAM_VALUE of a needed name)
    tries: dict = field(default_factory=dict)  # name -> requests sent, for the names not answered
    asked_at: dict = field(default_factory=dict)  # name -> guard clock of its last request
    started: Optional[float] = None  # guard clock the current read began (None: no read running)
    state: str = "idle"  # idle | reading | done | timeout | off
    reads: int = 0
    requests: int = 0
    answers: int = 0
    unanswered: tuple = ()
    warned: Optional[tuple] = None  # the unanswered set last warned about
    reread: bool = True  # read at the next HEARTBEAT (first one, or after a reboot)
    dirty: bool = False
    scheduled: bool = False
    rejected: dict = field(default_factory=dict)  # key -> why the vehicle's value was not used
    in_force: Optional[dict] = None  # the [vehicle] values handed to the detect stage last
    withheld_said: bool = False  # the "compensation off on this controller" warning was given


class ParamsStage:
    def __init__(self, cfg: GuardConfig, estimators, request: bool = True, retry_interval: float = 0.5,
                 tries: int = 5, timeout: float = 5.0):
        self.cfg = cfg
        self.estimators = estimators  # detect.Estimators
        self.enabled = bool(cfg.vehicle.params)
        self.request = request and self.enabled
        self.replay = not request  # a replay's pass: it sends nothing, and applies each value at once
        self.retry_interval = float(retry_interval)
        self.tries = int(tries)
        self.timeout = float(timeout)
        self.guard = None
        self._reads: dict[int, _Read] = {}
        self._names = {ap: frozenset(vp.names(ap)) for ap in vp.TABLES}

    def attach(self, guard) -> None:
        self.guard = guard

    def _read(self, v: VehicleState) -> _Read:
        r = self._reads.get(v.sysid)
        if r is None:
            r = self._reads[v.sysid] = _Read(state="idle" if self.enabled else "off")
        return r

    # -- hooks ----------------------------------------------------------------------------
    def heartbeat(self, v: VehicleState, msg, wall: float) -> None:
        r = self._read(v)
        now = self.guard.clock()
        if r.mav_autopilot != msg.autopilot:  # the first HEARTBEAT (or another autopilot)
            r.mav_autopilot = msg.autopilot
            name = vp.autopilot_name(msg.autopilot)
            r.autopilot = name if name in vp.TABLES else None
            r.reported = {}
            r.reread = True
            self._changed(v, r)  # the structure is known now
        if self.enabled and r.reread:
            r.reread = False
            self._start(v, r, now)
        self._check(v, r, now)

    def reboot(self, v: VehicleState) -> None:
        # the autopilot restarted: its parameters may have been changed and saved meanwhile
        self._read(v).reread = True

    def param_value(self, v: VehicleState, msg, wall: float) -> None:
        if not self.enabled:
            return
        r = self._read(v)
        if r.autopilot is None:
            return
        name = _param_id(msg.param_id)
        if name not in self._names[r.autopilot]:
            return
        value = vp.param_float(r.autopilot, msg.param_value, msg.param_type)
        r.answers += 1
        r.tries.pop(name, None)
        r.asked_at.pop(name, None)
        if r.reported.get(name) != value:
            r.reported[name] = value
            self._changed(v, r)
        if r.state == "reading" and not r.tries:
            self._finish(v, r, "done")

    def tick(self, now: float) -> None:
        for sysid, r in list(self._reads.items()):
            v = self.guard.vehicles.get(sysid)
            if v is not None:
                self._check(v, r, now)

    def describe(self, v: VehicleState, doc: dict) -> None:
        r = self._read(v)
        doc["model"] = self.model_doc(v.sysid)
        doc["params"] = {"state": r.state, "autopilot": r.autopilot, "reads": r.reads, "requests": r.requests,
                         "answers": r.answers, "received": sorted(r.reported),
                         "unanswered": list(r.unanswered if r.state == "timeout" else sorted(r.tries)),
                         "rejected": dict(r.rejected)}

    # -- the model in force ------------------------------------------------------------------
    def model_doc(self, sysid: int) -> dict:
        """Structure and every model value in force for ``sysid``, each with its source; a
        model waiting for its estimator to be idle is under "pending"."""
        m = self.estimators.model(sysid)
        if m is None:
            return config_model(self.cfg)
        doc = self._doc(*m)
        pend = self.estimators.pending_model(sysid)
        if pend is not None:
            doc["pending"] = self._doc(*pend)
        return doc

    def _doc(self, values: dict, sources: dict) -> dict:
        doc = {"structure": {"value": values.get("structure"), "source": sources.get("structure")}}
        for k in MODEL_DOC_KEYS:
            doc[k] = {"value": _plain(values.get(k)), "source": sources.get(k)}
        doc["params"] = self.enabled
        return doc

    # -- reading ------------------------------------------------------------------------------
    def _start(self, v: VehicleState, r: _Read, now: float) -> None:
        if r.autopilot is None:
            if r.state != "none":
                r.state = "none"
                self.guard.log({"event": "params", "sysid": v.sysid, "autopilot": v.name,
                                "text": "no parameter table for this autopilot: the model is the configuration's"})
            return
        r.reads += 1
        r.state = "reading"
        r.started = now
        r.tries = {n: 0 for n in vp.names(r.autopilot)}
        r.asked_at = {}
        r.unanswered = ()
        for n in list(r.tries):
            self._ask(v, r, n, now)
        self.guard.log({"event": "params_read", "sysid": v.sysid, "autopilot": r.autopilot,
                        "names": len(r.tries), "read": r.reads, "request": self.request})

    def _ask(self, v: VehicleState, r: _Read, name: str, now: float) -> None:
        r.tries[name] += 1
        r.asked_at[name] = now
        if not self.request:
            return  # a replay: the recording holds what the vehicle answered
        from pymavlink.dialects.v20 import ardupilotmega as dialect  # only where the guard sends

        comp = v.compid if v.compid is not None else 1
        msg = dialect.MAVLink_param_request_read_message(v.sysid, comp, name.encode("ascii"), -1)
        self.guard.send(VEHICLE, msg)
        r.requests += 1

    def _check(self, v: VehicleState, r: _Read, now: float) -> None:
        if r.state != "reading":
            return
        if now - r.started >= self.timeout:
            self._finish(v, r, "timeout")
            return
        for n, k in list(r.tries.items()):
            if k < self.tries and now - r.asked_at[n] >= self.retry_interval:
                self._ask(v, r, n, now)
        if all(k >= self.tries and now - r.asked_at[n] >= self.retry_interval for n, k in r.tries.items()):
            self._finish(v, r, "timeout")  # every try of every name went unanswered for retry_interval

    def _finish(self, v: VehicleState, r: _Read, how: str) -> None:
        r.started = None
        if how == "done":
            r.state, r.unanswered = "done", ()
            self.guard.log({"event": "params_done", "sysid": v.sysid, "received": len(r.reported)})
            return
        r.state = "timeout"
        r.unanswered = tuple(sorted(r.tries))
        r.tries, r.asked_at = {}, {}
        if r.warned == r.unanswered:
            return  # said once already
        r.warned = r.unanswered
        gaps = vp.missing(r.autopilot, r.reported)
        keys = sorted(k for k in gaps if not self.cfg.is_explicit("vehicle", k))
        self.guard.event("params_unanswered",
                         f"mavguard: {len(r.unanswered)} vehicle params unanswered; defaults for "
                         f"{', '.join(keys) if keys else 'none'}"[:150],
                         "warning", v, statustext=True, names=list(r.unanswered), keys=keys)

    # -- handing the model over -----------------------------------------------------------------
    def _changed(self, v: VehicleState, r: _Read) -> None:
        """Apply once the batch of events is handled (a burst of PARAM_VALUEs: one rebuild)."""
        r.dirty = True
        if self.replay:
            # a replay applies at once: its reader's batches (4,096 events, or one record)
            # must not move the moment the model takes effect (it moved 1.8 s of vehicle time)
            self._apply(v.sysid)
            return
        if not r.scheduled:
            r.scheduled = True
            sysid = v.sysid
            self.guard.after_batch(lambda: self._apply(sysid))

    def _apply(self, sysid: int) -> None:
        r = self._reads.get(sysid)
        v = self.guard.vehicles.get(sysid)
        if r is None or v is None:
            return
        r.scheduled = False
        if not r.dirty:
            return
        r.dirty = False
        values, sources = resolve(self.cfg, r.autopilot, r.mav_autopilot, r.reported if self.enabled else {})
        values, sources = self._usable(v, r, values, sources)
        model_cfg = self.cfg.with_vehicle(values)
        vehicle = model_values_of(model_cfg, r.mav_autopilot)
        if vehicle == r.in_force:
            return
        r.in_force = vehicle
        fields_ = {k: {"value": _plain(vehicle[k]), "source": sources[k]} for k in sources}

        def report(how: str) -> None:
            self._report(v, r, vehicle, fields_, model_cfg, how)

        how = self.estimators.set_model(sysid, vehicle, sources, done=report)
        report(how)

    def _report(self, v: VehicleState, r: _Read, vehicle: dict, fields_: dict, model_cfg: GuardConfig,
                how: str) -> None:
        """What became of a model handed to the detect stage: at once, or when it took
        effect after waiting for an idle estimator or for its build."""
        if how == "unchanged":
            return
        if how == "building":
            self.guard.log({"event": "model_building", "sysid": v.sysid, "structure": vehicle["structure"]})
            return
        if how == "deferred":
            self.guard.event("model_deferred", "vehicle model change deferred: the estimator is handling an "
                             "attack; it applies when the estimator is idle", "notice", v,
                             structure=vehicle["structure"], model=fields_)
        elif how.startswith("failed"):
            self.guard.event("model_failed", f"mavguard: vehicle model not applied: {how[7:]}"[:150], "warning",
                             v, statustext=True, structure=vehicle["structure"], model=fields_)
        else:
            text = (f"vehicle model: {vehicle['structure']}, "
                    f"{sum(1 for f in fields_.values() if f['source'].startswith('vehicle'))} values from the "
                    f"vehicle")
            if how == "applied after deferral":
                text = ("vehicle model applied (deferred while the estimator handled an attack); "
                        "estimator restarted")
            self.guard.event("model", text, "info" if how != "applied after deferral" else "notice", v,
                             structure=vehicle["structure"], model=fields_, how=how)
            withheld = model_cfg.compensation_withheld()
            if withheld is not None and self.estimators.mode == "compensate" and not r.withheld_said:
                r.withheld_said = True
                self.guard.event("compensation_withheld", f"mavguard: {withheld}"[:150], "warning", v,
                                 statustext=True, structure=vehicle["structure"])

    def _usable(self, v: VehicleState, r: _Read, values: dict, sources: dict) -> tuple[dict, dict]:
        """Drop vehicle values the configuration rejects (a gain of 0, a hover thrust above the
        maximum), once per key and reason."""
        try:
            self.cfg.with_vehicle(values)
            return values, sources
        except ConfigError:
            pass
        ok: dict = {}
        for k, val in values.items():
            try:
                self.cfg.with_vehicle({**ok, k: val})
                ok[k] = val
            except ConfigError as exc:
                sources = {**sources, k: "default" if not self.cfg.is_explicit("vehicle", k) else "config"}
                why = str(exc)
                if r.rejected.get(k) != why:
                    r.rejected[k] = why
                    self.guard.event("vehicle_value_rejected", f"mavguard: vehicle's {k} not used: {why}"[:150],
                                     "warning", v, statustext=True, key=k, error=why)
        return ok, sources
