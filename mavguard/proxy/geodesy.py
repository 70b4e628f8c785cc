"""Where a vehicle is, for setpoints that are not absolute local NED: its geodetic anchor and pose.

A SET_POSITION_TARGET_GLOBAL_INT names a latitude, longitude and altitude; the
vehicle flies the point of its local NED frame that its own conversion gives, from
the origin of that frame.  The guard repeats that conversion, each autopilot's own
(docs/proxy.md, "Setpoint forms", derives the error):

* ArduPilot: ``Location::get_vector_from_origin_NEU`` (libraries/AP_Common/Location.cpp):
  north = dlat * LOCATION_SCALING_FACTOR, east = diff_longitude * LOCATION_SCALING_FACTOR *
  longitude_scale((lat + origin.lat) / 2), on the 1e-7 degree integers (a sphere of
  6 378 100 m, flat at the mean latitude); the altitude as ``int32_t(alt * 100)`` cm
  (GCS_Mavlink.cpp truncates), above home (+ home.alt) or absolute, less origin.alt.
* PX4: ``map_projection_project`` (azimuthal equidistant about the local position's
  reference, CONSTANTS_RADIUS_OF_EARTH 6 371 000 m) and the altitudes of
  mavlink_receiver.cpp ``handle_message_set_position_target_global_int``: GLOBAL_INT
  z = ref_alt - alt, GLOBAL_RELATIVE_ALT_INT z = (home.alt - alt) - ref_alt (as the
  source writes it; the two agree while home's altitude is the reference's).

The origin: GPS_GLOBAL_ORIGIN when the vehicle sent it (the very integers the
autopilot keeps: the conversion is then the autopilot's to its float rounding), else
reconstructed from HOME_POSITION (home geodetic and local), else from a
GLOBAL_POSITION_INT and the LOCAL_POSITION_NED of the same time_boot_ms (both the
estimator's, at one instant).  A reconstructed origin carries the anchor's 1e-7
degree quantisation (<= 1.1 cm per axis).  Home's altitude (GLOBAL_RELATIVE_ALT_INT)
comes from HOME_POSITION or from GLOBAL_POSITION_INT (alt - relative_alt).

Offset and body frames are relative to the vehicle's pose when it receives the
setpoint; the guard takes the newest LOCAL_POSITION_NED extrapolated with its velocity
to the setpoint's arrival, and the newest ATTITUDE extrapolated with its rates.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import numpy as np

__all__ = ["LOCATION_SCALING_FACTOR", "PX4_EARTH_RADIUS", "Origin", "VehicleGeo", "Pose",
           "ardupilot_ne", "ardupilot_latlon", "px4_project", "px4_reproject", "rotation"]

#: ArduPilot, AP_Math/location.h: 1e-7 degree -> m (1e-7 * DEG_TO_RAD * RADIUS_OF_EARTH, 6378100 m)
LOCATION_SCALING_FACTOR = 0.011131884502145034
#: PX4, lib/geo/geo.h: CONSTANTS_RADIUS_OF_EARTH
PX4_EARTH_RADIUS = 6371000.0
AUTOPILOT_PX4 = 12  # MAV_AUTOPILOT_PX4 (autopilot.py imports this module)


def _f32(x: float) -> float:
    return float(np.float32(x))


# -- ArduPilot: Location.cpp ---------------------------------------------------------------
def _diff_longitude(lon1: int, lon2: int) -> int:
    d = lon1 - lon2
    if d > 1800000000:
        d -= 3600000000
    elif d < -1800000000:
        d += 3600000000
    return d


def _longitude_scale(lat: int) -> float:
    return max(math.cos(lat * (1.0e-7 * math.pi / 180.0)), 0.01)


def _half(a: int) -> int:
    return int(a / 2)  # C integer division: towards zero


def ardupilot_ne(o_lat: int, o_lon: int, lat: int, lon: int) -> tuple[float, float]:
    """``get_vector_xy_from_origin_NE`` in metres, from the 1e-7 degree integers."""
    n = (lat - o_lat) * LOCATION_SCALING_FACTOR
    e = _diff_longitude(lon, o_lon) * LOCATION_SCALING_FACTOR * _longitude_scale(_half(lat + o_lat))
    return n, e


def ardupilot_latlon(o_lat: int, o_lon: int, n: float, e: float) -> tuple[int, int]:
    """The 1e-7 degree integers whose ``ardupilot_ne`` is (n, e), nearest (<= 0.56 cm per axis)."""
    lat = o_lat + int(round(n / LOCATION_SCALING_FACTOR))
    lon = o_lon + int(round(e / (LOCATION_SCALING_FACTOR * _longitude_scale(_half(lat + o_lat)))))
    if lon > 1800000000:
        lon -= 3600000000
    elif lon < -1800000000:
        lon += 3600000000
    return lat, lon


# -- PX4: lib/geo map projection ------------------------------------------------------------
def px4_project(ref_lat: float, ref_lon: float, lat: float, lon: float) -> tuple[float, float]:
    """``map_projection_project``: (x north, y east) m of (lat, lon) degrees about the reference."""
    r0, r = math.radians(ref_lat), math.radians(lat)
    dl = math.radians(lon) - math.radians(ref_lon)
    sin0, cos0, sin1, cos1 = math.sin(r0), math.cos(r0), math.sin(r), math.cos(r)
    cos_dl = math.cos(dl)
    arg = min(1.0, max(-1.0, sin0 * sin1 + cos0 * cos1 * cos_dl))
    c = math.acos(arg)
    k = c / math.sin(c) if abs(c) > 0 else 1.0
    return (_f32(k * (cos0 * sin1 - sin0 * cos1 * cos_dl) * PX4_EARTH_RADIUS),
            _f32(k * cos1 * math.sin(dl) * PX4_EARTH_RADIUS))


def px4_reproject(ref_lat: float, ref_lon: float, x: float, y: float) -> tuple[float, float]:
    """``map_projection_reproject``: the (lat, lon) degrees of (x, y) m about the reference."""
    xr, yr = x / PX4_EARTH_RADIUS, y / PX4_EARTH_RADIUS
    c = math.hypot(xr, yr)
    if c == 0:
        return ref_lat, ref_lon
    r0, l0 = math.radians(ref_lat), math.radians(ref_lon)
    sc, cc = math.sin(c), math.cos(c)
    lat = math.asin(cc * math.sin(r0) + xr * sc * math.cos(r0) / c)
    lon = l0 + math.atan2(yr * sc, c * math.cos(r0) * cc - xr * math.sin(r0) * sc)
    return math.degrees(lat), math.degrees(lon)


def rotation(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Body (FRD) to NED, ZYX Euler angles (what PX4's Dcmf of the attitude quaternion is)."""
    cr, sr, cp, sp, cy, sy = (math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch),
                              math.cos(yaw), math.sin(yaw))
    return np.array(((cp * cy, sr * sp * cy - cr * sy, cr * sp * cy + sr * sy),
                     (cp * sy, sr * sp * sy + cr * cy, cr * sp * sy - sr * cy),
                     (-sp, sr * cp, cr * cp)))


@dataclass(frozen=True)
class Origin:
    """The local frame's origin: ``lat`` / ``lon`` 1e-7 degree integers for ArduPilot (floats
    in degrees x 1e7 for a reconstructed PX4 reference), ``alt`` AMSL metres, and where it
    came from ("GPS_GLOBAL_ORIGIN", "HOME_POSITION", "GLOBAL_POSITION_INT")."""

    lat: float
    lon: float
    alt: float
    source: str


@dataclass(frozen=True)
class Pose:
    """The vehicle when a setpoint arrived, as the guard knows it (None: not known)."""

    p: Optional[np.ndarray]
    roll: Optional[float] = None
    pitch: Optional[float] = None
    yaw: Optional[float] = None


class VehicleGeo:
    """One vehicle's geodetic anchors and latest local position, written by the guard."""

    __slots__ = ("origin_msg", "home", "gpi", "lpn", "pair", "home_alt", "_origin_cache")

    def __init__(self):
        self.origin_msg = None  # GPS_GLOBAL_ORIGIN
        self.home = None  # HOME_POSITION
        self.gpi = None  # the newest GLOBAL_POSITION_INT
        self.lpn: Optional[tuple] = None  # (t, p, v) of the newest LOCAL_POSITION_NED
        self.pair = None  # (GLOBAL_POSITION_INT, (x, y, z)) of one time_boot_ms
        self.home_alt: Optional[float] = None  # AMSL m
        self._origin_cache = None

    def reset(self) -> None:
        """A reboot: the EKF may take a new origin."""
        self.__init__()

    # -- what the vehicle sent ---------------------------------------------------------
    def on_origin(self, msg) -> None:
        self.origin_msg = msg
        self._origin_cache = None

    def on_home(self, msg) -> None:
        self.home = msg
        self.home_alt = msg.altitude / 1000.0
        self._origin_cache = None

    def on_global_position(self, msg) -> None:
        self.gpi = msg
        if self.home is None:
            self.home_alt = (msg.alt - msg.relative_alt) / 1000.0
        lp = self.lpn
        if lp is not None and int(round(lp[0] * 1000)) == msg.time_boot_ms and self.pair is None:
            self.pair = (msg, tuple(lp[1]))
            self._origin_cache = None

    def on_local_position(self, t: float, p: tuple, v: tuple) -> None:
        self.lpn = (t, p, v)
        g = self.gpi
        if g is not None and g.time_boot_ms == int(round(t * 1000)) and self.pair is None:
            self.pair = (g, tuple(p))
            self._origin_cache = None

    # -- derived ----------------------------------------------------------------------
    def origin(self, autopilot: Optional[int]) -> Optional[Origin]:
        c = self._origin_cache
        if c is not None and c[0] == autopilot:
            return c[1]
        o = self._origin(autopilot)
        self._origin_cache = (autopilot, o)
        return o

    def _origin(self, autopilot: Optional[int]) -> Optional[Origin]:
        m = self.origin_msg
        if m is not None:
            return Origin(m.latitude, m.longitude, m.altitude / 1000.0, "GPS_GLOBAL_ORIGIN")
        if self.home is not None:
            h = self.home
            return _reconstruct(autopilot, h.latitude, h.longitude, h.altitude / 1000.0, (h.x, h.y, h.z),
                                "HOME_POSITION")
        if self.pair is not None:
            g, p = self.pair
            return _reconstruct(autopilot, g.lat, g.lon, g.alt / 1000.0, p, "GLOBAL_POSITION_INT")
        return None

    def pose(self, t: Optional[float], attitude) -> Pose:
        """The pose at vehicle time ``t``: position extrapolated with the velocity, attitude
        (``vehicle.AttitudeSample``) with the body rates."""
        p = None
        lp = self.lpn
        if lp is not None:
            dt = 0.0 if t is None else max(0.0, min(0.2, t - lp[0]))
            p = np.array(lp[1], dtype=float) + dt * np.array(lp[2], dtype=float)
        if attitude is None:
            return Pose(p)
        r, pt, y = attitude.at(attitude.t if t is None else max(attitude.t, t))[:3]
        return Pose(p, r, pt, y)


def _reconstruct(autopilot, lat: int, lon: int, alt: float, xyz, source: str) -> Origin:
    """The origin whose conversion puts the anchor (lat, lon, alt) at local ``xyz``."""
    x, y, z = (float(c) for c in xyz)
    o_alt = alt + z  # z = -(alt - origin.alt)
    if autopilot == AUTOPILOT_PX4:
        la, lo = lat * 1e-7, lon * 1e-7
        o_lat, o_lon = px4_reproject(la, lo, -x, -y)
        for _ in range(4):  # the projection is not symmetric in its two points: correct
            px, py = px4_project(o_lat, o_lon, la, lo)
            o_lat, o_lon = px4_reproject(o_lat, o_lon, px - x, py - y)
        return Origin(o_lat * 1e7, o_lon * 1e7, o_alt, source)
    o_lat = lat - int(round(x / LOCATION_SCALING_FACTOR))
    o_lon = lon - int(round(y / (LOCATION_SCALING_FACTOR * _longitude_scale(_half(lat + o_lat)))))
    return Origin(o_lat, o_lon, o_alt, source)


# -- the conversion of a SET_POSITION_TARGET_GLOBAL_INT position ----------------------------
FRAME_GLOBAL, FRAME_GLOBAL_RELATIVE_ALT, FRAME_GLOBAL_INT, FRAME_GLOBAL_RELATIVE_ALT_INT = 0, 3, 5, 6
FRAME_GLOBAL_TERRAIN_ALT, FRAME_GLOBAL_TERRAIN_ALT_INT = 10, 11
ABSOLUTE_FRAMES = frozenset((FRAME_GLOBAL, FRAME_GLOBAL_INT))
RELATIVE_FRAMES = frozenset((FRAME_GLOBAL_RELATIVE_ALT, FRAME_GLOBAL_RELATIVE_ALT_INT))
TERRAIN_FRAMES = frozenset((FRAME_GLOBAL_TERRAIN_ALT, FRAME_GLOBAL_TERRAIN_ALT_INT))


def _cm(metres: float) -> int:
    return int(round(metres * 100.0))


@dataclass(frozen=True)
class GlobalConversion:
    """lat / lon / alt of one SET_POSITION_TARGET_GLOBAL_INT frame <-> the local NED point the
    autopilot flies (``to_local``), and back (``to_global``, for a corrected target)."""

    autopilot: Optional[int]
    frame: int
    origin: Origin
    home_alt: Optional[float]  # AMSL m; needed for the relative-altitude frames

    def to_local(self, lat: int, lon: int, alt: float) -> np.ndarray:
        o = self.origin
        if self.autopilot == AUTOPILOT_PX4:
            x, y = px4_project(o.lat * 1e-7, o.lon * 1e-7, lat * 1e-7, lon * 1e-7)
            a = _f32(alt)
            z = o.alt - a if self.frame == FRAME_GLOBAL_INT else (self.home_alt - a) - o.alt
            return np.array((x, y, _f32(z)))
        n, e = ardupilot_ne(int(o.lat), int(o.lon), lat, lon)
        alt_cm = int(_f32(_f32(alt) * 100.0))  # GCS_Mavlink.cpp: int32_t(packet.alt*100)
        if self.frame in RELATIVE_FRAMES:
            alt_cm += _cm(self.home_alt)
        return np.array((_f32(n), _f32(e), _f32(-(alt_cm - _cm(o.alt)) * 0.01)))

    def to_global(self, p) -> tuple[int, int, float]:
        """(lat_int, lon_int, alt) whose ``to_local`` is ``p`` to the wire's resolution
        (1e-7 degree: <= 0.56 cm per horizontal axis; ArduPilot's cm: <= 0.5 cm in z)."""
        o = self.origin
        x, y, z = (float(c) for c in p)
        if self.autopilot == AUTOPILOT_PX4:
            la, lo = px4_reproject(o.lat * 1e-7, o.lon * 1e-7, x, y)
            alt = o.alt - z if self.frame == FRAME_GLOBAL_INT else self.home_alt - o.alt - z
            return int(round(la * 1e7)), int(round(lo * 1e7)), alt
        lat, lon = ardupilot_latlon(int(o.lat), int(o.lon), x, y)
        alt_cm = _cm(o.alt) - int(round(z * 100.0))
        if self.frame in RELATIVE_FRAMES:
            alt_cm -= _cm(self.home_alt)
        # sent as metres; the autopilot truncates alt * 100 to cm: aim at the middle of the cm
        return lat, lon, (alt_cm + math.copysign(0.5, alt_cm)) / 100.0 if alt_cm else 0.0
