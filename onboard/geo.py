"""Latitude / longitude and local NED frames: the mission frame and each vehicle's own.

Every scenario coordinate is in the *mission frame*: local NED (x north, y east, z down) [m]
about the scenario's mission origin (``world.origin_lat_deg``, ``origin_lon_deg``,
``origin_alt_m``). A real autopilot reports LOCAL_POSITION_NED about its own origin instead
(PX4 and ArduPilot: the EKF origin, where the vehicle first had a position fix; PX4
multi-vehicle SITL: each instance's spawn point). A vehicle learns that origin in latitude,
longitude and altitude (GPS_GLOBAL_ORIGIN, or HOME_POSITION with home's local position) and
:class:`FrameShift` turns its local positions into the mission frame and back.

The conversion is a local tangent plane with the flat-earth (equirectangular) approximation
about the mission origin, on a sphere of the WGS-84 equatorial radius:

    north = R * (lat - lat0),  east = R * cos(lat0) * (lon - lon0),  down = -(alt - alt0)

Error budget at the distances of a swarm mission (all small against the MAVLink quantisation
of 1e-7 deg, 1.1 cm in latitude):

- The sphere against the WGS-84 ellipsoid: at 47 deg latitude the meridional radius of
  curvature is 0.13 % below 6378137 m and the prime-vertical one 0.18 % above, so north and
  east distances are off by up to 0.2 % of themselves (2 mm over 1 m, 0.2 m over 100 m). The
  error is common to everyone who uses these functions: the simulator and the vehicles agree
  exactly, and a vehicle's offset from its own origin comes from its autopilot in metres. Only
  the offsets *between* origins on a real earth carry it: two origins 10 m apart are placed up
  to 2 cm wrong against each other, 100 m apart up to 0.2 m. Known limit; see below.
- cos(lat0) held at the origin: an east offset at a north distance d is wrong by about
  d * tan(lat0) / R of itself (1.7e-5 at 100 m, 47 deg): sub-millimetre below 100 m (against
  a great-circle distance on the same sphere: 3 um at 10 m, 0.3 mm at 100 m, 3 cm at 1 km;
  tests/unit/test_geo.py).
- The tangent plane's north axes at two origins differ by the meridian convergence
  (dlon * sin(lat)), 2e-5 rad for origins 100 m apart east-west at 47 deg: the vehicles' local
  axes are taken as parallel, so a velocity is the same vector in every frame and only
  positions are shifted (:meth:`FrameShift.to_mission_m`). 2e-5 rad over a 100 m flight is 2 mm.
- The earth's curvature (the plane against the sphere) drops by d^2 / (2 R): 0.8 mm at 100 m.

The simulator and the vehicles use these same functions, so in simulation the frames agree
to floating-point rounding. Against the real earth the sphere dominates: 0.2 % of the distance
between two origins, a few millimetres for spawn points a metre or two apart; missions whose
vehicles boot hundreds of metres apart should replace the sphere by the ellipsoid's radii of
curvature (two lines in :func:`ned_from_geo_m`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from onboard.errors import ConfigError

EARTH_RADIUS_M = 6_378_137.0  # WGS-84 equatorial radius, used as the sphere's
DEG_E7 = 1e7  # MAVLink's integer degrees: 1e-7 deg per unit


@dataclass(frozen=True)
class GeoPoint:
    """A point on the earth: latitude and longitude [deg, WGS-84] and altitude [m, AMSL]."""

    lat_deg: float
    lon_deg: float
    alt_m: float

    def __post_init__(self) -> None:
        for name, value, lo, hi in (("lat_deg", self.lat_deg, -90.0, 90.0),
                                    ("lon_deg", self.lon_deg, -180.0, 180.0),
                                    ("alt_m", self.alt_m, -1000.0, 100_000.0)):
            if isinstance(value, bool) or not isinstance(value, (int, float)) \
                    or not math.isfinite(value) or not lo <= value <= hi:
                raise ConfigError(f"GeoPoint {name} = {value!r}: expected a number in [{lo:g}, {hi:g}]")
        # the tangent plane's east axis degenerates at the poles
        if abs(self.lat_deg) > 89.0:
            raise ConfigError(f"GeoPoint lat_deg = {self.lat_deg!r}: expected |latitude| <= 89 deg")

    @classmethod
    def from_mavlink(cls, lat_e7: int, lon_e7: int, alt_mm: int) -> GeoPoint:
        """From MAVLink's integers: degE7 latitude and longitude, altitude in mm AMSL."""
        return cls(int(lat_e7) / DEG_E7, int(lon_e7) / DEG_E7, int(alt_mm) / 1000.0)

    def to_mavlink(self) -> tuple[int, int, int]:
        """MAVLink's integers (degE7, degE7, mm), rounded to the nearest."""
        return round(self.lat_deg * DEG_E7), round(self.lon_deg * DEG_E7), round(self.alt_m * 1000.0)

    def quantised(self) -> GeoPoint:
        """The point as MAVLink carries it (1e-7 deg, 1 mm): what a receiver learns exactly."""
        return GeoPoint.from_mavlink(*self.to_mavlink())


def ned_from_geo_m(origin: GeoPoint, point: GeoPoint) -> tuple[float, float, float]:
    """``point`` in the local NED frame about ``origin``: (north_m, east_m, down_m)."""
    north_m = EARTH_RADIUS_M * math.radians(point.lat_deg - origin.lat_deg)
    east_m = EARTH_RADIUS_M * math.cos(math.radians(origin.lat_deg)) * math.radians(point.lon_deg - origin.lon_deg)
    down_m = -(point.alt_m - origin.alt_m)
    return north_m, east_m, down_m


def geo_from_ned(origin: GeoPoint, north_m: float, east_m: float, down_m: float = 0.0) -> GeoPoint:
    """The point at (north_m, east_m, down_m) of the local NED frame about ``origin``; the
    inverse of :func:`ned_from_geo_m`."""
    lat_deg = origin.lat_deg + math.degrees(north_m / EARTH_RADIUS_M)
    lon_deg = origin.lon_deg + math.degrees(east_m / (EARTH_RADIUS_M * math.cos(math.radians(origin.lat_deg))))
    return GeoPoint(lat_deg, lon_deg, origin.alt_m - down_m)


@dataclass(frozen=True)
class FrameShift:
    """A vehicle's local NED frame against the mission frame: its origin there [m].

    ``origin_in_mission_m`` = (north, east, down) of the vehicle's local origin in the mission
    frame. Positions shift by it; velocities are the same vector in both frames (the axes are
    taken as parallel, see the module docstring).
    """

    origin_in_mission_m: tuple[float, float, float]
    vehicle_origin: GeoPoint
    mission_origin: GeoPoint

    @classmethod
    def between(cls, mission_origin: GeoPoint, vehicle_origin: GeoPoint) -> FrameShift:
        return cls(ned_from_geo_m(mission_origin, vehicle_origin), vehicle_origin, mission_origin)

    def to_mission_m(self, local_ne_m: np.ndarray) -> np.ndarray:
        """A horizontal position (north, east) [m] of the vehicle's frame in the mission frame."""
        n, e, _ = self.origin_in_mission_m
        return np.asarray(local_ne_m, dtype=float) + np.array([n, e])

    def to_local_m(self, mission_ne_m: np.ndarray) -> np.ndarray:
        """A horizontal position (north, east) [m] of the mission frame in the vehicle's frame."""
        n, e, _ = self.origin_in_mission_m
        return np.asarray(mission_ne_m, dtype=float) - np.array([n, e])

    def down_to_mission_m(self, local_down_m: float) -> float:
        """A local z (down) [m] as the mission frame's z."""
        return float(local_down_m) + self.origin_in_mission_m[2]

    def distance_m(self) -> float:
        """Horizontal distance between the two origins [m]."""
        n, e, _ = self.origin_in_mission_m
        return math.hypot(n, e)
