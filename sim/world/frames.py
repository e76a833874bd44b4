"""The one conversion between the mission frame and PX4's local NED frame.

Mission frame (what mission files use): metres, right-handed, z up. x runs along the container's
length from its start wall (x = 0), y across it (positive to the left when looking along +x), z from
the floor (z = 0) up. Yaw is counter-clockwise about +z, zero along +x.

PX4 local NED frame (what MAVLink's LOCAL_POSITION_NED and SET_POSITION_TARGET_LOCAL_NED use): home
at the mission origin, x North, y East, z Down. The mission's +x points North, so

    north = x,  east = -y,  down = -z          (a 180 degree rotation about x)
    yaw_ned = -yaw_mission                     (NED yaw is clockwise about down, zero North)

The same map takes vectors (velocities, accelerations) and points, and it is its own inverse.
Geodetic coordinates use PX4's azimuthal-equidistant map projection around the home point.
See docs/frames.md for the picture; every other module calls these functions instead of flipping
signs itself.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

# WGS84 equatorial radius, as PX4's map projection (lib/geo) uses it.
EARTH_RADIUS_M = 6_378_137.0

_FLIP = np.array([1.0, -1.0, -1.0])


def mission_to_ned(v: ArrayLike) -> NDArray[np.float64]:
    """Map a point or vector (..., 3) from the mission frame to local NED (home at the origin)."""
    return np.asarray(v, dtype=np.float64) * _FLIP


def ned_to_mission(v: ArrayLike) -> NDArray[np.float64]:
    """Map a point or vector (..., 3) from local NED to the mission frame."""
    return np.asarray(v, dtype=np.float64) * _FLIP


def yaw_mission_to_ned(yaw_rad: float) -> float:
    """Heading in NED (clockwise from North) of a mission-frame yaw (counter-clockwise from +x)."""
    return _wrap_pi(-yaw_rad)


def yaw_ned_to_mission(yaw_rad: float) -> float:
    """Mission-frame yaw (counter-clockwise from +x) of a NED heading (clockwise from North)."""
    return _wrap_pi(-yaw_rad)


def _wrap_pi(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@dataclass(frozen=True)
class GeodeticPoint:
    """A WGS84 position: latitude and longitude in degrees, altitude above mean sea level in metres."""

    lat_deg: float
    lon_deg: float
    alt_m: float


# PX4 SITL's default home (Zurich), so ground stations show the vehicle where they expect it.
PX4_SITL_HOME = GeodeticPoint(lat_deg=47.397742, lon_deg=8.545594, alt_m=488.0)


def ned_to_geodetic(position_ned_m: ArrayLike, home: GeodeticPoint) -> GeodeticPoint:
    """Geodetic position of a local NED point, with PX4's azimuthal-equidistant projection."""
    n, e, d = (float(c) for c in np.asarray(position_ned_m, dtype=np.float64))
    lat0 = math.radians(home.lat_deg)
    lon0 = math.radians(home.lon_deg)
    x_rad = n / EARTH_RADIUS_M
    y_rad = e / EARTH_RADIUS_M
    c = math.hypot(x_rad, y_rad)
    if c < 1e-15:
        return GeodeticPoint(home.lat_deg, home.lon_deg, home.alt_m - d)
    sin_c, cos_c = math.sin(c), math.cos(c)
    lat = math.asin(cos_c * math.sin(lat0) + (x_rad * sin_c * math.cos(lat0)) / c)
    lon = lon0 + math.atan2(y_rad * sin_c, c * math.cos(lat0) * cos_c - x_rad * math.sin(lat0) * sin_c)
    return GeodeticPoint(math.degrees(lat), math.degrees(lon), home.alt_m - d)


def geodetic_to_ned(point: GeodeticPoint, home: GeodeticPoint) -> NDArray[np.float64]:
    """Local NED position of a geodetic point, inverse of `ned_to_geodetic`."""
    lat0 = math.radians(home.lat_deg)
    lon0 = math.radians(home.lon_deg)
    lat = math.radians(point.lat_deg)
    lon = math.radians(point.lon_deg)
    cos_d_lon = math.cos(lon - lon0)
    arg = math.sin(lat0) * math.sin(lat) + math.cos(lat0) * math.cos(lat) * cos_d_lon
    arg = max(-1.0, min(1.0, arg))
    c = math.acos(arg)
    k = c / math.sin(c) if abs(c) > 1e-15 else 1.0
    north = k * (math.cos(lat0) * math.sin(lat) - math.sin(lat0) * math.cos(lat) * cos_d_lon) * EARTH_RADIUS_M
    east = k * math.cos(lat) * math.sin(lon - lon0) * EARTH_RADIUS_M
    return np.array([north, east, home.alt_m - point.alt_m])
