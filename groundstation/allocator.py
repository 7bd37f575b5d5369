"""Allocation of destinations and formations to groups after a split or a merge.

The ground station's higher-level controller calls :func:`allocate` whenever the partition of the
swarm into groups changes. It is a pure, deterministic function of its inputs:

- one group (a merge, or the swarm never split): the scenario's full formation at the mission
  goal;
- several groups (a split): each group gets a circular sub-formation sized to its count, with the
  same spacing between neighbouring slots as the full formation (never closer than two vehicle
  radii plus margins), and a destination beside the goal. The groups are laid out in a row across
  the direction of travel, in the order of their current lateral positions, so that each keeps to
  the side of the obstacle it is passing; every sub-formation is kept clear of the others and of
  the obstacles.

Inside a group, vehicles are matched to slots by minimum total distance (an assignment problem),
and the neighbour offsets follow from the slots: ``offsets_m[j] = slot_i - slot_j``.

Coordinates: x north, y east [m] (local NED, altitude held).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from onboard.planner import geometry
from onboard.scenario import Scenario, circle_offsets
from onboard.world import Obstacle

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class AssignmentPlan:
    """What one vehicle is told to do [m; local NED x north, y east]."""

    vehicle_id: int
    group_id: int  # smallest member id
    members: tuple[int, ...]  # sorted, includes vehicle_id
    destination_m: np.ndarray  # (2,) its slot at the destination
    group_center_m: np.ndarray  # (2,) the group's formation centre at the destination
    offsets_m: dict[int, np.ndarray]  # member j -> desired p_i - p_j (2,), every other member
    radius_m: float  # radius of the group's formation circle (0 for a single vehicle)


# ---------------------------------------------------------------- geometry helpers


def point_rect_distance_m(point_m: np.ndarray, obstacle: Obstacle, t_s: float = 0.0) -> float:
    """Euclidean distance [m] from a point to a (rotated) rectangle at time ``t_s``; 0 inside."""
    return float(geometry.distance_to_rect(obstacle, t_s, point_m, signed=False)[0])


def nominal_spacing_m(scenario: Scenario) -> float:
    """Smallest distance [m] between two slots of the scenario's full formation."""
    offsets = scenario.formation_offsets()
    if len(offsets) < 2:
        return 0.0
    diff = offsets[:, None, :] - offsets[None, :, :]
    dist = np.hypot(diff[..., 0], diff[..., 1])
    dist[np.diag_indices(len(offsets))] = np.inf
    return float(dist.min())


# formations an operator can name in ``goto --formation`` ("" : the scenario's own)
FORMATIONS = ("circle", "line", "column")


def named_formation(scenario: Scenario, name: str, travel_m: np.ndarray) -> Scenario:
    """``scenario`` with its formation replaced by the formation ``name`` (of
    :data:`FORMATIONS`) for every vehicle, with the scenario formation's spacing between
    neighbouring slots (never closer than two radii plus margins): ``circle`` a circle, ``line``
    abreast across the direction of travel ``travel_m``, ``column`` one behind the other along
    it (the slots centred on the formation centre). ``""`` returns ``scenario`` unchanged.
    ValueError for an unknown name."""
    if not name:
        return scenario
    if name not in FORMATIONS:
        raise ValueError(f"formation {name!r}: expected one of {', '.join(FORMATIONS)}")
    n = scenario.vehicles.count
    margin = scenario.planner.safety_margin_m + scenario.vehicles.radius_m
    spacing = max(nominal_spacing_m(scenario), min_slot_spacing_m(scenario, margin))
    d = np.asarray(travel_m, dtype=float)
    norm = float(np.hypot(*d))
    d = d / norm if norm > 1e-9 else np.array([1.0, 0.0])
    if name == "circle":
        radius = spacing / (2.0 * math.sin(math.pi / n)) if n > 1 else 0.0
        offsets = circle_offsets(n, radius)
    else:
        axis = d if name == "column" else np.array([-d[1], d[0]])
        offsets = ((np.arange(n) - (n - 1) / 2.0) * spacing)[:, None] * axis[None, :]
    formation = dataclasses.replace(scenario.vehicles.formation,
                                    offsets=tuple((float(x), float(y)) for x, y in offsets))
    return dataclasses.replace(scenario, vehicles=dataclasses.replace(scenario.vehicles,
                                                                      formation=formation))


def min_slot_spacing_m(scenario: Scenario, margin_m: float) -> float:
    """The closest two slots may be [m]: two vehicle radii plus a margin on each."""
    return 2.0 * (scenario.vehicles.radius_m + margin_m)


def subformation_radius_m(count: int, spacing_m: float, min_spacing_m: float) -> float:
    """Radius [m] of a circle of ``count`` slots whose neighbouring slots are ``spacing_m`` apart.

    The spacing is raised to ``min_spacing_m`` if it is smaller; a single vehicle has radius 0.
    """
    if count <= 1:
        return 0.0
    chord = max(spacing_m, min_spacing_m)
    return chord / (2.0 * math.sin(math.pi / count))


def match_slots(positions_m: np.ndarray, slots_m: np.ndarray, metric: str = "squared") -> np.ndarray:
    """Slot index for each vehicle minimising the total distance to its slot.

    ``positions_m`` (n, 2) and ``slots_m`` (n, 2); returns an int array ``a`` with vehicle k going
    to ``slots_m[a[k]]``. ``metric`` is ``"squared"`` (sum of squared distances [m^2], the
    default) or ``"euclidean"`` (sum of distances [m]). The squared sum does not depend on where
    the slots are, only on their shape (shifting every slot by c changes every permutation's cost
    by the same amount), so the formation keeps its orientation however far away the destination
    is; the plain sum, seen from far away, only looks at the component across the line of travel
    and may flip a formation front to back.
    """
    if metric not in ("squared", "euclidean"):
        raise ValueError(f"match_slots: metric {metric!r}: expected 'squared' or 'euclidean'")
    p = np.asarray(positions_m, dtype=float).reshape(-1, 2)
    s = np.asarray(slots_m, dtype=float).reshape(-1, 2)
    if len(p) != len(s):
        raise ValueError(f"match_slots: {len(p)} positions but {len(s)} slots")
    diff = p[:, None, :] - s[None, :, :]
    cost = diff[..., 0] ** 2 + diff[..., 1] ** 2
    if metric == "euclidean":
        cost = np.sqrt(cost)
    rows, cols = linear_sum_assignment(cost)
    out = np.empty(len(p), dtype=int)
    out[rows] = cols
    return out


# ---------------------------------------------------------------- allocation


def _check_groups(
    groups: Sequence[Sequence[int]], positions_m: Mapping[int, np.ndarray]
) -> tuple[list[tuple[int, ...]], dict[int, np.ndarray]]:
    seen: set[int] = set()
    out: list[tuple[int, ...]] = []
    for g in groups:
        members = tuple(sorted(int(i) for i in g))
        if not members:
            raise ValueError("allocate: empty group in partition")
        for i in members:
            if i in seen:
                raise ValueError(f"allocate: vehicle {i} is in more than one group")
            seen.add(i)
        out.append(members)
    pos: dict[int, np.ndarray] = {}
    for i in sorted(seen):
        if i not in positions_m:
            raise ValueError(f"allocate: no position for vehicle {i}")
        p = np.asarray(positions_m[i], dtype=float).reshape(-1)
        if p.shape != (2,) or not np.all(np.isfinite(p)):
            raise ValueError(f"allocate: position of vehicle {i} must be two finite numbers, got {p}")
        pos[i] = p
    out.sort(key=lambda m: m[0])
    return out, pos


def _travel_direction(centroid_m: np.ndarray, scenario: Scenario) -> np.ndarray:
    goal = np.asarray(scenario.goal.center, dtype=float)
    d = goal - centroid_m
    if np.hypot(*d) < 1e-6:
        d = goal - np.asarray(scenario.vehicles.formation.center, dtype=float)
    n = float(np.hypot(*d))
    return d / n if n > 1e-9 else np.array([1.0, 0.0])


def _group_slots(
    members: tuple[int, ...],
    center_m: np.ndarray,
    offsets_m: np.ndarray,
    pos: Mapping[int, np.ndarray],
    radius_m: float,
    keep: Mapping[int, np.ndarray] | None = None,
) -> dict[int, AssignmentPlan]:
    slots = center_m + offsets_m
    if keep is not None and all(i in keep for i in members):
        # matched from the slots they were last given: each keeps its place in the formation
        p = np.array([np.asarray(keep[i], dtype=float) for i in members])
    else:
        p = np.array([pos[i] for i in members])
    idx = match_slots(p, slots)
    mine = {i: slots[idx[k]] for k, i in enumerate(members)}
    gid = members[0]
    out: dict[int, AssignmentPlan] = {}
    for i in members:
        offs = {j: mine[i] - mine[j] for j in members if j != i}
        out[i] = AssignmentPlan(
            vehicle_id=i,
            group_id=gid,
            members=members,
            destination_m=np.array(mine[i]),
            group_center_m=np.array(center_m, dtype=float),
            offsets_m=offs,
            radius_m=float(radius_m),
        )
    return out


def _circle_clearance_m(center_m: np.ndarray, radius_m: float, obstacles: Sequence[Obstacle],
                        t_s: float) -> float:
    if not obstacles:
        return math.inf
    return min(point_rect_distance_m(center_m, o, t_s) for o in obstacles) - radius_m


def allocate(
    groups: Sequence[Sequence[int]],
    positions_m: Mapping[int, np.ndarray],
    scenario: Scenario,
    *,
    blocking_obstacles: Sequence[Obstacle] = (),
    obstacles: Sequence[Obstacle] | None = None,
    t_s: float = 0.0,
    margin_m: float | None = None,
    search_step_m: float = 0.5,
    search_range_m: float = 30.0,
    keep_slots: Mapping[int, np.ndarray] | None = None,
) -> dict[int, AssignmentPlan]:
    """Assign every vehicle of ``groups`` a group, a destination slot and formation offsets.

    ``groups`` is the partition (each a sequence of vehicle ids); ``positions_m`` maps vehicle id to
    its current position (2,) [m]. ``blocking_obstacles`` are the radio-blocking obstacles the
    swarm may be passing (the side of the nearest one orders the groups); ``obstacles`` are all
    obstacles to keep the sub-formations clear of (default: the scenario's, at ``t_s`` [s]).
    ``margin_m`` is the clearance added to the vehicle radius (default: the planner's safety
    margin plus the vehicle radius, i.e. one vehicle diameter of slack).
    ``keep_slots``: the destinations [m] the vehicles were last assigned; a group whose members
    all have one is matched to its slots from those instead of from where the vehicles are, so
    that re-allocating an unchanged partition does not make vehicles trade places (and cross
    each other's paths) mid-flight.
    Returns ``{vehicle_id: AssignmentPlan}``.
    """
    members_list, pos = _check_groups(groups, positions_m)
    if not members_list:
        return {}
    if margin_m is None:
        margin_m = scenario.planner.safety_margin_m + scenario.vehicles.radius_m
    goal = np.asarray(scenario.goal.center, dtype=float)
    if obstacles is None:
        obstacles = scenario.obstacles_at_start()

    if len(members_list) == 1:
        members = members_list[0]
        offsets = scenario.formation_offsets(len(members))
        radius = float(np.max(np.hypot(offsets[:, 0], offsets[:, 1]))) if len(offsets) else 0.0
        return _group_slots(members, goal, offsets, pos, radius, keep_slots)

    spacing = nominal_spacing_m(scenario)
    min_spacing = min_slot_spacing_m(scenario, margin_m)
    clearance = scenario.vehicles.radius_m + margin_m  # circle edge to obstacle / other circle

    all_pos = np.array([pos[i] for m in members_list for i in m])
    centroid = all_pos.mean(axis=0)
    d = _travel_direction(centroid, scenario)
    u = np.array([-d[1], d[0]])  # lateral axis, +90 deg from the travel direction

    radii = [subformation_radius_m(len(m), spacing, min_spacing) for m in members_list]
    lateral = [float((np.mean([pos[i] for i in m], axis=0) - goal) @ u) for m in members_list]
    order = sorted(range(len(members_list)), key=lambda k: (lateral[k], members_list[k][0]))

    # row across the travel direction, in lateral order, with a gap between neighbouring circles
    gap = max(spacing, min_spacing, 2.0 * clearance)
    row: dict[int, float] = {}
    cursor = 0.0
    for n, k in enumerate(order):
        if n > 0:
            cursor += gap + radii[k]
        row[k] = cursor
        cursor += radii[k]
    first, last = order[0], order[-1]
    lo, hi = row[first] - radii[first], row[last] + radii[last]
    shift = -0.5 * (lo + hi)  # centred on the goal

    ref = _reference_obstacle(centroid, blocking_obstacles, t_s)
    if ref is not None:
        obs_lat = float((ref.center_at(t_s) - goal) @ u)
        left = [k for k in order if lateral[k] > obs_lat]
        right = [k for k in order if lateral[k] <= obs_lat]
        if left and right:
            # the boundary between the two sides lies behind the obstacle's lateral line
            boundary = 0.5 * ((row[right[-1]] + radii[right[-1]]) + (row[left[0]] - radii[left[0]]))
            wanted = obs_lat - boundary
            half = 0.5 * (hi - lo)
            shift = float(np.clip(wanted, -half - 0.5 * (lo + hi), half - 0.5 * (lo + hi)))

    bl = np.asarray(scenario.world.bottom_left, dtype=float)
    tr = np.asarray(scenario.world.top_right, dtype=float)
    out: dict[int, AssignmentPlan] = {}
    centers: list[tuple[np.ndarray, float]] = []
    for k in order:
        members = members_list[k]
        base = goal + (row[k] + shift) * u
        center = _clear_position(base, d, radii[k], clearance, obstacles, t_s, bl, tr,
                                 search_step_m, search_range_m, members)
        centers.append((center, radii[k]))
        phase = math.atan2(d[1], d[0])
        offsets = circle_offsets(len(members), radii[k], phase)
        out.update(_group_slots(members, center, offsets, pos, radii[k], keep_slots))
    for a in range(len(centers)):
        for b in range(a + 1, len(centers)):
            (ca, ra), (cb, rb) = centers[a], centers[b]
            if float(np.hypot(*(ca - cb))) < ra + rb + min_spacing:
                log.warning("allocate: sub-formations at %s and %s are closer than %.2f m",
                            ca.round(2).tolist(), cb.round(2).tolist(), min_spacing)
    return out


def _reference_obstacle(
    centroid_m: np.ndarray, blocking: Sequence[Obstacle], t_s: float
) -> Obstacle | None:
    if not blocking:
        return None
    return min(blocking, key=lambda o: (float(np.hypot(*(o.center_at(t_s) - centroid_m))),
                                        o.obstacle_id))


def _clear_position(
    base_m: np.ndarray,
    d: np.ndarray,
    radius_m: float,
    clearance_m: float,
    obstacles: Sequence[Obstacle],
    t_s: float,
    bl: np.ndarray,
    tr: np.ndarray,
    step_m: float,
    range_m: float,
    members: tuple[int, ...],
) -> np.ndarray:
    """Nearest position to ``base_m`` along the travel axis whose circle is clear of obstacles."""
    pad = radius_m + clearance_m
    lo, hi = bl + pad, tr - pad

    def inside(c: np.ndarray) -> np.ndarray:
        return np.where(lo <= hi, np.clip(c, lo, hi), 0.5 * (bl + tr))

    n_steps = int(range_m / step_m) if step_m > 0 else 0
    for n in range(2 * n_steps + 1):
        k = (n + 1) // 2 * (1 if n % 2 else -1)
        c = inside(base_m + k * step_m * d)
        if _circle_clearance_m(c, radius_m, obstacles, t_s) >= clearance_m:
            return c
    log.warning("allocate: no obstacle-free destination for group %s near %s",
                list(members), base_m.round(2).tolist())
    return inside(base_m)
