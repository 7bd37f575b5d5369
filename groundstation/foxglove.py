"""The swarm as Foxglove sees it: our wire messages turned into Foxglove messages (sans-IO).

Topics (the same live, ``swarm-gs foxglove``, and recorded, ``foxglove.mcap``; see
:mod:`groundstation.foxglove_io` for the server and the exporter around this module):

- ``/scene`` (``foxglove.SceneUpdate``), one message per control step, each complete in itself
  (a deletion of everything older, then every entity): obstacles as boxes at the step's time
  (moving ones move; radio blockers red and taller, others grey), vehicles as spheres in their
  group's colour with a label, each vehicle's current plan (``Telemetry.plan_m``) as a line,
  the radio links between vehicles within ``radio.range_m`` (green; red where a radio-blocking
  obstacle cuts the line of sight, :func:`onboard.planner.geometry.line_of_sight`, the link
  filter's test), the destinations of the ground station's assignments (else the scenario's
  formation slots at the goal) and the goal;
- ``/vehicle/<i>/telemetry`` (JSON, schema :data:`TELEMETRY_SCHEMA`), one record per telemetry
  message, for plots: speed, update and phase times, primal and dual residual, fitness, group,
  epoch, mode;
- ``/events`` (``foxglove.Log``): splits and merges (the partition the vehicles' group views
  form at a step, :func:`onboard.planner.grouping.agreed_partition`), the ground station's
  assignments (a new epoch's groups and destinations), vehicles and the ground station lost
  and back (liveliness).

Frame ``world``: x and y are the mission's local x (north) and y (east) in metres, z is up
(drawn heights, not flown ones); a picture seen from above has x to the right and y up, as the
project's other pictures. Message times are ``time_base_ns`` plus the simulated (flight) time.

:class:`SceneTracker` is fed decoded messages (or raw samples, :meth:`SceneTracker.feed_sample`)
in arrival order and returns the :class:`Output` records to publish; a step's scene is made
once every live vehicle has sent its telemetry of that step, or two steps later at the latest
(a lost vehicle does not hold the picture up), and :meth:`SceneTracker.flush` makes the rest.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from foxglove.messages import (
    Color,
    CubePrimitive,
    CylinderPrimitive,
    KeyValuePair,
    LinePrimitive,
    LinePrimitiveLineType,
    Log,
    LogLevel,
    Point3,
    Pose,
    Quaternion,
    SceneEntity,
    SceneEntityDeletion,
    SceneEntityDeletionType,
    SceneUpdate,
    SpherePrimitive,
    TextPrimitive,
    Timestamp,
    Vector3,
)

from onboard import wire
from onboard.auth import SwarmKey
from onboard.errors import DecodeError
from onboard.planner.geometry import line_of_sight
from onboard.planner.grouping import Partition, agreed_partition, change_kind, normalise_partition
from onboard.scenario import Scenario
from onboard.world import Obstacle

log = logging.getLogger(__name__)

FRAME_ID = "world"
SCENE_TOPIC = "/scene"
EVENTS_TOPIC = "/events"
LOG_NAME = "swarm-gs"
VEHICLE_Z_M = 1.0  # drawn altitude of vehicles, plans and links
OBSTACLE_HEIGHT_M = 2.0
BLOCKER_HEIGHT_M = 4.0
LATE_STEPS = 2  # a step's scene is made at the latest when telemetry this many steps later came
PALETTE: tuple[tuple[float, float, float], ...] = (
    (0.12, 0.47, 0.71), (1.00, 0.50, 0.05), (0.17, 0.63, 0.17), (0.58, 0.40, 0.74),
    (0.55, 0.34, 0.29), (0.89, 0.47, 0.76), (0.74, 0.74, 0.13), (0.09, 0.75, 0.81),
)
# the kinds of messages the picture is made of (subscribed to live, decoded from a recording)
USED_KINDS = (wire.KIND_TELEMETRY, wire.KIND_GROUP, wire.KIND_ASSIGN, wire.KIND_WORLD)
_GREY = (0.55, 0.55, 0.55)
_RED = (0.85, 0.12, 0.12)
_LINK_OK = (0.20, 0.80, 0.30)


def telemetry_topic(vehicle_id: int) -> str:
    return f"/vehicle/{int(vehicle_id)}/telemetry"


_NUMBER = {"type": ["number", "null"]}
TELEMETRY_SCHEMA: dict = {
    "title": "swarm.VehicleTelemetry",
    "description": "One control update of one vehicle (wire Telemetry); times of the mission [s], "
                   "positions [m; local x north, y east]; null where a value is not finite.",
    "type": "object",
    "properties": {
        "vehicle": {"type": "integer"},
        "t_s": {"type": "number"},
        "step": {"type": "integer"},
        "mode": {"type": "string"},
        "group_id": {"type": "integer"},
        "epoch": {"type": "integer"},
        "x_m": _NUMBER,
        "y_m": _NUMBER,
        "speed_mps": _NUMBER,
        "update_ms": _NUMBER,
        "prediction_ms": _NUMBER,
        "coordination_ms": _NUMBER,
        "waiting_ms": _NUMBER,
        "primal_residual": _NUMBER,
        "dual_residual": _NUMBER,
        "fitness_deg": _NUMBER,
        "slack": _NUMBER,
        "neighbours": {"type": "integer"},
        "solver_status": {"type": "string"},
        "arrived": {"type": "boolean"},
    },
    "required": ["vehicle", "t_s", "step"],
}


# ---------------------------------------------------------------- primitives


def time_ns(time_base_ns: int, t_s: float) -> int:
    """Foxglove time [ns] of mission time ``t_s`` [s]: ``time_base_ns`` + t_s."""
    return int(time_base_ns) + round(float(t_s) * 1e9)


def stamp(time_base_ns: int, t_s: float) -> Timestamp:
    """The Foxglove timestamp of mission time ``t_s`` [s]."""
    ns = time_ns(time_base_ns, t_s)
    return Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)


def group_rgb(group_id: int) -> tuple[float, float, float]:
    """The colour of a group (grey for no group, a negative id)."""
    return _GREY if group_id < 0 else PALETTE[int(group_id) % len(PALETTE)]


def _color(rgb: tuple[float, float, float], a: float = 1.0) -> Color:
    return Color(r=rgb[0], g=rgb[1], b=rgb[2], a=a)


def _pose(x: float, y: float, z: float, yaw_rad: float = 0.0) -> Pose:
    return Pose(position=Vector3(x=float(x), y=float(y), z=float(z)),
                orientation=Quaternion(x=0.0, y=0.0, z=math.sin(0.5 * yaw_rad),
                                       w=math.cos(0.5 * yaw_rad)))


def _point(p: Sequence[float], z: float = VEHICLE_Z_M) -> Point3:
    return Point3(x=float(p[0]), y=float(p[1]), z=z)


def _meta(**kv: object) -> list[KeyValuePair]:
    return [KeyValuePair(key=k, value=str(v)) for k, v in kv.items()]


def _finite(v: float) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None


# ---------------------------------------------------------------- conversions


def obstacle_entity(o: Obstacle, t_s: float, ts: Timestamp) -> SceneEntity:
    """A box at the obstacle's place at ``t_s``; radio blockers red and taller."""
    c = o.center_at(t_s)
    height = BLOCKER_HEIGHT_M if o.blocks_radio else OBSTACLE_HEIGHT_M
    rgb = _RED if o.blocks_radio else _GREY
    name = o.name or f"o{o.obstacle_id}"
    return SceneEntity(
        timestamp=ts, frame_id=FRAME_ID, id=f"obstacle/{o.obstacle_id}",
        cubes=[CubePrimitive(pose=_pose(c[0], c[1], 0.5 * height, o.rotation_rad),
                             size=Vector3(x=float(o.size_m[0]), y=float(o.size_m[1]), z=height),
                             color=_color(rgb, 0.8))],
        texts=[TextPrimitive(pose=_pose(c[0], c[1], height + 0.3), billboard=True, font_size=14.0,
                             scale_invariant=True, color=_color(rgb), text=name)],
        metadata=_meta(name=name, blocks_radio=o.blocks_radio, moving=o.moving),
    )


def vehicle_entity(m: wire.Telemetry, ts: Timestamp, *, radius_m: float, stale: bool = False,
                   lost: bool = False) -> SceneEntity:
    """A sphere in its group's colour, its id, and its current plan as a line. ``stale``: its
    newest telemetry is older than the step (drawn faded); ``lost``: it left the swarm (grey)."""
    rgb = _GREY if lost else group_rgb(m.group_id)
    alpha = 0.35 if (stale or lost) else 1.0
    d = 2.0 * float(radius_m)
    plan = np.asarray(m.plan_m, dtype=float)
    lines = []
    if len(plan) >= 2 and not lost:
        pts = [_point(m.pos_m), *(_point(p) for p in plan)]
        lines.append(LinePrimitive(type=LinePrimitiveLineType.LineStrip, thickness=0.08,
                                   points=pts, color=_color(rgb, 0.8 * alpha)))
    label = f"{m.sender}" + (" lost" if lost else "")
    return SceneEntity(
        timestamp=ts, frame_id=FRAME_ID, id=f"vehicle/{m.sender}",
        spheres=[SpherePrimitive(pose=_pose(m.pos_m[0], m.pos_m[1], VEHICLE_Z_M),
                                 size=Vector3(x=d, y=d, z=d), color=_color(rgb, alpha))],
        lines=lines,
        texts=[TextPrimitive(pose=_pose(m.pos_m[0], m.pos_m[1], VEHICLE_Z_M + d), billboard=True,
                             font_size=14.0, scale_invariant=True, color=_color(rgb), text=label)],
        metadata=_meta(vehicle=m.sender, group=m.group_id, epoch=m.epoch, mode=m.mode,
                       step=m.step, stale=stale, lost=lost),
    )


def radio_links(positions_m: Mapping[int, np.ndarray], obstacles: Iterable[Obstacle], t_s: float,
                range_m: float) -> list[tuple[int, int, bool]]:
    """``(i, j, blocked)`` for every pair i < j within ``range_m``; ``blocked`` where a
    radio-blocking obstacle (at ``t_s``) cuts the straight line between them."""
    blockers = tuple(o for o in obstacles if o.blocks_radio)
    ids = sorted(positions_m)
    out = []
    for a, i in enumerate(ids):
        for j in ids[a + 1:]:
            pi, pj = np.asarray(positions_m[i], float), np.asarray(positions_m[j], float)
            if float(np.hypot(*(pj - pi))) <= range_m:
                out.append((i, j, not line_of_sight(pi, pj, blockers, t_s)))
    return out


def links_entity(links: Sequence[tuple[int, int, bool]], positions_m: Mapping[int, np.ndarray],
                 ts: Timestamp) -> SceneEntity:
    """The links as two line lists: open ones green, blocked ones red."""
    lines = []
    for blocked, rgb, width in ((False, _LINK_OK, 0.03), (True, _RED, 0.05)):
        pts = [_point(positions_m[k], VEHICLE_Z_M - 0.1)
               for i, j, b in links if b == blocked for k in (i, j)]
        if pts:
            lines.append(LinePrimitive(type=LinePrimitiveLineType.LineList, thickness=width,
                                       points=pts, color=_color(rgb, 0.7)))
    return SceneEntity(timestamp=ts, frame_id=FRAME_ID, id="radio_links", lines=lines,
                       metadata=_meta(links=len(links),
                                      blocked=sum(1 for *_, b in links if b)))


def targets_entity(scenario: Scenario, assignments: Mapping[int, wire.Assignment],
                   ts: Timestamp) -> SceneEntity:
    """The goal (a flat disc of the arrival tolerance, labelled) and the destinations: each
    assigned slot in its group's colour, else the scenario's formation slots at the goal."""
    g = scenario.goal.center
    tol = max(float(scenario.goal.arrival_tolerance_m), 0.1)
    cylinders = [CylinderPrimitive(pose=_pose(g[0], g[1], 0.02),
                                   size=Vector3(x=2 * tol, y=2 * tol, z=0.04),
                                   bottom_scale=1.0, top_scale=1.0,
                                   color=_color((1.0, 0.84, 0.0), 0.6))]
    texts = [TextPrimitive(pose=_pose(g[0], g[1], 0.5), billboard=True, font_size=14.0,
                           scale_invariant=True, color=_color((1.0, 0.84, 0.0)), text="goal")]
    if assignments:
        slots = [(a.destination_m, group_rgb(a.group_id)) for _, a in sorted(assignments.items())]
    else:
        slots = [(p, _GREY) for p in scenario.goal_positions()]
    d = float(scenario.vehicles.radius_m)
    for p, rgb in slots:
        cylinders.append(CylinderPrimitive(pose=_pose(p[0], p[1], 0.05),
                                           size=Vector3(x=2 * d, y=2 * d, z=0.1),
                                           bottom_scale=1.0, top_scale=1.0, color=_color(rgb, 0.5)))
    return SceneEntity(timestamp=ts, frame_id=FRAME_ID, id="targets", cylinders=cylinders,
                       texts=texts, metadata=_meta(destinations=len(slots)))


@dataclass(frozen=True)
class StepView:
    """What one scene shows: the step, its time, the newest telemetry of every vehicle drawn
    (``fresh``: those of this step), the obstacles and the assignments."""

    step: int
    t_s: float
    telemetry: Mapping[int, wire.Telemetry]
    fresh: frozenset[int]
    lost: frozenset[int]
    obstacles: tuple[Obstacle, ...]
    assignments: Mapping[int, wire.Assignment]


def scene_update(view: StepView, scenario: Scenario, time_base_ns: int) -> SceneUpdate:
    """The complete scene of one step: everything older deleted, every entity anew."""
    ts = stamp(time_base_ns, view.t_s)
    entities = [obstacle_entity(o, view.t_s, ts) for o in view.obstacles]
    radius = float(scenario.vehicles.radius_m)
    for i, m in sorted(view.telemetry.items()):
        entities.append(vehicle_entity(m, ts, radius_m=radius, stale=i not in view.fresh,
                                       lost=i in view.lost))
    flying = {i: np.asarray(m.pos_m, float) for i, m in view.telemetry.items()
              if i not in view.lost}
    links = radio_links(flying, view.obstacles, view.t_s, float(scenario.radio.range_m))
    entities.append(links_entity(links, flying, ts))
    entities.append(targets_entity(scenario, view.assignments, ts))
    return SceneUpdate(deletions=[SceneEntityDeletion(timestamp=ts,
                                                      type=SceneEntityDeletionType.All)],
                       entities=entities)


def telemetry_record(m: wire.Telemetry) -> dict:
    """The plot record of one telemetry message (:data:`TELEMETRY_SCHEMA`)."""
    return {
        "vehicle": int(m.sender), "t_s": float(m.t_s), "step": int(m.step), "mode": m.mode,
        "group_id": int(m.group_id), "epoch": int(m.epoch),
        "x_m": _finite(m.pos_m[0]), "y_m": _finite(m.pos_m[1]),
        "speed_mps": _finite(np.hypot(*m.vel_mps)),
        "update_ms": _finite(m.update_ms), "prediction_ms": _finite(m.prediction_ms),
        "coordination_ms": _finite(m.coordination_ms), "waiting_ms": _finite(m.waiting_ms),
        "primal_residual": _finite(m.primal_residual), "dual_residual": _finite(m.dual_residual),
        "fitness_deg": _finite(m.fitness_deg), "slack": _finite(m.slack),
        "neighbours": len(m.neighbours), "solver_status": m.solver_status,
        "arrived": bool(m.arrived),
    }


def _groups_text(groups: Iterable[Iterable[int]]) -> str:
    return " | ".join(",".join(map(str, g)) for g in groups)


def event_log(t_s: float, text: str, time_base_ns: int, level: LogLevel = LogLevel.Info) -> Log:
    return Log(timestamp=stamp(time_base_ns, t_s), level=level, message=text, name=LOG_NAME)


def assignment_text(epoch: int, assignments: Iterable[wire.Assignment]) -> str:
    """``epoch 2 assigned: group 0 (0,1,2,3) to (30.0, 2.5); group 4 (4,5) to (...)``."""
    groups: dict[int, wire.Assignment] = {}
    for a in assignments:
        groups.setdefault(a.group_id, a)
    parts = [f"group {g} ({','.join(map(str, a.members))}) to "
             f"({a.group_center_m[0]:.1f}, {a.group_center_m[1]:.1f})"
             for g, a in sorted(groups.items())]
    return f"epoch {epoch} assigned: " + "; ".join(parts)


# ---------------------------------------------------------------- the tracker


@dataclass(frozen=True)
class Output:
    """One message to publish: on ``topic``, at mission time ``t_s``; ``message`` is a Foxglove
    message (scene, log) or a JSON record (telemetry)."""

    topic: str
    t_s: float
    message: object


class SceneTracker:
    """Turns the swarm's messages, in arrival order, into Foxglove outputs (no I/O, one thread).

    ``time_base_ns``: the Foxglove time of mission time 0; None: taken at the first message as
    ``clock_ns()`` minus its mission time (a live view). ``key``: the swarm key raw samples
    are verified with (:meth:`feed_sample`).
    """

    def __init__(self, scenario: Scenario, *, time_base_ns: int | None = None,
                 key: SwarmKey | None = None, clock_ns: Callable[[], int] = time.time_ns) -> None:
        self.scenario = scenario
        self.time_base_ns = time_base_ns
        self.key = key
        self._clock_ns = clock_ns
        self._steps: dict[int, dict[int, wire.Telemetry]] = {}
        self._reports: dict[int, dict[int, wire.GroupReport]] = {}
        self._latest: dict[int, wire.Telemetry] = {}
        self._world: wire.WorldMsg | None = None
        self._assignments: dict[int, wire.Assignment] = {}
        self._epoch_reported = -1
        self._partition: Partition | None = None
        self._alive: set[int] = set()
        self._lost: set[int] = set()
        self._done_step = -1
        self._t_s = 0.0
        self.scenes = 0
        self.dropped = 0  # samples not decodable (or not verifiable under the key)

    # ------------------------------------------------------------ inputs

    def feed_sample(self, key_expr: str, payload: bytes) -> list[Output]:
        """A raw data sample: decoded (and verified, with a key), checked against its key."""
        try:
            parsed = wire.parse_key(key_expr)
            if parsed.kind not in USED_KINDS:
                return []  # ADMM traffic and states: not shown (telemetry has the positions)
            msg = wire.decode(payload, key=self.key).msg
        except DecodeError as e:
            self.dropped += 1
            log.debug("dropped sample on %s: %s", key_expr, e)
            return []
        if not wire.key_matches_message(parsed, msg):
            self.dropped += 1
            return []
        return self.on_message(msg)

    def on_message(self, msg: object) -> list[Output]:
        """A decoded wire message (of any type; those not shown are ignored)."""
        if not isinstance(msg, wire.MESSAGE_TYPES):
            return []
        if self.time_base_ns is None and msg.t_s >= 0.0:
            self.time_base_ns = self._clock_ns() - time_ns(0, msg.t_s)
        if isinstance(msg, wire.Telemetry):
            return self._on_telemetry(msg)
        if isinstance(msg, wire.GroupReport):
            if msg.step > self._done_step:
                self._reports.setdefault(msg.step, {})[msg.sender] = msg
        elif isinstance(msg, wire.WorldMsg):
            self._world = msg
        elif isinstance(msg, wire.Assignment):
            old = self._assignments.get(msg.receiver)
            if old is None or msg.epoch > old.epoch:
                self._assignments[msg.receiver] = msg
        return []

    def on_alive(self, ident: str, alive: bool) -> list[Output]:
        """A liveliness change of token ``alive/<ident>`` (a vehicle or the ground station)."""
        if not ident.isdigit() or len(ident) > 6:
            return []
        i = int(ident)
        if i == wire.GROUND_ID:
            what = "ground station"
        elif wire.is_agent_id(i):
            what = f"vehicle {i}"
        else:
            return []
        if alive:
            back = i in self._lost
            self._alive.add(i)
            self._lost.discard(i)
            return [self._event(f"{what} back")] if back else []
        if i not in self._alive:
            return []
        self._alive.discard(i)
        self._lost.add(i)
        return [self._event(f"{what} lost", LogLevel.Warning)]

    def flush(self) -> list[Output]:
        """The scenes of every step still open (end of a recording)."""
        out: list[Output] = []
        for k in sorted(self._steps):
            out += self._close(k)
        return out

    # ------------------------------------------------------------ internals

    def _base(self) -> int:
        return self.time_base_ns if self.time_base_ns is not None else 0

    def _event(self, text: str, level: LogLevel = LogLevel.Info, t_s: float | None = None) -> Output:
        t = self._t_s if t_s is None else t_s
        return Output(EVENTS_TOPIC, t, event_log(t, text, self._base(), level))

    def _on_telemetry(self, m: wire.Telemetry) -> list[Output]:
        out = [Output(telemetry_topic(m.sender), m.t_s, telemetry_record(m))]
        if m.step < 0 or m.step <= self._done_step:
            return out  # no step, or too late for its scene
        self._steps.setdefault(m.step, {})[m.sender] = m
        expected = (set(range(self.scenario.vehicles.count)) | set(self._latest) | {m.sender}
                    | (self._alive - {wire.GROUND_ID})) - self._lost
        for k in sorted(self._steps):
            if set(self._steps[k]) >= expected or max(self._steps) >= k + LATE_STEPS:
                out += self._close(k)
            else:
                break
        return out

    def _close(self, k: int) -> list[Output]:
        step = self._steps.pop(k)
        reports = self._reports.pop(k, {})
        for old in [s for s in self._reports if s < k]:
            del self._reports[old]
        self._done_step = k
        for i, m in step.items():
            self._latest[i] = m
        t_s = max(m.t_s for m in step.values())
        self._t_s = max(self._t_s, t_s)
        out = self._group_events(k, t_s, step, reports)
        out += self._assignment_events(t_s)
        world = self._world
        obstacles = tuple(world.obstacles) if world is not None else \
            self.scenario.obstacles_at_start()
        view = StepView(step=k, t_s=t_s, telemetry=dict(self._latest), fresh=frozenset(step),
                        lost=frozenset(self._lost & set(self._latest)), obstacles=obstacles,
                        assignments=dict(self._assignments))
        self.scenes += 1
        out.append(Output(SCENE_TOPIC, t_s, scene_update(view, self.scenario, self._base())))
        return out

    def _group_events(self, k: int, t_s: float, step: Mapping[int, wire.Telemetry],
                      reports: Mapping[int, wire.GroupReport]) -> list[Output]:
        views = {i: tuple(m.members) for i, m in step.items() if m.members}
        views.update({i: tuple(r.members) for i, r in reports.items()})
        part = agreed_partition(views) if views else None
        if part is None:
            return []
        before, self._partition = self._partition, part
        if before is None:
            return []
        present = {i for g in part for i in g}
        before = normalise_partition([set(g) & present for g in before])
        if before == part:
            return []
        return [self._event(f"{change_kind(before, part)} at step {k}: {_groups_text(part)}",
                            t_s=t_s)]

    def _assignment_events(self, t_s: float) -> list[Output]:
        epochs = [a.epoch for a in self._assignments.values()]
        if not epochs or max(epochs) <= self._epoch_reported:
            return []
        e = max(epochs)
        self._epoch_reported = e
        return [self._event(assignment_text(e, (a for a in self._assignments.values()
                                                if a.epoch == e)), t_s=t_s)]
