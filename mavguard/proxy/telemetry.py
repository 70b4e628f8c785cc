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
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

from mavguard.protocol.build import command_long, request_data_stream, set_message_interval
from mavguard.protocol.globalpos import GlobalPositionInt, GpsGlobalOrigin, HomePosition
from mavguard.protocol.messages import Attitude, LocalPositionNed

from .autopilot import AUTOPILOT_ARDUPILOT
from .guard import VEHICLE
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

    def describe(self, v: VehicleState, doc: dict) -> None:
        doc["rate_requests"] = self._state(v).count
        doc["origin_requests"] = self._state(v).geo_count

    def messages(self) -> list[int]:
        return [MSG_LOCAL_POSITION_NED] + ([MSG_ATTITUDE] if self.use_attitude else [])

    def _ask(self, v: VehicleState, now: float, why: str) -> None:
        g = self.guard
        comp = v.compid if v.compid is not None else 1
        if v.autopilot == AUTOPILOT_ARDUPILOT:
            hz = max(1, int(round(self.rate)))
            streams = [STREAM_POSITION] + ([STREAM_EXTRA1] if self.use_attitude else [])
            for sid in streams:
                g.send(VEHICLE, request_data_stream(v.sysid, comp, sid, hz, True))
            how = f"REQUEST_DATA_STREAM {streams} at {hz} Hz"
        else:
            iv = int(round(1e6 / self.rate))
            for mid in self.messages():
                g.send(VEHICLE, set_message_interval(v.sysid, comp, mid, iv))
            how = f"SET_MESSAGE_INTERVAL {self.messages()} every {iv} us"
        st = self._state(v)
        st.at = now
        st.count += 1
        g.log({"event": "rate_request", "sysid": v.sysid, "autopilot": v.name, "why": why, "how": how,
               "requests": st.count})

    def heartbeat(self, v: VehicleState, msg, wall: float) -> None:
        st = self._state(v)
        if self.request and st.at is None:
            self._ask(v, wall, "first heartbeat" if st.count == 0 else "after reboot")

    def command_ack(self, v: VehicleState, msg, wall: float) -> None:
        if msg.command == MAV_CMD_SET_MESSAGE_INTERVAL and msg.result != MAV_RESULT_ACCEPTED:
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
