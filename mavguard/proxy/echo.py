"""Echo: the vehicle's own report of the setpoint it flies, against what the guard sent.

Both autopilots report the target their position controller runs on,
POSITION_TARGET_LOCAL_NED (85): PX4 streams ``vehicle_local_position_setpoint``
(src/modules/mavlink/streams/POSITION_TARGET_LOCAL_NED.hpp), ArduCopter GUIDED its
guided targets (ArduCopter/GCS_Mavlink.cpp ``GCS_MAVLINK_Copter::send_position_target_local_ned``).
The guard knows every setpoint that went to the vehicle: the GCS's as forwarded (after
the guard's own rewrite) and its correction refreshes.  With the telemetry untampered,
an echo that no setpoint the guard sent can explain, beyond the fields' resolution, is
direct evidence that something between the guard and the vehicle changed the setpoint:
model-free, separate from the estimator's flags 0-3 (docs/echo.md).

Per echo (``match``; the rules and the tolerances derived in docs/echo.md): the candidates
are the setpoints that can be in force when the echo was made (each stamped t_f, the
guard's estimate of the vehicle time it was sent at; arrived within ``window`` of it; the
echo reflects the controller's last run before its stamp); each candidate's expected echo
follows the autopilot's rule (``expected_ranges``: PX4 echoes what it controls as given,
ArduPilot its guided target, moved on by its own velocity and acceleration); the echo
matches when some candidate explains every compared field within its resolution
(``tolerance``), is a timing anomaly when only a setpoint sent outside the window does
(``timing``), and is otherwise a mismatch with its ``excess`` beyond the tolerance.

What is not judged (``skipped``, by reason): the vehicle not following setpoints (not
armed in OFFBOARD / GUIDED, or a mode change in flight), setpoints stopped (``STOPPED``),
no setpoint known in the window, a target the guard cannot know (ArduPilot's stop after
an invalid setpoint), relative frames (offset and body: their placement carries the
pose's noise).

The stage asks the vehicle for the echo at ``rate`` Hz (SET_MESSAGE_INTERVAL on both
autopilots: ArduCopter puts POSITION_TARGET_LOCAL_NED in no stream group), asks again
after a reboot and when the rate it gets (while following) stays below 90 %, and
takes part in ``rates.RateMerger`` (``merge``), so a GCS's own interval request never
lowers it.  Reports: an ``echo_mismatch`` event (CRITICAL, STATUSTEXT) when evidence
begins, ``echo_match`` when ``clear_after`` echoes in a row match again, ``echo_withdrawn``
when a HEARTBEAT shows the vehicle left its setpoint mode within a second of the evidence's
start (its own mode change), ``echo_timing`` (WARNING) once per episode of timing verdicts;
per vehicle
``echo`` in the summary and ``/guard/status``; one ``/guard/echo`` document per echo
in the MCAP and the live view (``channels.echo``).  ``coverage`` says what the judged echoes
show about a span of vehicle time (tampered, clean, pending, uncovered): the mismatch stage's
evidence that the vehicle flew what the guard sent (proxy/mismatch.py).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Optional

from mavguard.estimation.model import Reference
from mavguard.protocol.build import set_message_interval
from mavguard.protocol.messages import PositionTargetLocalNed

from . import channels
from .alert import echo_text
from .autopilot import AUTOPILOT_ARDUPILOT, LOCAL_PLACEMENT, interpret, reference_holds
from .clock import us_of
from .guard import VEHICLE
from .rates import RateRequest, effective_rate
from .vehicle import RateMeter, VehicleState

__all__ = ["EchoStage", "Candidate", "Verdict", "match", "expected_ranges", "narrow_tau", "tolerance", "MSG_ECHO",
           "F32_EPS", "ARDUPILOT_LOOP", "GLOBAL_HORIZONTAL", "GLOBAL_VERTICAL"]

MSG_ECHO = PositionTargetLocalNed.MSG_ID  # 85
MAV_FRAME_LOCAL_NED = 1
POS_BITS, VEL_BITS, ACC_BITS, YAW_BIT = 0x007, 0x038, 0x1C0, 0x400

#: float32's unit roundoff, 2^-24: one rounding moves a value by at most this fraction of it
F32_EPS = 2.0 ** -24
#: ArduCopter's main loop period (400 Hz, ``copter.scheduler`` SCHED_LOOP_RATE): the guided
#: target moves on once per loop; the float rounding of its velocity accumulates per loop
ARDUPILOT_LOOP = 0.0025
#: a global setpoint's local position as the guard computes it against the vehicle's own
#: (docs/proxy.md, "The conversion and its error"; docs/echo.md): the origin's quantisation
#: when the guard reconstructs it (half of 1e-7 deg, <= 0.56 cm), a rewritten lat / lon rounded
#: to 1e-7 deg (<= 0.56 cm), float32 at 5 km (0.3 mm); vertically the origin's 1 mm and a
#: rewritten altitude aimed at the middle of ArduPilot's cm (<= 0.5 cm)
GLOBAL_HORIZONTAL = 0.0056 + 0.0056 + 0.0003
GLOBAL_VERTICAL = 0.001 + 0.005 + 0.0001
#: time_boot_ms is truncated: the echo was made up to 1 ms after its stamp
STAMP = 0.001
#: vehicle s without a setpoint sent after which an echo is not judged (a stream the vehicle
#: may have given up: PX4's COM_OF_LOSS_T is 1 s by default, and its HEARTBEAT, which says so,
#: comes at 1 Hz; an offboard stream runs at 2 Hz or more).  Not for a target the vehicle holds
#: without a stream (an ArduPilot goto: ``autopilot.reference_holds``)
STOPPED = 0.5
#: vehicle s: evidence that began at most this long before a HEARTBEAT showing the vehicle out
#: of its setpoint mode is the mode change's (one HEARTBEAT period of PX4 and ArduPilot, 1 s,
#: plus the downlink's and the echo period's share)
WITHDRAW_WITHIN = 1.2


@dataclass(frozen=True, slots=True)
class Candidate:
    """One setpoint that went to the vehicle: the guard's vehicle-time estimate of when it was
    sent, the local reference the vehicle makes of it (None: a target the guard cannot know),
    whether it came in a global frame, and its source ("gcs" or "refresh")."""

    t: float
    ref: object  # estimation.model.Reference or None
    is_global: bool = False
    source: str = "gcs"
    relative: bool = False


@dataclass
class Verdict:
    """One echo judged: ``status`` "match", "mismatch", "timing" (it matches a setpoint the
    guard sent, outside the window: delivered late or early, not changed) or "skipped"
    (``reason``)."""

    t: float
    status: str
    reason: str = ""
    candidates: int = 0
    excess: Optional[float] = None  # of the best candidate: beyond the tolerance [SI]
    field: Optional[str] = None  # which field it was in
    matched_t: Optional[float] = None  # the matching candidate's send time (vehicle s)
    delay: Optional[float] = None  # t_e - matched_t (the newest candidate that explains the echo)


def tolerance(x: float, e: float, rel: float) -> float:
    """The resolution of a float32 field: ``rel`` roundings of the larger magnitude."""
    return rel * F32_EPS * max(abs(x), abs(e))


def _quad_range(p0: float, v0: float, a0: float, lo: float, hi: float) -> tuple[float, float]:
    """min and max of p0 + v0 tau + a0 tau^2 / 2 over tau in [lo, hi]."""
    vals = [p0 + v0 * lo + 0.5 * a0 * lo * lo, p0 + v0 * hi + 0.5 * a0 * hi * hi]
    if a0 != 0.0:
        ts = -v0 / a0
        if lo < ts < hi:
            vals.append(p0 + v0 * ts + 0.5 * a0 * ts * ts)
    return min(vals), max(vals)


def _vec(x):
    return None if x is None else tuple(float(c) for c in x)


def ardupilot_submode(ref) -> Optional[str]:
    """ModeGuided's sub-mode for a reference (GCS_Mavlink.cpp's type_mask rule, as the guard
    interpreted it: absent groups are None)."""
    p, v, a = ref.position is not None, ref.velocity is not None, ref.acceleration is not None
    if p and (v or a):
        return "PosVelAccel"
    if p:
        return "Pos"
    if v:
        return "VelAccel"
    if a:
        return "Accel"
    return None


def px4_velocity_limited(ref, vel_max) -> Optional[object]:
    """The velocity PX4 runs on for a velocity-only setpoint: ``PositionControl::_positionControl``
    with no position part, ``ControlMath::constrainXY`` scales the horizontal feed-forward to
    MPC_XY_VEL_MAX, the vertical is clamped to -MPC_Z_VEL_MAX_UP .. MPC_Z_VEL_MAX_DN.  None when
    the limits are not known or do not bite."""
    if vel_max is None or ref.position is not None or ref.velocity is None:
        return None
    h, up, down = (float(c) for c in vel_max)
    vx, vy, vz = (float(c) for c in ref.velocity)
    n = math.hypot(vx, vy)
    lx, ly, lz = vx, vy, vz
    if math.isfinite(h) and n > h > 0.0:
        lx, ly = vx / n * h, vy / n * h
    if math.isfinite(up) and math.isfinite(down):
        lz = min(max(vz, -up), down)
    if (lx, ly, lz) == (vx, vy, vz):
        return None
    return Reference(None, (lx, ly, lz), ref.acceleration, ref.yaw)


def expected_ranges(cand: Candidate, autopilot: Optional[int], tau: tuple[float, float],
                    px4_roundings: float = 1.0) -> dict:
    """What the vehicle echoes for ``cand`` with tau (time in force) in ``tau``: field name
    -> (lo[3], hi[3], extra tolerance[3], roundings), "mask" -> the type_mask bits that must
    be clear (the groups the echo carries) and "absent" -> those that must be set."""
    ref = cand.ref
    p, v, a = _vec(ref.position), _vec(ref.velocity), _vec(ref.acceleration)
    out: dict = {}
    geo_h = GLOBAL_HORIZONTAL if cand.is_global else 0.0
    geo_v = GLOBAL_VERTICAL if cand.is_global else 0.0
    geo = (geo_h, geo_h, geo_v)
    if autopilot == AUTOPILOT_ARDUPILOT:
        sub = ardupilot_submode(ref)
        zero = (0.0, 0.0, 0.0)
        v0 = v if v is not None else zero
        a0 = a if a is not None else zero
        lo, hi = tau
        # the cm round trip: x * 100 (float32), .tofloat() * 0.01f (float32): two roundings
        # and 0.01f's own error (0.13 of one): 3 roundings of the value
        rel = 3.0
        # the target's float32 velocity rounded once per loop while it moves on
        loops = math.ceil(hi / ARDUPILOT_LOOP) if hi > 0 else 0
        if sub == "Pos":
            out["position"] = (p, p, tuple(geo[i] for i in range(3)), rel)
            out["mask"] = POS_BITS
            out["absent"] = VEL_BITS | ACC_BITS
        elif sub == "PosVelAccel":
            # p(tau) = p0 + v0 tau + a0 tau^2 / 2, v(tau) = v0 + a0 tau   (control.cpp update_pos_vel_accel)
            pr = [_quad_range(p[i], v0[i], a0[i], lo, hi) for i in range(3)]
            vr = [sorted((v0[i] + a0[i] * lo, v0[i] + a0[i] * hi)) for i in range(3)]
            drift_p = tuple(geo[i] + loops * F32_EPS * (abs(v0[i]) + abs(a0[i]) * hi) * hi for i in range(3))
            drift_v = tuple(loops * F32_EPS * (abs(v0[i]) + abs(a0[i]) * hi) for i in range(3))
            out["position"] = (tuple(r[0] for r in pr), tuple(r[1] for r in pr), drift_p, rel)
            out["velocity"] = (tuple(r[0] for r in vr), tuple(r[1] for r in vr), drift_v, rel)
            out["acceleration"] = (a0, a0, (0.0, 0.0, 0.0), rel)
            out["mask"] = POS_BITS | VEL_BITS | ACC_BITS
        elif sub == "VelAccel":
            # v(tau) = v0 + a0 tau   (ModeGuided::velaccel_control_run moves the velocity target on)
            vr = [sorted((v0[i] + a0[i] * lo, v0[i] + a0[i] * hi)) for i in range(3)]
            drift_v = tuple(loops * F32_EPS * (abs(v0[i]) + abs(a0[i]) * hi) for i in range(3))
            out["velocity"] = (tuple(r[0] for r in vr), tuple(r[1] for r in vr), drift_v, rel)
            out["acceleration"] = (a0, a0, (0.0, 0.0, 0.0), rel)
            out["mask"] = VEL_BITS | ACC_BITS
            out["absent"] = POS_BITS
        elif sub == "Accel":
            out["acceleration"] = (a0, a0, (0.0, 0.0, 0.0), rel)
            out["mask"] = ACC_BITS
            out["absent"] = POS_BITS | VEL_BITS
        return out
    # PX4 (and any other autopilot): PositionControl's _pos_sp is the setpoint as given
    # (float32, copied); _vel_sp and _acc_sp are controller outputs unless nothing of a
    # lower order is controlled.  One rounding: a global setpoint's local value is a double here
    # (four for a velocity PX4 limited: hypot, divide, multiply, and the limit's own float).
    rel = px4_roundings
    if p is not None:
        out["position"] = (p, p, geo, rel)
        out["mask"] = POS_BITS
    elif v is not None:
        out["velocity"] = (v, v, (0.0, 0.0, 0.0), rel)
        out["mask"] = VEL_BITS
        out["absent"] = POS_BITS  # _pos_sp NaN: not controlled
    elif a is not None:
        out["acceleration"] = (a, a, (0.0, 0.0, 0.0), rel)
        out["mask"] = ACC_BITS
        out["absent"] = POS_BITS | VEL_BITS  # _vel_sp NaN too: no velocity loop
    if ref.yaw is not None and math.isfinite(ref.yaw):
        out["yaw"] = ((ref.yaw,), (ref.yaw,), (0.0,), rel)
    return out


def narrow_tau(echo, cand: Candidate, tau: tuple[float, float]) -> Optional[tuple[float, float]]:
    """ArduCopter's moving target: v(tau) = v0 + a0 tau pins the time in force wherever a0 is
    not 0, so the echoed velocity narrows ``tau`` to the times at which it matches (each
    axis within its resolution); None when no time in ``tau`` explains it.  The position
    is then checked over the narrowed range only: one tau must explain every field."""
    ref = cand.ref
    zero = (0.0, 0.0, 0.0)
    v0 = _vec(ref.velocity) or zero
    a0 = _vec(ref.acceleration) or zero
    lo, hi = tau
    loops = math.ceil(hi / ARDUPILOT_LOOP) if hi > 0 else 0
    for i, attr in enumerate(("vx", "vy", "vz")):
        a = a0[i]
        if a == 0.0:
            continue
        e = getattr(echo, attr)
        if not math.isfinite(e):
            return None
        big = max(abs(v0[i] + a * lo), abs(v0[i] + a * hi))
        tol = tolerance(big, e, 3.0) + loops * F32_EPS * (abs(v0[i]) + abs(a) * hi)
        # |v0 + a tau - e| <= tol   =>   tau in [(e - tol - v0) / a, (e + tol - v0) / a]
        t1, t2 = (e - tol - v0[i]) / a, (e + tol - v0[i]) / a
        if t1 > t2:
            t1, t2 = t2, t1
        lo, hi = max(lo, t1), min(hi, t2)
        if lo > hi:
            return None
    return lo, hi


_FIELDS = {"position": ("x", "y", "z"), "velocity": ("vx", "vy", "vz"), "acceleration": ("afx", "afy", "afz"),
           "yaw": ("yaw",)}


def _excess(echo, exp: dict) -> tuple[float, Optional[str]]:
    """The largest amount by which an echo field falls outside its expected range (0: none)."""
    need, absent = exp.get("mask", 0), exp.get("absent", 0)
    if echo.type_mask & need or echo.type_mask & absent != absent:
        return math.inf, "type_mask"
    worst, where = 0.0, None
    for name, spec in exp.items():
        if name in ("mask", "absent"):
            continue
        lo, hi, extra, rel = spec
        for i, attr in enumerate(_FIELDS[name]):
            e = getattr(echo, attr)
            if not math.isfinite(e):
                return math.inf, name
            if name == "yaw":
                d = abs(math.remainder(e - lo[i], 2 * math.pi))
                d -= tolerance(lo[i], e, rel)
            else:
                tol = tolerance(lo[i] if abs(lo[i]) > abs(hi[i]) else hi[i], e, rel) + extra[i]
                d = max(lo[i] - e, e - hi[i]) - tol
            if d > worst:
                worst, where = d, name
    return worst, where


def match(echo, history, autopilot: Optional[int], window: float, period: float,
          slack: float = 0.002, vel_max=None) -> Verdict:
    """Judge one echo (a decoded POSITION_TARGET_LOCAL_NED) against ``history``: the
    ``Candidate``s sent to the vehicle, oldest first.  ``window``: the bound on the round
    trip (vehicle s); ``period``: the autopilot's controller period; ``slack``: the guard's
    vehicle-clock extrapolation error; ``vel_max``: the vehicle's velocity limits (horizontal,
    up, down) when known (a PX4 velocity-only setpoint beyond them is flown limited).  See the
    module docstring."""
    t_e = echo.time_boot_ms / 1000.0
    if echo.coordinate_frame != MAV_FRAME_LOCAL_NED:
        return Verdict(t_e, "skipped", "echo frame not LOCAL_NED")
    t_hi = t_e + STAMP + slack  # a setpoint sent (as the guard estimates it) after this cannot be in force
    t_sure = t_e - period - window  # a setpoint sent before this has certainly arrived
    start = None
    for i in range(len(history) - 1, -1, -1):
        if history[i].t <= t_sure:
            start = i
            break
    if start is None:
        return Verdict(t_e, "skipped", "no setpoint known before the window")
    cands = [c for c in list(history)[start:] if c.t <= t_hi]
    newest = cands[-1]
    if (t_e - newest.t > STOPPED and newest.ref is not None
            and not reference_holds(autopilot, newest.ref)):
        # the guard has sent nothing for a while: the vehicle may have left the stream
        # (PX4's offboard loss after COM_OF_LOSS_T, ArduCopter's GUID_TIMEOUT) before its
        # HEARTBEAT says so
        return Verdict(t_e, "skipped", "setpoints stopped", len(cands))
    if any(c.ref is None for c in cands):
        return Verdict(t_e, "skipped", "a target the guard cannot know", len(cands))
    if any(c.relative for c in cands):
        return Verdict(t_e, "skipped", "relative frame", len(cands))
    best_ex, best_field, compared = None, None, False
    for c in reversed(cands):  # the newest first: a match reports the shortest delay that explains it
        # tau: from its arrival (t_f .. t_f + window) to the controller's run (t_e - period .. t_e + 1 ms)
        tau = (max(0.0, t_e - period - c.t - window), max(0.0, t_e + STAMP + slack - c.t))
        got = _explains(echo, c, autopilot, tau, vel_max)
        if got is None:  # nothing the echo would show (an empty setpoint)
            continue
        compared = True
        ex, where = got
        if ex <= 0.0:
            return Verdict(t_e, "match", "", len(cands), 0.0, None, c.t, t_e - c.t)
        if best_field is None or (best_ex is None and not math.isinf(ex)) or (best_ex is not None and ex < best_ex):
            best_ex, best_field = (None if math.isinf(ex) else ex), where
    if not compared:
        return Verdict(t_e, "skipped", "no comparable field", len(cands))
    # a setpoint the guard did send, but outside the window: a timing anomaly, not a changed
    # value.  Older (delay > window): the vehicle or the link held it (a stalled process, a
    # congested radio, a delay attack); newer (delay < 0): the vehicle's clock runs behind the
    # guard's estimate of it (an overloaded simulator stepping in bursts)
    h = list(history)
    outside = [c for c in reversed(h[:start])] + [c for c in h[start:] if c.t > t_hi]
    for c in outside:
        if c.ref is None or c.relative:
            continue
        got = _explains(echo, c, autopilot, (0.0, max(0.0, abs(t_e - c.t) + window + STAMP + slack)), vel_max)
        if got is not None and got[0] <= 0.0:
            return Verdict(t_e, "timing", "", len(cands), best_ex, best_field, c.t, t_e - c.t)
    return Verdict(t_e, "mismatch", "", len(cands), best_ex, best_field)


def _explains(echo, c: Candidate, autopilot: Optional[int], tau: tuple[float, float],
              vel_max) -> Optional[tuple[float, Optional[str]]]:
    """(excess, field) of ``echo`` against candidate ``c`` in force for tau in ``tau``; None when
    the candidate has nothing the echo shows."""
    exp = expected_ranges(c, autopilot, tau)
    if (autopilot == AUTOPILOT_ARDUPILOT and "velocity" in exp and c.ref is not None
            and not echo.type_mask & VEL_BITS):
        narrowed = narrow_tau(echo, c, tau)
        if narrowed is not None:
            exp = expected_ranges(c, autopilot, narrowed)
    if not any(k in exp for k in _FIELDS):
        return None
    ex, where = _excess(echo, exp)
    if ex > 0.0 and autopilot != AUTOPILOT_ARDUPILOT:
        limited = px4_velocity_limited(c.ref, vel_max)
        if limited is not None:
            lim = Candidate(c.t, limited, c.is_global, c.source, c.relative)
            ex2, where2 = _excess(echo, expected_ranges(lim, autopilot, tau, px4_roundings=4.0))
            if ex2 < ex:
                ex, where = ex2, where2
    return ex, where


@dataclass
class _State:
    history: deque = field(default_factory=lambda: deque(maxlen=1024))
    asked_at: Optional[float] = None
    asks: int = 0
    gcs_interval: Optional[float] = None  # the GCS's SET_MESSAGE_INTERVAL for the echo (us)
    gcs_requests: int = 0
    gcs_rewritten: int = 0
    gcs_refused: int = 0
    meter: RateMeter = field(default_factory=RateMeter)
    last_global: bool = False  # the GCS's last setpoint was global (its refreshes are too)
    last_relative: bool = False
    echoes: int = 0
    counts: dict = field(default_factory=lambda: {"match": 0, "mismatch": 0, "timing": 0, "skipped": 0})
    timing_episode: bool = False
    skipped: dict = field(default_factory=dict)
    evidence: bool = False
    run: int = 0  # matches in a row since the last mismatch
    first_mismatch_t: Optional[float] = None
    last_mismatch_t: Optional[float] = None
    max_excess: float = 0.0
    delays: deque = field(default_factory=lambda: deque(maxlen=2048))
    last_t: Optional[float] = None
    timing_delay_max: float = 0.0  # the largest |delay| of a "timing" echo (signed)
    episode_t: Optional[float] = None  # echo stamp at which the standing evidence began
    withdrawn: int = 0  # evidence episodes a mode change of the vehicle's own explained
    # (stamp, status) of the judged echoes (match / mismatch / timing): ``coverage``
    recent: deque = field(default_factory=lambda: deque(maxlen=512))


class EchoStage:
    def __init__(self, rate: float = 10.0, window: float = 0.1, request: bool = True, clear_after: int = 3,
                 retry_interval: float = 2.0, settle: float = 1.0, recorder=None, live=None, estimators=None):
        if not rate > 0:
            raise ValueError("the echo rate must be positive")
        if not window > 0:
            raise ValueError("the echo window must be positive")
        self.rate = float(rate)
        self.window = float(window)
        self.request = request
        self.clear_after = int(clear_after)
        self.retry_interval = retry_interval
        self.settle = settle
        self.recorder = recorder  # record.RecordStage or None: /guard/echo in the MCAP
        self.live = live  # liveview.LiveViewStage or None: /guard/echo served live
        self.estimators = estimators  # detect.Estimators or None: the vehicle's limits (params stage)
        self.guard = None
        self._st: dict[int, _State] = {}

    def attach(self, guard) -> None:
        self.guard = guard

    def _state(self, v: VehicleState) -> _State:
        st = self._st.get(v.sysid)
        if st is None:
            st = self._st[v.sysid] = _State()
        return st

    # -- the echo's rate ---------------------------------------------------------------------
    def interval_us(self) -> int:
        return int(round(1e6 / self.rate))

    def _ask(self, v: VehicleState, now: float, why: str) -> None:
        st = self._state(v)
        iv = self.interval_us()
        r = None if st.gcs_interval is None else effective_rate(v.autopilot, st.gcs_interval)
        if r is not None and r > self.rate:
            iv = int(round(st.gcs_interval))  # the GCS's, faster
        comp = v.compid if v.compid is not None else 1
        self.guard.send(VEHICLE, set_message_interval(v.sysid, comp, MSG_ECHO, iv))
        st.asked_at = now
        st.asks += 1
        self.guard.log({"event": "echo_rate_request", "sysid": v.sysid, "autopilot": v.name, "why": why,
                        "how": f"SET_MESSAGE_INTERVAL {MSG_ECHO} every {iv} us", "requests": st.asks})

    def heartbeat(self, v: VehicleState, msg, wall: float) -> None:
        st = self._state(v)
        if self.request and st.asked_at is None:
            self._ask(v, wall, "first heartbeat" if st.asks == 0 else "after reboot")
        # A mode the vehicle took itself (an RC switch, a failsafe) shows in its 1 Hz HEARTBEAT
        # only: echoes of the new mode's target before it look like a changed setpoint.  Evidence
        # that began within one HEARTBEAT period (and a margin) before a HEARTBEAT showing the
        # vehicle out of its setpoint mode is withdrawn, and said so; older evidence stands.
        if st.evidence and not v.following and st.episode_t is not None and v.clock.t is not None:
            if v.clock.t - st.episode_t <= WITHDRAW_WITHIN:
                st.evidence = False
                st.withdrawn += 1
                self.guard.event("echo_withdrawn", f"mavguard: echo mismatch since {st.episode_t:.2f} s explained: "
                                 f"the vehicle left its setpoint mode ({v.mode})", "notice", v, statustext=True,
                                 reason="echo", since=st.episode_t, mode=v.mode)

    def reboot(self, v: VehicleState) -> None:
        st = self._state(v)
        st.asked_at = None
        st.gcs_interval = None
        st.history.clear()  # the old stamps are on the old clock
        st.recent.clear()
        st.meter.reset()
        st.last_t = None

    def tick(self, now: float) -> None:
        if not self.request:
            return
        for v in list(self.guard.vehicles.values()):
            st = self._st.get(v.sysid)
            if st is None or st.asked_at is None or v.autopilot is None:
                continue
            if not v.following or now - st.asked_at < max(self.settle, self.retry_interval):
                continue
            r = st.meter.rate()
            if r is None or r < 0.9 * self.rate:
                self._ask(v, now, "no echo" if r is None else f"echo {r:.1f} Hz")

    # rates.RateMerger's interface (``streams``, ``merge``, ``counted``): a GCS's interval
    # request for the echo never lowers it; POSITION_TARGET_LOCAL_NED is in no stream group
    # (PX4 ignores REQUEST_DATA_STREAM; ArduCopter's STREAM_EXTENDED_STATUS has the GLOBAL_INT one)
    def streams(self) -> list:
        return []

    def merge(self, vehicles: list, req: RateRequest):
        if req.kind != "interval" or req.message_id != MSG_ECHO:
            return None
        lower = False
        for v in vehicles:
            st = self._state(v)
            st.gcs_requests += 1
            st.gcs_interval = req.interval_us
            r = effective_rate(v.autopilot, req.interval_us)
            lower = lower or r is None or r < self.rate * (1 - 1e-6)
        return self.interval_us() if lower else None

    def counted(self, vehicles: list, kind: str, req: RateRequest, detail: str) -> None:
        for v in vehicles:
            st = self._state(v)
            if kind == "rewritten":
                st.gcs_rewritten += 1
            else:
                st.gcs_refused += 1

    # -- what went to the vehicle -----------------------------------------------------------
    def _add(self, v: VehicleState, ref, wall: float, is_global: bool, source: str, relative: bool) -> None:
        t = v.clock.now(wall)
        if t is None:
            return  # before the vehicle clock is known: cannot be placed in time
        self._state(v).history.append(Candidate(t, ref, is_global, source, relative))

    def forwarded(self, v: VehicleState, sp, wall: float) -> None:
        """A GCS setpoint as it went to the vehicle (after the guard's rewrite)."""
        ref, why = sp.sent_interpretation(v.autopilot)
        if ref is None and why.endswith("(rejected)"):
            return  # PX4 keeps its previous setpoint: nothing new in force
        it = sp.interpreted(v.autopilot)
        placement = it.placement
        is_global = placement is not None and placement.is_global
        relative = placement is not None and not is_global and placement is not LOCAL_PLACEMENT
        st = self._state(v)
        st.last_global, st.last_relative = is_global, relative
        self._add(v, ref, wall, is_global, "gcs", relative)

    def guard_setpoint(self, v: VehicleState, msg, wall: float) -> None:
        """A correction refresh the guard sent, in the GCS's last form: read in the guard's
        context when it was sent (a global frame needs the origin), as the detect stage does.
        (Given as its local equivalent, it keeps the GCS setpoint's global tolerance.)"""
        it = interpret(msg, v.autopilot, self.guard.context(v, wall))
        if it.ref is None and it.why.endswith("(rejected)"):
            return
        st = self._state(v)
        placement = it.placement
        is_global = (placement is not None and placement.is_global) or st.last_global
        relative = placement is not None and not placement.is_global and placement is not LOCAL_PLACEMENT
        self._add(v, it.ref, wall, is_global, "refresh", relative or st.last_relative)

    # -- the echo ---------------------------------------------------------------------------
    def _vel_max(self, v: VehicleState):
        """The velocity limits in force for ``v`` (the params stage's model: MPC_XY_VEL_MAX,
        MPC_Z_VEL_MAX_UP / _DN from the vehicle), None before the vehicle gave them."""
        model = None if self.estimators is None else self.estimators.model(v.sysid)
        if model is None:
            return None
        vm = model[0].get("vel_max")
        return None if vm is None or len(vm) != 3 else tuple(vm)

    def period(self, v: VehicleState) -> float:
        """The controller period an echo's target may be older than its stamp: ArduCopter's
        400 Hz loop; PX4 stamps the setpoint with its publication (0; the telemetry's 1 ms
        truncation is in ``match``)."""
        return ARDUPILOT_LOOP if v.autopilot == AUTOPILOT_ARDUPILOT else 0.0

    def echo(self, v: VehicleState, msg, wall: float) -> None:
        st = self._state(v)
        t = msg.time_boot_ms / 1000.0
        if st.last_t is not None and t <= st.last_t:
            return  # a duplicate or an old one
        st.last_t = t
        st.echoes += 1
        st.meter.add(t)
        if not v.following or v.transition is not None:
            verdict = Verdict(t, "skipped", "not following setpoints")
        else:
            verdict = match(msg, st.history, v.autopilot, self.window, self.period(v), vel_max=self._vel_max(v))
        self._judged(v, st, msg, verdict, wall)
        # forget what can no longer be in force (keep the newest certainly-arrived one)
        h = st.history
        cut = t - self.period(v) - self.window - 1.0
        while len(h) > 1 and h[1].t <= cut:
            h.popleft()

    def _judged(self, v: VehicleState, st: _State, msg, vd: Verdict, wall: float) -> None:
        st.counts[vd.status] += 1
        if vd.status != "skipped":
            st.recent.append((vd.t, vd.status))
        if vd.status == "skipped":
            st.skipped[vd.reason] = st.skipped.get(vd.reason, 0) + 1
        elif vd.status == "timing":
            d = vd.delay or 0.0
            if abs(d) > abs(st.timing_delay_max):
                st.timing_delay_max = d
            if not st.timing_episode:
                st.timing_episode = True
                self.guard.event("echo_timing", f"mavguard: the vehicle flies a setpoint sent {d:.2f} s before its "
                                 f"echo, outside the {self.window:g} s window: late delivery, not a change", "warning",
                                 v, statustext=True, reason="echo", delay=d)
        elif vd.status == "match":
            st.timing_episode = False
            if vd.delay is not None:
                st.delays.append(vd.delay)
            st.run += 1
            if st.evidence and st.run >= self.clear_after:
                st.evidence = False
                self.guard.event("echo_match", echo_text(False, None), "notice", v, statustext=True,
                                 reason="echo", matches=st.run)
        else:
            st.run = 0
            st.last_mismatch_t = vd.t
            if vd.excess is not None:
                st.max_excess = max(st.max_excess, vd.excess)
            if st.first_mismatch_t is None:
                st.first_mismatch_t = vd.t
            if not st.evidence:
                st.evidence = True
                st.episode_t = vd.t
                self.guard.event("echo_mismatch", echo_text(True, vd.excess, vd.field), "critical", v,
                                 statustext=True, reason="echo", excess=vd.excess, field=vd.field,
                                 echo_t=vd.t)
        rec, live = self.recorder, self.live
        if (rec is not None and getattr(rec, "mcap", None) is not None) or live is not None:
            doc, t = channels.echo(v, msg, vd, st.evidence)
            t_ns = us_of(wall) * 1000
            if live is not None:  # the same document the MCAP holds, t_vehicle in it
                live._put("/guard/echo", channels.with_time(dict(doc), t), t_ns)
            if rec is not None and getattr(rec, "mcap", None) is not None:
                rec._call(rec.mcap.record, "/guard/echo", doc, t_ns, t)

    def coverage(self, v: VehicleState, t0: float, t1: float, gap: float, since: Optional[float] = None) -> str:
        """What the echoes say about the vehicle time from ``t0`` to ``t1`` and since
        (``mismatch.MismatchStage``): "tampered" (an echo stamped from ``t0 - gap`` on
        mismatched or was a timing verdict, or the evidence stands), "clean" (matched echoes
        from at most ``gap`` after ``since`` (default ``t0``) to at or after ``t1``, none
        further apart than ``gap``), "pending" (clean so far, the newest within ``gap``
        before ``t1``: the next one decides) or "uncovered" (no judged echo stream over the
        span)."""
        st = self._st.get(v.sysid)
        if st is None:
            return "uncovered"
        if st.evidence:
            return "tampered"
        since = t0 if since is None else max(t0, since)
        ts = []
        for t, status in reversed(st.recent):
            if t < t0 - gap:
                break
            if status != "match":
                return "tampered"
            if t >= since - gap:
                ts.append(t)
        if not ts:
            return "uncovered"
        ts.reverse()
        if ts[0] > since + gap:
            return "uncovered"
        for a, b in zip(ts, ts[1:]):
            if b - a > gap:
                return "uncovered"
        if ts[-1] >= t1:
            return "clean"
        return "pending" if t1 - ts[-1] <= gap else "uncovered"

    def describe(self, v: VehicleState, doc: dict) -> None:
        st = self._st.get(v.sysid)
        if st is None:
            return
        d = sorted(st.delays)
        doc["echo"] = {
            "evidence": st.evidence, "rate_hz": self.rate, "measured_hz": st.meter.rate(),
            "requests": st.asks, "echoes": st.echoes, "matched": st.counts["match"],
            "mismatched": st.counts["mismatch"], "timing": st.counts["timing"],
            "timing_delay_max_s": st.timing_delay_max, "skipped": dict(st.skipped),
            "first_mismatch_t": st.first_mismatch_t, "last_mismatch_t": st.last_mismatch_t,
            "withdrawn": st.withdrawn,
            "max_excess": st.max_excess, "window_s": self.window,
            "delay_ms": None if not d else {"p50": round(1000 * d[len(d) // 2], 1),
                                            "max": round(1000 * d[-1], 1)},
            "gcs_rate_requests": st.gcs_requests, "gcs_rate_requests_rewritten": st.gcs_rewritten,
            "gcs_rate_requests_refused": st.gcs_refused,
        }
