"""Latitude / longitude against local NED frames (onboard.geo): conversions, their inverse,
their error against a great-circle distance, and the frame shift of a vehicle."""

from __future__ import annotations

import math

import numpy as np
import pytest

from onboard.errors import ConfigError
from onboard.geo import EARTH_RADIUS_M, FrameShift, GeoPoint, geo_from_ned, ned_from_geo_m

pytestmark = pytest.mark.unit

ORIGIN = GeoPoint(47.397742, 8.545594, 488.0)


def _haversine_m(a: GeoPoint, b: GeoPoint) -> float:
    p1, p2 = math.radians(a.lat_deg), math.radians(b.lat_deg)
    dp, dl = p2 - p1, math.radians(b.lon_deg - a.lon_deg)
    h = math.sin(dp / 2) ** 2 + math.cos(p1) * math.cos(p2) * math.sin(dl / 2) ** 2
    return 2 * EARTH_RADIUS_M * math.asin(math.sqrt(h))


def test_one_microdegree_of_latitude_is_11_cm_north():
    n, e, d = ned_from_geo_m(ORIGIN, GeoPoint(ORIGIN.lat_deg + 1e-6, ORIGIN.lon_deg, ORIGIN.alt_m + 2.0))
    assert n == pytest.approx(EARTH_RADIUS_M * math.radians(1e-6))
    assert n == pytest.approx(0.1113, abs=1e-4)
    assert e == 0.0
    assert d == -2.0  # 2 m higher is 2 m up


def test_east_shrinks_with_the_cosine_of_latitude():
    _, e, _ = ned_from_geo_m(ORIGIN, GeoPoint(ORIGIN.lat_deg, ORIGIN.lon_deg + 1e-6, ORIGIN.alt_m))
    assert e == pytest.approx(0.1113 * math.cos(math.radians(ORIGIN.lat_deg)), rel=1e-3)


@pytest.mark.parametrize(("north_m", "east_m"), [(0.0, 0.0), (30.0, -12.5), (-250.0, 400.0), (1e-3, 2e-3)])
def test_geo_from_ned_inverts_ned_from_geo(north_m, east_m):
    p = geo_from_ned(ORIGIN, north_m, east_m, -5.0)
    n, e, d = ned_from_geo_m(ORIGIN, p)
    assert (n, e, d) == pytest.approx((north_m, east_m, -5.0), abs=1e-9)
    assert p.alt_m == pytest.approx(493.0)


@pytest.mark.parametrize("dist_m", [10.0, 100.0, 1000.0])
def test_flat_earth_error_against_great_circle_stays_within_the_documented_bound(dist_m):
    """The plane against the sphere: an error of order d^2 tan(lat) / R (cos(lat) held at the
    origin), measured 3 um at 10 m, 0.3 mm at 100 m and 3 cm at 1 km; the module's budget
    (sub-millimetre below 100 m) holds."""
    for bearing in np.radians([0.0, 45.0, 90.0, 135.0]):
        n, e = dist_m * math.cos(bearing), dist_m * math.sin(bearing)
        p = geo_from_ned(ORIGIN, n, e)
        err = abs(_haversine_m(ORIGIN, p) - dist_m)
        assert err <= max(1e-6, dist_m**2 * math.tan(math.radians(ORIGIN.lat_deg)) / EARTH_RADIUS_M)
        if dist_m <= 100.0:
            assert err < 1e-3


def test_mavlink_quantisation_is_exact_both_ways():
    p = geo_from_ned(ORIGIN, 2.5, -1.25)
    q = p.quantised()
    assert q.to_mavlink() == p.to_mavlink()
    assert GeoPoint.from_mavlink(*q.to_mavlink()) == q
    # the quantised point is within half a unit (1.1 cm / 2 in latitude) of the point
    n, e, _ = ned_from_geo_m(p, q)
    assert abs(n) <= 0.0056 and abs(e) <= 0.0056


def test_frame_shift_moves_positions_and_keeps_velocities():
    vehicle = geo_from_ned(ORIGIN, 3.0, 4.0).quantised()
    f = FrameShift.between(ORIGIN, vehicle)
    n, e, _ = f.origin_in_mission_m
    assert (n, e) == pytest.approx((3.0, 4.0), abs=0.01)
    local = np.array([1.0, -2.0])
    mission = f.to_mission_m(local)
    assert mission == pytest.approx(local + np.array([n, e]))
    assert f.to_local_m(mission) == pytest.approx(local, abs=1e-12)
    assert f.distance_m() == pytest.approx(math.hypot(n, e))
    # the same origin learnt twice gives the same shift, bit for bit
    assert FrameShift.between(ORIGIN, GeoPoint.from_mavlink(*vehicle.to_mavlink())) == f


@pytest.mark.parametrize(("lat", "lon", "alt"), [(91.0, 0.0, 0.0), (0.0, 181.0, 0.0), (89.5, 0.0, 0.0),
                                                 (float("nan"), 0.0, 0.0), (0.0, 0.0, 1e6)])
def test_bad_points_are_refused(lat, lon, alt):
    with pytest.raises(ConfigError, match="GeoPoint"):
        GeoPoint(lat, lon, alt)
