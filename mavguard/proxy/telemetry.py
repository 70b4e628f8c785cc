"""Telemetry rate: ask the vehicle for what the estimator needs, check what it gets.

The estimator needs LOCAL_POSITION_NED (and ATTITUDE, with ``telemetry.use_attitude``)
at ``telemetry.rate`` (default 50 Hz) of vehicle time.  On the first HEARTBEAT of a
vehicle (and after a reboot) this stage asks for it, the way the autopilot
understands:

* PX4 (and any autopilot that is not ArduPilot): MAV_CMD_SET_MESSAGE_INTERVAL (511)
  per message, interval 1e6 / rate us;
* ArduPilot: REQUEST_DATA_STREAM for the groups holding them (POSITION for
  LOCAL_POSITION_NED, EXTRA1 for ATTITUDE), at the rate rounded to an integer Hz.

Setpoints in global frames need the vehicle's geodetic origin (``geodesy``): from the
first tick after a vehicle's HEARTBEAT (and after a reboot) this stage asks for
GPS_GLOBAL_ORIGIN and HOME_POSITION (MAV_CMD_REQUEST_MESSAGE, 512) every
``retry_interval`` until the guard has them, at most ``geo_tries`` times, and, from
an autopilot that is not ArduPilot (whose POSITION group carries it),
GLOBAL_POSITION_INT at the telemetry rate, so that a GLOBAL_POSITION_INT and a
LOCAL_POSITION_NED of one instant can anchor the conversion when neither answers.

Then it measures the rate it actually gets (samples per vehicle second over the
last 2 vehicle seconds, as the guard receives them, so drops on the link count).
Below 90 % of the target it asks again (at most every 2 wall seconds, after giving
the vehicle 1 wall second to react); below ``warn_fraction`` of the target (default
50 %) it warns -- STATUSTEXT and log, at most every 10 wall seconds: the noise
thresholds and the estimator's intensities assume the configured rate, and at a
few Hz the attitude lag can no longer be followed.

A ground station asks for rates too, with the same requests, and the autopilot keeps
the last one: ``rates.RateMerger`` (on the GCS link, in front of the forwarding loop)
forwards a GCS request that would lower one of these streams asking for the guard's
rate instead, with ``merge`` deciding; a higher request passes and is remembered here,
so that asking again (after a reboot, or a drop) asks for the higher of the two and
never lowers what the GCS was given.  Counted per vehicle (``describe``), the first
rewrite of a vehicle logged (``gcs_rate_merged``); docs/proxy.md, "Rates".
"""

from __future__ import annotations

from dataclasses import dataclass, field
from collections import deque
from typing import Optional

from mavguard.protocol.build import command_long, request_data_stream, set_message_interval
from mavguard.protocol.globalpos import GlobalPositionInt, GpsGlobalOrigin, HomePosition
from mavguard.protocol.messages import Attitude, LocalPositionNed

from .autopilot import AUTOPILOT_ARDUPILOT
from .guard import VEHICLE
from .rates import STREAM_ALL, RateRequest, effective_rate
from .vehicle import VehicleState

__all__ = ["TelemetryStage", "MSG_LOCAL_POSITION_NED", "MSG_ATTITUDE"]

MSG_LOCAL_POSITION_NED = LocalPositionNed.MSG_ID
MSG_ATTITUDE = Attitude.MSG_ID
STREAM_POSITION = 6
STREAM_EXTRA1 = 10
MAV_RESULT_ACCEPTED = 0
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_CMD_REQUEST_MESSAGE = 512
MSG_GLOBAL_POSITION_INT = GlobalPositionInt.MSG_ID
MSG_GPS_GLOBAL_ORIGIN = GpsGlobalOrigin.MSG_ID
MSG_HOME_POSITION = HomePosition.MSG_ID


@dataclass
class _Requests:
    at: Optional[float] = None  # guard clock of the last request (None: ask at the next chance)
    count: int = 0
    warned_at: float = -1e9
    geo_at: Optional[float] = None  # guard clock of the last origin / home request
    geo_count: int = 0
    # what the GCS asked for (the guard asks for the higher of its need and these):
    gcs_interval: dict = field(default_factory=dict)  # msgid -> SET_MESSAGE_INTERVAL param2 (us)
    gcs_stream: dict = field(default_factory=dict)  # stream id -> REQUEST_DATA_STREAM Hz (0: stopped)
    gcs_requests: int = 0  # GCS rate requests for the guard's streams
    gcs_rewritten: int = 0
    gcs_refused: int = 0  # would have been rewritten, but signed without the guard's key
    gcs_logged: set = field(default_factory=set)  # the notice kinds logged for this vehicle


class TelemetryStage:
    def __init__(self, rate: float, use_attitude: bool = True, request: bool = True,
                 warn_fraction: float = 0.5, retry_interval: float = 2.0, settle: float = 1.0,
                 warn_interval: float = 10.0, geo_tries: int = 5):
        self.rate = float(rate)
        self.use_attitude = use_attitude
        self.request = request
        self.warn_fraction = warn_fraction
        self.retry_interval = retry_interval
        self.settle = settle
        self.warn_interval = warn_interval
        self.geo_tries = geo_tries
        self.guard = None
        self._req: dict[int, _Requests] = {}
        self._notices: deque = deque()  # GCS requests rewritten / refused: logged at the tick

    def attach(self, guard) -> None:
        self.guard = guard

    def _state(self, v: VehicleState) -> _Requests:
        r = self._req.get(v.sysid)
        if r is None:
            r = self._req[v.sysid] = _Requests()
        return r

    def reboot(self, v: VehicleState) -> None:
        st = self._state(v)
        st.at = None  # a rebooted autopilot forgot the rates: ask again
        st.geo_at, st.geo_count = None, 0  # and its EKF may have another origin
        st.gcs_interval.clear()  # and what the GCS had asked for (a GCS that cares asks again)
        st.gcs_stream.clear()

    def describe(self, v: VehicleState, doc: dict) -> None:
        st = self._state(v)
        doc["rate_requests"] = st.count
        doc["origin_requests"] = st.geo_count
        doc["gcs_rate_requests"] = st.gcs_requests
        doc["gcs_rate_requests_rewritten"] = st.gcs_rewritten
        doc["gcs_rate_requests_refused"] = st.gcs_refused

    def messages(self) -> list[int]:
        return [MSG_LOCAL_POSITION_NED] + ([MSG_ATTITUDE] if self.use_attitude else [])

    def streams(self) -> list[int]:
        """ArduPilot's stream groups holding ``messages``."""
        return [STREAM_POSITION] + ([STREAM_EXTRA1] if self.use_attitude else [])

    def interval_us(self) -> int:
        """The interval the guard asks for (SET_MESSAGE_INTERVAL)."""
        return int(round(1e6 / self.rate))

    def stream_hz(self) -> int:
        """The rate the guard asks for (REQUEST_DATA_STREAM: an integer Hz)."""
        return max(1, int(round(self.rate)))

    # -- a GCS's rate requests (rates.RateMerger, on the hot path) ------------------------
    def merge(self, vehicles: list, req: RateRequest):
        """What to ask for instead of the GCS's request ``req`` to ``vehicles`` (those it
        addresses): the interval (us) or the rate (Hz) to put in its place, None to forward
        it as it is.  Remembers what the GCS asked for, so that ``_ask`` never lowers it."""
        if req.kind == "interval":
            mid = req.message_id
            if mid not in self.messages():
                return None
            lower = False
            for v in vehicles:
                st = self._state(v)
                st.gcs_requests += 1
                st.gcs_interval[mid] = req.interval_us
                r = effective_rate(v.autopilot, req.interval_us)
                lower = lower or r is None or r < self.rate * (1 - 1e-6)
            return self.interval_us() if lower else None
        if req.start_stop not in (0, 1):
            return None  # ArduPilot ignores it
        mine = self.streams()
        sids = mine if req.stream_id == STREAM_ALL else [req.stream_id] if req.stream_id in mine else []
        if not sids:
            return None
        hz = req.rate_hz if req.start_stop == 1 else 0
        for v in vehicles:
            st = self._state(v)
            st.gcs_requests += 1
            for sid in sids:
                st.gcs_stream[sid] = hz
                if req.stream_id == STREAM_ALL:
                    # ALL re-initialises every group's messages, their intervals included
                    for mid in self.messages():
                        st.gcs_interval.pop(mid, None)
                else:
                    msgs = {STREAM_POSITION: MSG_LOCAL_POSITION_NED, STREAM_EXTRA1: MSG_ATTITUDE}
                    st.gcs_interval.pop(msgs[sid], None)
        return self.stream_hz() if hz < self.stream_hz() else None

    def counted(self, vehicles: list, kind: str, req: RateRequest, detail: str) -> None:
        """A GCS request ``kind`` ("rewritten" or "refused"): counted now, logged once per
        vehicle and kind at the next tick."""
        for v in vehicles:
            st = self._state(v)
            if kind == "rewritten":
                st.gcs_rewritten += 1
            else:
                st.gcs_refused += 1
            if kind not in st.gcs_logged:
                st.gcs_logged.add(kind)
                self._notices.append((kind, v.sysid, detail))

    def _log_notices(self) -> None:
        g = self.guard
        while self._notices:
            kind, sysid, detail = self._notices.popleft()
            v = g.vehicles.get(sysid) if sysid is not None else None
            if kind == "rewritten":
                g.event("gcs_rate_merged", f"mavguard: a GCS rate request would lower the telemetry the guard "
                        f"needs; forwarded at the guard's rate ({detail}); counted, logged once",
                        "notice", v, detail=detail)
            elif kind == "refused":
                g.event("gcs_rate_not_merged", f"mavguard: a GCS rate request lowers the telemetry the guard "
                        f"needs and cannot be rewritten: {detail}", "warning", v, statustext=True, detail=detail)
            else:
                g.log({"event": "rate_merge_error", "error": detail})

    def _ask(self, v: VehicleState, now: float, why: str) -> None:
        g = self.guard
        comp = v.compid if v.compid is not None else 1
        st = self._state(v)
        if v.autopilot == AUTOPILOT_ARDUPILOT:
            need = self.stream_hz()
            asked = []
            for sid in self.streams():
                hz = max(need, st.gcs_stream.get(sid, 0))  # never below what the GCS asked for
                g.send(VEHICLE, request_data_stream(v.sysid, comp, sid, hz, True))
                asked.append(f"{sid}@{hz}")
            how = (f"REQUEST_DATA_STREAM {self.streams()} at {need} Hz" if all(a.endswith(f"@{need}") for a in asked)
                   else f"REQUEST_DATA_STREAM {', '.join(asked)} Hz")
            # a REQUEST_DATA_STREAM resets its messages' intervals: a faster one the GCS set stays
            for mid, iv in list(st.gcs_interval.items()):
                r = effective_rate(v.autopilot, iv)
                if r is not None and r > need:
                    g.send(VEHICLE, set_message_interval(v.sysid, comp, mid, int(iv)))
                    how += f", SET_MESSAGE_INTERVAL {mid} every {int(iv)} us (the GCS's)"
        else:
            need_iv = self.interval_us()
            asked = []
            for mid in self.messages():
                iv = need_iv
                r = effective_rate(v.autopilot, st.gcs_interval.get(mid, 0.0))
                if r is not None and r > self.rate:
                    iv = int(round(st.gcs_interval[mid]))  # the GCS's, faster
                g.send(VEHICLE, set_message_interval(v.sysid, comp, mid, iv))
                asked.append(f"{mid}@{iv}")
            how = (f"SET_MESSAGE_INTERVAL {self.messages()} every {need_iv} us"
                   if all(a.endswith(f"@{need_iv}") for a in asked) else f"SET_MESSAGE_INTERVAL {', '.join(asked)} us")
        st.at = now
        st.count += 1
        g.log({"event": "rate_request", "sysid": v.sysid, "autopilot": v.name, "why": why, "how": how,
               "requests": st.count})

    def heartbeat(self, v: VehicleState, msg, wall: float) -> None:
        st = self._state(v)
        if self.request and st.at is None:
            self._ask(v, wall, "first heartbeat" if st.count == 0 else "after reboot")

    def command_ack(self, v: VehicleState, msg, wall: float) -> None:
        o = self.guard.opts
        ours = (getattr(msg, "target_system", 0) in (0, o.sysid)
                and getattr(msg, "target_component", 0) in (0, o.compid))  # not the answer to a GCS's
        if msg.command == MAV_CMD_SET_MESSAGE_INTERVAL and msg.result != MAV_RESULT_ACCEPTED and ours:
            self.guard.event("rate_refused", f"mavguard: rate request refused (result {msg.result})",
                             "warning", v, statustext=True, result=msg.result)

    def measured(self, v: VehicleState) -> Optional[float]:
        r = v.rate.rate()
        if r is not None and self.use_attitude:
            ra = v.attitude_rate.rate()
            if ra is not None:
                r = min(r, ra)
        return r

    def _ask_geo(self, v: VehicleState, st: _Requests, now: float) -> None:
        """GPS_GLOBAL_ORIGIN and HOME_POSITION until the guard has them (global setpoints)."""
        geo = self.guard.geo.get(v.sysid)
        have_origin = geo is not None and geo.origin_msg is not None
        have_home = geo is not None and geo.home is not None
        if (have_origin and have_home) or st.geo_count >= self.geo_tries:
            return
        if st.geo_at is not None and now - st.geo_at < self.retry_interval:
            return
        g = self.guard
        comp = v.compid if v.compid is not None else 1
        asked = []
        for mid, have in ((MSG_GPS_GLOBAL_ORIGIN, have_origin), (MSG_HOME_POSITION, have_home)):
            if not have:
                g.send(VEHICLE, command_long(v.sysid, comp, MAV_CMD_REQUEST_MESSAGE, (mid,)))
                asked.append(mid)
        if st.geo_count == 0 and v.autopilot != AUTOPILOT_ARDUPILOT:
            g.send(VEHICLE, set_message_interval(v.sysid, comp, MSG_GLOBAL_POSITION_INT,
                                                 int(round(1e6 / self.rate))))
        st.geo_at = now
        st.geo_count += 1
        g.log({"event": "origin_request", "sysid": v.sysid, "autopilot": v.name, "messages": asked,
               "requests": st.geo_count})

    def tick(self, now: float) -> None:
        g = self.guard
        if self._notices:
            self._log_notices()
        for v in list(g.vehicles.values()):
            if v.autopilot is None:
                continue
            st = self._state(v)
            if self.request:
                self._ask_geo(v, st, now)
            if st.at is None:
                if self.request:
                    self._ask(v, now, "no request yet")
                continue
            r = self.measured(v)
            since = now - st.at
            if since < self.settle:
                continue
            low = r is None or r < 0.9 * self.rate
            if self.request and low and since >= self.retry_interval:
                self._ask(v, now, "no telemetry" if r is None else f"rate {r:.1f} Hz")
            if r is not None and r < self.warn_fraction * self.rate:
                if now - st.warned_at >= self.warn_interval:
                    st.warned_at = now
                    g.event("rate_low", f"mavguard: telemetry {r:.0f} Hz < {self.warn_fraction * self.rate:.0f}"
                            f" Hz: detection unreliable", "warning", v, statustext=True, rate_hz=r,
                            target_hz=self.rate)
