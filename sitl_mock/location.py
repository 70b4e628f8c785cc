"""Latitude / longitude <-> the mock's local NED frame, as each autopilot converts them.

Written from the autopilots' sources, on its own (sitl_mock never imports mavguard):

* ArduPilot, libraries/AP_Common/Location.cpp: ``get_vector_xy_from_origin_NE`` (north =
  (lat - origin.lat) * LATLON_TO_M, east = diff_longitude(lng, origin.lng) * LATLON_TO_M *
  longitude_scale((lat + origin.lat) / 2), integers of 1e-7 degree, C integer division)
  and ``offset`` (its inverse: dlat = north * LOCATION_SCALING_FACTOR_INV, dlng = east *
  LOCATION_SCALING_FACTOR_INV / longitude_scale(lat + dlat / 2)); ``get_alt_cm`` for the
  altitude frames (ABSOLUTE, ABOVE_HOME: + home.alt, ABOVE_ORIGIN: - origin.alt).
* PX4, src/lib/geo/geo.cpp ``MapProjection::project`` / ``reproject``: the azimuthal
  equidistant projection about the local position's reference, CONSTANTS_RADIUS_OF_EARTH.
"""

from __future__ import annotations

import math

import numpy as np

LATLON_TO_M = 0.011131884502145034  # 1e-7 deg -> m: 1e-7 * DEG_TO_RAD * RADIUS_OF_EARTH (6378100 m)
LOCATION_SCALING_FACTOR_INV = 89.83204953368922
PX4_RADIUS_OF_EARTH = 6371000.0


def _f32(x: float) -> float:
    return float(np.float32(x))


def diff_longitude(lon1: int, lon2: int) -> int:
    d = int(lon1) - int(lon2)
    if d > 1800000000:
        d -= 3600000000
    elif d < -1800000000:
        d += 3600000000
    return d


def longitude_scale(lat: int) -> float:
    return max(math.cos(lat * (1.0e-7 * math.pi / 180.0)), 0.01)


def _cdiv2(a: int) -> int:
    return int(a / 2)


def check_latlng(lat: int, lng: int) -> bool:
    """AP_Math ``check_latlng``: |lat| <= 90 deg, |lng| <= 180 deg."""
    return abs(lat) <= 900000000 and abs(lng) <= 1800000000


def ardupilot_vector_from_origin_ne(origin_lat: int, origin_lng: int, lat: int, lng: int) -> tuple[float, float]:
    """Location::get_vector_xy_from_origin_NE_cm, in metres (float, as the autopilot's Vector2f)."""
    n = (int(lat) - int(origin_lat)) * LATLON_TO_M
    e = diff_longitude(lng, origin_lng) * LATLON_TO_M * longitude_scale(_cdiv2(int(lat) + int(origin_lat)))
    return _f32(n), _f32(e)


def ardupilot_offset(lat: int, lng: int, ofs_north: float, ofs_east: float) -> tuple[int, int]:
    """Location::offset_latlng: the integers ``ofs`` metres north and east of (lat, lng)."""
    dlat = int(ofs_north * LOCATION_SCALING_FACTOR_INV)
    dlng = int((ofs_east * LOCATION_SCALING_FACTOR_INV) / longitude_scale(int(lat) + _cdiv2(dlat)))
    lat2 = max(-900000000, min(900000000, int(lat) + dlat))
    lng2 = int(lng) + dlng
    if lng2 > 1800000000:
        lng2 -= 3600000000
    elif lng2 < -1800000000:
        lng2 += 3600000000
    return lat2, lng2


def px4_project(ref_lat: float, ref_lon: float, lat: float, lon: float) -> tuple[float, float]:
    """MapProjection::project: (x, y) metres of (lat, lon) degrees about the reference."""
    rl, l0 = math.radians(ref_lat), math.radians(ref_lon)
    la, lo = math.radians(lat), math.radians(lon)
    sin_lat, cos_lat = math.sin(la), math.cos(la)
    cos_d_lon = math.cos(lo - l0)
    arg = min(1.0, max(-1.0, math.sin(rl) * sin_lat + math.cos(rl) * cos_lat * cos_d_lon))
    c = math.acos(arg)
    k = 1.0 if abs(c) == 0 else c / math.sin(c)
    x = k * (math.cos(rl) * sin_lat - math.sin(rl) * cos_lat * cos_d_lon) * PX4_RADIUS_OF_EARTH
    y = k * cos_lat * math.sin(lo - l0) * PX4_RADIUS_OF_EARTH
    return _f32(x), _f32(y)


def px4_reproject(ref_lat: float, ref_lon: float, x: float, y: float) -> tuple[float, float]:
    """MapProjection::reproject: (lat, lon) degrees of (x, y) metres about the reference."""
    x_rad, y_rad = x / PX4_RADIUS_OF_EARTH, y / PX4_RADIUS_OF_EARTH
    c = math.sqrt(x_rad * x_rad + y_rad * y_rad)
    if c == 0:
        return ref_lat, ref_lon
    rl, l0 = math.radians(ref_lat), math.radians(ref_lon)
    sin_c, cos_c = math.sin(c), math.cos(c)
    lat = math.asin(cos_c * math.sin(rl) + (x_rad * sin_c * math.cos(rl)) / c)
    lon = l0 + math.atan2(y_rad * sin_c, c * math.cos(rl) * cos_c - x_rad * math.sin(rl) * sin_c)
    return math.degrees(lat), math.degrees(lon)
