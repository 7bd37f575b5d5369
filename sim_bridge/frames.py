"""Where each simulated vehicle's local frame starts: ``sim.local_frame``.

The ground truth lives in the mission frame of the scenario (local NED about
``world.origin_*``). What each vehicle's autopilot reports is about its own origin:

- ``"shared"``: one origin for every vehicle, ``sim.home_*`` (by default the mission origin
  itself, so LOCAL_POSITION_NED is the ground truth): one EKF origin for the whole swarm.
- ``"per_vehicle"``: each vehicle's origin at its spawn point (its start position, jitter
  included) on the ground (``sim.home_alt_m``), as PX4's multi-vehicle SITL starts every
  instance's local frame where it spawns. Its LOCAL_POSITION_NED is then the truth minus that
  point, GPS_GLOBAL_ORIGIN and HOME_POSITION tell the point in latitude, longitude and
  altitude, and GLOBAL_POSITION_INT the vehicle's geodetic position.

Each origin is rounded to what MAVLink carries (1e-7 deg, 1 mm) before its place in the
mission frame is worked out, so a vehicle that learns it over MAVLink finds exactly the
offset the simulator subtracted (the same :func:`onboard.geo.ned_from_geo_m` on the same
numbers) and its mission-frame positions equal the truth to floating-point rounding.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from onboard.geo import GeoPoint, geo_from_ned, ned_from_geo_m
from onboard.scenario import Scenario


def mission_origin(scenario: Scenario) -> GeoPoint:
    """The scenario's mission origin (``world.origin_*``)."""
    w = scenario.world
    return GeoPoint(w.origin_lat_deg, w.origin_lon_deg, w.origin_alt_m)


def vehicle_origins(scenario: Scenario, spawn_m: np.ndarray) -> list[GeoPoint]:
    """Every vehicle's local origin as its autopilot reports it (MAVLink-quantised), for the
    spawn positions ``spawn_m`` (n, 2) [m, mission frame]."""
    sim = scenario.sim
    if sim.local_frame == "shared":
        home = GeoPoint(sim.home_lat_deg, sim.home_lon_deg, sim.home_alt_m).quantised()
        return [home] * len(spawn_m)
    world = mission_origin(scenario)
    out = []
    for north_m, east_m in np.asarray(spawn_m, dtype=float):
        p = geo_from_ned(world, float(north_m), float(east_m))
        out.append(GeoPoint(p.lat_deg, p.lon_deg, sim.home_alt_m).quantised())
    return out


def endpoint_frame_fields(scenario: Scenario, origin: GeoPoint) -> dict[str, Any]:
    """The :class:`sim_bridge.mavlink_endpoint.EndpointConfig` fields of one vehicle whose
    local origin is ``origin``: its home, where that lies in the mission frame, the world's
    anchor."""
    world = mission_origin(scenario)
    north_m, east_m, _ = ned_from_geo_m(world, origin)
    return {
        "home_lat_deg": origin.lat_deg,
        "home_lon_deg": origin.lon_deg,
        "home_alt_m": origin.alt_m,
        "origin_ned_m": (north_m, east_m),
        "world_lat_deg": world.lat_deg,
        "world_lon_deg": world.lon_deg,
        "world_alt_m": world.alt_m,
    }
