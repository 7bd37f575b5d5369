"""Scenarios: frozen, validated configuration loaded from TOML.

A scenario holds the world (bounds and obstacles), the vehicles and their start formation, the
mission goal, the radio model, the planner's parameters and the simulator's. Loading refuses
unknown keys and wrong types; every error is one line naming the file, the field, the value and
what was expected. Built-in scenarios ship inside this package (``onboard/scenarios/*.toml``);
``load_scenario("paper")`` finds one by name, a path works too.

Coordinates: x north, y east [m] (local NED, altitude held) about the mission origin
``world.origin_lat_deg`` / ``origin_lon_deg`` / ``origin_alt_m`` (the mission frame;
``onboard.geo``).
"""

from __future__ import annotations

import dataclasses
import math
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from onboard.errors import ConfigError
from onboard.world import Obstacle

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


# ---------------------------------------------------------------- sections


@dataclass(frozen=True)
class WorldConfig:
    bottom_left: tuple[float, float] = (-10.0, -10.0)
    top_right: tuple[float, float] = (10.0, 10.0)
    # the mission origin: the point on the earth that every scenario coordinate is relative to
    # (local NED about it); each vehicle puts its autopilot's positions into this frame
    # (onboard.geo, onboard.mavlink_adapter)
    origin_lat_deg: float = 47.397742
    origin_lon_deg: float = 8.545594
    origin_alt_m: float = 488.0  # AMSL [m]


@dataclass(frozen=True)
class ObstacleConfig:
    center: tuple[float, float]
    size: tuple[float, float]
    name: str = ""
    rotation_deg: float = 0.0
    velocity: tuple[float, float] = (0.0, 0.0)
    blocks_radio: bool = False


@dataclass(frozen=True)
class FormationConfig:
    center: tuple[float, float] = (0.0, 0.0)
    radius_m: float = 2.0
    # explicit offsets from the centre, one per vehicle; empty means a circle of radius_m
    offsets: tuple[tuple[float, float], ...] = ()


@dataclass(frozen=True)
class VehiclesConfig:
    count: int = 4
    radius_m: float = 0.3
    max_speed_mps: float = 2.0
    max_accel_mps2: float = 2.0
    altitude_m: float = 5.0
    # simulation only: each vehicle starts this far at most from its nominal slot (uniform in a
    # disc of this radius, drawn from sim.seed); the scenario's formation stays the nominal one
    start_jitter_m: float = 0.0
    formation: FormationConfig = field(default_factory=FormationConfig)


@dataclass(frozen=True)
class GoalConfig:
    center: tuple[float, float] = (10.0, 0.0)
    arrival_tolerance_m: float = 0.5
    arrival_speed_mps: float = 0.3


@dataclass(frozen=True)
class RadioConfig:
    """The emulated radio (simulation only); the model is onboard.transport.radio's docstring."""

    emulate: bool = True  # link filter on in simulation; off on real radios
    range_m: float = 20.0
    loss_probability: float = 0.0  # independent loss (in the good state of the burst channel)
    latency_s: float = 0.0  # the least delay of a message [s]
    jitter_s: float = 0.0  # mean (and std) of an exponential delay on top of the latency [s]
    burst_loss_probability: float = 0.0  # share of messages in the bad state (all lost)
    mean_burst_length: float = 5.0  # mean length of a bad period [messages]
    duplicate_probability: float = 0.0  # a message arrives twice (the copy a little later)
    # "app": the application applies loss, delay and duplicates (onboard.transport.radio);
    # "kernel": tc netem on each vehicle's interface does (swarm-sim launch --netns; jitter_s is
    # then netem's uniform spread +- jitter_s) and the application only judges range and line of
    # sight (sim_bridge.netns)
    mode: str = "app"
    rate_kbit: float = 0.0  # kernel mode: rate limit of each vehicle's radio [kbit/s] (0: none)


@dataclass(frozen=True)
class PlannerConfig:
    ts_s: float = 0.2  # planning step and control period [s]
    horizon: int = 20  # N
    admm_iterations: int = 2  # m per control update
    init_iterations: int = 5  # n of Algorithm 2 before the loop
    rho: float = 1.0
    eta: float = 0.01  # input cost weight (eta * k^2 |u_k|^2)
    gamma_z: float = 1.0  # soft formation term in coordination
    goal_weight: float = 2.0  # stage cost towards the destination (per step, [1/m^2])
    terminal_weight: float = 10.0
    max_neighbours: int = 4
    split_hysteresis: int = 3  # control periods a split must persist
    merge_hysteresis: int = 3  # control periods a merge must persist
    warm_start: bool = True
    # true: the duals of an update's last ADMM iteration go with the vehicle's next state, not
    # as a message of their own (one message and one wait per update and neighbour fewer; the
    # same flight unless a link goes down between two updates, which then loses those duals with
    # the state; and every state carries up to max_neighbours entries to every vehicle,
    # which a broadcast radio sends once and a unicast fan-out, a Zenoh router's included, once
    # per receiver: 3.4x the bytes received per vehicle at 48 vehicles)
    duals_in_state: bool = False
    # true: the vehicle's transport threads only queue its states and ADMM messages, and a wait
    # handles them in one burst once all it misses may be in (SwarmBus burst): a message
    # handled alone costs about five times one handled right after another (docs/scale.md);
    # false: each message is handled on the transport thread as it arrives
    burst_receive: bool = True
    backend: str = "qp"  # "qp" | "ipopt"
    qp_solver: str = "piqp"
    hyperplane_updates: int = 1  # QP re-linearisations per prediction
    safety_margin_m: float = 0.15  # extra clearance against corner clipping and tracking error
    slack_weight: float = 1e4  # relaxation of a separation row (from another vehicle's plan)
    # relaxation of an obstacle row: far stiffer than a separation row. An obstacle does not
    # move aside, while each of two vehicles keeps the full clearance from the other's plan, so
    # where the two kinds of row conflict (a vehicle squeezed between a moving obstacle and
    # neighbours whose stale plans carry a margin) the separation rows give way first.
    obstacle_slack_weight: float = 1e6
    # relaxation of the age margin of a separation row (the clearance added because the other's
    # plan is old): cheaper than the clearance itself, so a vehicle squeezed between a fresh and a
    # stale neighbour gives up the stale one's margin before any of the fresh one's clearance
    stale_slack_weight: float = 1e3
    exchange_timeout_s: float = 0.1  # bounded wait for neighbours' messages (real time)
    # the same in lockstep simulation (wall clock): only the last resort against a frozen peer
    # (a gone one is known from its liveliness), so long enough for a live one on a loaded machine,
    # and longer than the lossless Zenoh lease (20 s): a peer that falls silent is then always
    # known gone before a wait gives up on it, and a lockstep flight through a silence repeats
    lockstep_exchange_timeout_s: float = 30.0
    # lockstep: a vehicle still waiting this long [s, wall clock] after its last publish sends its
    # messages of the update again (then after twice as long, ...), against a message the transport lost
    # (onboard.transport.bus); simulated time waits meanwhile, so the flight is the same
    lockstep_resend_s: float = 3.0
    update_budget_fraction: float = 0.6  # real time: all waits of one update within this x ts_s
    position_gain: float = 1.0  # setpoint = planned velocity + gain * position error
    velocity_lead_s: float = 0.2  # planned velocity taken this far ahead (autopilot lag)
    # velocity setpoints [Hz] in real time: one answers each LOCAL_POSITION_NED, asked for at this
    # rate (in lockstep the simulator sends one position per sim.tick_s instead)
    setpoint_rate_hz: float = 50.0
    assignment_delay_steps: int = 3  # an assignment answering step k is flown from step k + this
    cruise_fraction: float = 0.8  # goal reference advances at this fraction of max speed
    guidance_margin_m: float = 0.5  # goal reference bends round blocking obstacles this far out
    escape_tilt_deg: float = 20.0  # qp: tilt of a face plane met head-on (0 = the plain rule)
    # a vehicle unheard (its state, x, duals or report late or lost) for up to this many control
    # periods keeps its place in the formation and the group, flown on its newest plan
    keep_neighbour_steps: int = 5
    # collision avoidance against a plan of age a [s]: clearance + min(a * max_speed, this)
    stale_margin_max_m: float = 0.5
    # a vehicle whose process died flies on at its last velocity this long (the autopilot's
    # offboard-loss failsafe; PX4's COM_OF_LOSS_T is 1 s by default) before it brakes to a hold
    lost_vehicle_coast_s: float = 1.0
    # an alive vehicle whose newest known plan (or position) puts it within radio reach now, but
    # unheard beyond keep_neighbour_steps: its silence is loss, not distance or a blocker, so it is
    # still avoided where that plan takes it, for up to this long after it was last heard [s]
    unheard_avoid_s: float = 5.0
    # the radio hold: a vehicle that heard less than this share of the vehicles it expected to
    # hear (alive and, by what it knows, in radio reach), one sample per vehicle and update over
    # its newest RADIO_WINDOW_SAMPLES, brakes to a hold; it flies on from radio_resume_share.
    # 0 turns the hold off
    radio_hold_share: float = 0.15
    radio_resume_share: float = 0.3
    # ... and one that heard none of the live vehicles in reach for this many updates running
    # (and onboard.core.RADIO_SILENCE_SAMPLES samples) holds at once, without waiting for the
    # share to fall or for the transport to drop the links at its lease's end; 0: off
    radio_silence_updates: int = 3


@dataclass(frozen=True)
class SimConfig:
    physics_rate_hz: float = 200.0
    tick_s: float = 0.05  # lockstep tick; every armed offboard vehicle answers each one
    velocity_tau_s: float = 0.2  # first-order velocity tracking time constant
    offboard_timeout_s: float = 0.5
    autopilot: str = "px4"  # "px4" | "ardupilot"
    seed: int = 0
    disturbance_std_mps2: float = 0.0
    base_port: int = 14540
    gcs_port: int = 0  # 0: no ground-control stream
    position_rate_hz: float = 50.0
    # wall-clock wait for a late vehicle before counting it late: longer than a live vehicle's
    # slowest update on a loaded machine (a lockstep run must not change with the load)
    lockstep_timeout_s: float = 60.0
    start_timeout_s: float = 60.0  # lockstep: wall seconds to wait for all vehicles in offboard
    home_lat_deg: float = 47.397742
    home_lon_deg: float = 8.545594
    home_alt_m: float = 488.0
    world_rate_hz: float = 2.0
    # "shared": every vehicle's LOCAL_POSITION_NED about one origin (sim.home_*), as one EKF
    # origin for all; "per_vehicle": each about its own spawn point, as PX4 multi-vehicle SITL
    local_frame: str = "shared"
    # every vehicle starts on the ground, disarmed, and climbs to vehicles.altitude_m through the
    # autopilot's own takeoff when the operator commands `takeoff` (PX4 only)
    start_on_ground: bool = False
    # swarm-sim launch --cmd: a scripted command is sent this long (simulated) before its time;
    # in lockstep the clock then waits at the command's step for every live vehicle's answer
    command_lead_s: float = 1.0


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str = ""
    swarm_id: str = "swarm"
    world: WorldConfig = field(default_factory=WorldConfig)
    obstacles: tuple[ObstacleConfig, ...] = ()
    vehicles: VehiclesConfig = field(default_factory=VehiclesConfig)
    goal: GoalConfig = field(default_factory=GoalConfig)
    radio: RadioConfig = field(default_factory=RadioConfig)
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    source: str = "<memory>"  # file it was loaded from (not a TOML key)

    # ------------------------------------------------------------ derived views

    def obstacles_at_start(self) -> tuple[Obstacle, ...]:
        """World obstacles with ids in file order, referenced to t = 0."""
        return tuple(
            Obstacle(
                obstacle_id=i,
                center_m=np.array(o.center),
                size_m=np.array(o.size),
                rotation_rad=math.radians(o.rotation_deg),
                velocity_mps=np.array(o.velocity),
                blocks_radio=o.blocks_radio,
                name=o.name or f"obstacle{i}",
                t_ref_s=0.0,
            )
            for i, o in enumerate(self.obstacles)
        )

    def formation_offsets(self, count: int | None = None) -> np.ndarray:
        """Nominal slot offsets (n, 2) [m] from the formation centre."""
        n = self.vehicles.count if count is None else count
        f = self.vehicles.formation
        if f.offsets:
            return np.array(f.offsets[:n], dtype=float)
        return circle_offsets(n, f.radius_m)

    def start_positions(self) -> np.ndarray:
        """Start position of every vehicle (n, 2) [m]."""
        return np.asarray(self.vehicles.formation.center, dtype=float) + self.formation_offsets()

    def goal_positions(self) -> np.ndarray:
        """Each vehicle's slot at the destination, same formation as at the start (n, 2) [m]."""
        return np.asarray(self.goal.center, dtype=float) + self.formation_offsets()


def circle_offsets(n: int, radius_m: float, phase_rad: float = 0.0) -> np.ndarray:
    """``n`` slots evenly on a circle, the first at angle ``phase_rad`` from +x."""
    if n <= 0:
        return np.zeros((0, 2))
    if n == 1:
        return np.zeros((1, 2))
    ang = phase_rad + 2.0 * np.pi * np.arange(n) / n
    return radius_m * np.column_stack([np.cos(ang), np.sin(ang)])


# ---------------------------------------------------------------- validation


_SECTION_TYPES: dict[str, type] = {
    "world": WorldConfig,
    "vehicles": VehiclesConfig,
    "goal": GoalConfig,
    "radio": RadioConfig,
    "planner": PlannerConfig,
    "sim": SimConfig,
}


def _fail(src: str, path: str, value: object, expected: str) -> ConfigError:
    return ConfigError(f"{src}: {path} = {value!r}: expected {expected}")


def _coerce(src: str, path: str, value: object, default: object) -> object:
    """Coerce ``value`` to the type of ``default``; raise ConfigError naming the field."""
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise _fail(src, path, value, "true or false")
        return value
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise _fail(src, path, value, "an integer")
        return value
    if isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise _fail(src, path, value, "a number")
        if not math.isfinite(float(value)):
            raise _fail(src, path, value, "a finite number")
        return float(value)
    if isinstance(default, str):
        if not isinstance(value, str):
            raise _fail(src, path, value, "a string")
        return value
    if isinstance(default, tuple) and path.endswith("offsets"):
        if not isinstance(value, list):
            raise _fail(src, path, value, "a list of [x, y] pairs")
        return tuple(_pair(src, f"{path}[{k}]", v) for k, v in enumerate(value))
    if isinstance(default, tuple):
        return _pair(src, path, value)
    raise _fail(src, path, value, f"a value like {default!r}")


def _pair(src: str, path: str, value: object) -> tuple[float, float]:
    if (
        not isinstance(value, (list, tuple))
        or len(value) != 2
        or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in value)
        or not all(math.isfinite(float(v)) for v in value)
    ):
        raise _fail(src, path, value, "two finite numbers [x, y]")
    return (float(value[0]), float(value[1]))


def _build(src: str, prefix: str, cls: type, table: object) -> Any:
    if not isinstance(table, Mapping):
        raise _fail(src, prefix, table, "a table")
    known = {f.name: f for f in fields(cls)}
    kwargs: dict[str, object] = {}
    for key, value in table.items():
        path = f"{prefix}.{key}" if prefix else key
        if key not in known or key == "source":
            raise ConfigError(
                f"{src}: unknown key {path!r}: expected one of {sorted(k for k in known if k != 'source')}"
            )
        f = known[key]
        if f.name == "formation":
            kwargs[key] = _build(src, path, FormationConfig, value)
            continue
        if f.default is not dataclasses.MISSING:
            default = f.default
        elif f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()
        else:  # required fields of ObstacleConfig
            default = (0.0, 0.0)
        kwargs[key] = _coerce(src, path, value, default)
    try:
        return cls(**kwargs)
    except TypeError as e:
        missing = [n for n, f in known.items() if n not in kwargs and f.default is dataclasses.MISSING
                   and f.default_factory is dataclasses.MISSING]
        raise ConfigError(f"{src}: {prefix or 'scenario'}: missing required key(s) {missing}") from e


def scenario_from_dict(data: Mapping[str, object], source: str = "<memory>") -> Scenario:
    """Build and validate a scenario from a parsed TOML table."""
    kwargs: dict[str, object] = {"source": source}
    top = {f.name for f in fields(Scenario)} - {"source"}
    for key, value in data.items():
        if key not in top:
            raise ConfigError(f"{source}: unknown key {key!r}: expected one of {sorted(top)}")
        if key in ("name", "description", "swarm_id"):
            if not isinstance(value, str):
                raise _fail(source, key, value, "a string")
            kwargs[key] = value
        elif key == "obstacles":
            if not isinstance(value, list):
                raise _fail(source, key, value, "an array of tables [[obstacles]]")
            kwargs[key] = tuple(
                _build(source, f"obstacles[{k}]", ObstacleConfig, v) for k, v in enumerate(value)
            )
        else:
            kwargs[key] = _build(source, key, _SECTION_TYPES[key], value)
    if "name" not in kwargs:
        kwargs["name"] = Path(source).stem
    scenario = Scenario(**kwargs)  # type: ignore[arg-type]
    validate(scenario)
    return scenario


def validate(s: Scenario) -> None:
    """Check ranges and consistency; raise ConfigError naming the field."""
    src = s.source

    def need(cond: bool, path: str, value: object, expected: str) -> None:
        if not cond:
            raise _fail(src, path, value, expected)

    bl, tr = s.world.bottom_left, s.world.top_right
    need(bl[0] < tr[0] and bl[1] < tr[1], "world.top_right", list(tr), f"above and right of bottom_left {list(bl)}")
    for k, o in enumerate(s.obstacles):
        need(o.size[0] > 0 and o.size[1] > 0, f"obstacles[{k}].size", list(o.size), "positive width and height")
    v = s.vehicles
    need(1 <= v.count <= 64, "vehicles.count", v.count, "an integer in [1, 64]")
    need(0.0 < v.radius_m <= 5.0, "vehicles.radius_m", v.radius_m, "a radius in (0, 5] m")
    need(0.0 < v.max_speed_mps <= 30.0, "vehicles.max_speed_mps", v.max_speed_mps, "a speed in (0, 30] m/s")
    need(0.0 < v.max_accel_mps2 <= 30.0, "vehicles.max_accel_mps2", v.max_accel_mps2, "an acceleration in (0, 30] m/s^2")
    need(v.start_jitter_m >= 0.0, "vehicles.start_jitter_m", v.start_jitter_m, "a distance >= 0 m")
    f = v.formation
    need(f.radius_m >= 0.0, "vehicles.formation.radius_m", f.radius_m, "a radius >= 0 m")
    need(not f.offsets or len(f.offsets) >= v.count, "vehicles.formation.offsets", len(f.offsets),
         f"at least vehicles.count = {v.count} offsets")
    need(s.goal.arrival_tolerance_m > 0, "goal.arrival_tolerance_m", s.goal.arrival_tolerance_m, "a tolerance > 0 m")
    r = s.radio
    need(r.range_m > 0, "radio.range_m", r.range_m, "a range > 0 m")
    need(0.0 <= r.loss_probability < 1.0, "radio.loss_probability", r.loss_probability, "a probability in [0, 1)")
    need(0.0 <= r.latency_s <= 5.0, "radio.latency_s", r.latency_s, "a latency in [0, 5] s")
    need(0.0 <= r.jitter_s <= 5.0, "radio.jitter_s", r.jitter_s, "a jitter in [0, 5] s")
    need(0.0 <= r.burst_loss_probability < 1.0, "radio.burst_loss_probability", r.burst_loss_probability,
         "a probability in [0, 1)")
    shortest = 1.0 / (1.0 - r.burst_loss_probability)  # bursts no shorter than independent losses
    need(shortest - 1e-12 <= r.mean_burst_length <= 1000.0, "radio.mean_burst_length", r.mean_burst_length,
         f"a length in [{shortest:.4g}, 1000] messages (at least 1 / (1 - radio.burst_loss_probability))")
    need(0.0 <= r.duplicate_probability < 1.0, "radio.duplicate_probability", r.duplicate_probability,
         "a probability in [0, 1)")
    need(r.mode in ("app", "kernel"), "radio.mode", r.mode, "'app' or 'kernel'")
    need(r.rate_kbit == 0.0 or 8.0 <= r.rate_kbit <= 1e7, "radio.rate_kbit", r.rate_kbit,
         "0 (no limit) or a rate in [8, 1e7] kbit/s")
    need(r.rate_kbit == 0.0 or r.mode == "kernel", "radio.rate_kbit", r.rate_kbit,
         "0 unless radio.mode = 'kernel' (the application radio has no rate limit)")
    p = s.planner
    need(0.0 < p.ts_s <= 2.0, "planner.ts_s", p.ts_s, "a period in (0, 2] s")
    need(2 <= p.horizon <= 100, "planner.horizon", p.horizon, "an integer in [2, 100]")
    need(1 <= p.admm_iterations <= 50, "planner.admm_iterations", p.admm_iterations, "an integer in [1, 50]")
    need(0 <= p.init_iterations <= 100, "planner.init_iterations", p.init_iterations, "an integer in [0, 100]")
    for name in ("rho", "eta", "gamma_z"):
        val = getattr(p, name)
        need(val > 0, f"planner.{name}", val, "a number > 0")
    for name in ("goal_weight", "terminal_weight", "safety_margin_m", "slack_weight",
                 "obstacle_slack_weight", "position_gain", "velocity_lead_s"):
        val = getattr(p, name)
        need(val >= 0, f"planner.{name}", val, "a number >= 0")
    need(0.0 < p.stale_slack_weight <= p.slack_weight, "planner.stale_slack_weight",
         p.stale_slack_weight, "a number > 0 and at most planner.slack_weight")
    need(1 <= p.max_neighbours <= 12, "planner.max_neighbours", p.max_neighbours, "an integer in [1, 12]")
    need(p.split_hysteresis >= 1, "planner.split_hysteresis", p.split_hysteresis, "an integer >= 1")
    need(p.merge_hysteresis >= 1, "planner.merge_hysteresis", p.merge_hysteresis, "an integer >= 1")
    need(p.backend in ("qp", "ipopt"), "planner.backend", p.backend, "'qp' or 'ipopt'")
    need(p.qp_solver in ("piqp", "osqp", "proxqp"), "planner.qp_solver", p.qp_solver, "'piqp', 'osqp' or 'proxqp'")
    need(1 <= p.hyperplane_updates <= 5, "planner.hyperplane_updates", p.hyperplane_updates, "an integer in [1, 5]")
    need(p.exchange_timeout_s > 0, "planner.exchange_timeout_s", p.exchange_timeout_s, "a timeout > 0 s")
    need(0.0 < p.update_budget_fraction <= 1.0, "planner.update_budget_fraction", p.update_budget_fraction, "a fraction in (0, 1]")
    need(p.lockstep_exchange_timeout_s > 0, "planner.lockstep_exchange_timeout_s", p.lockstep_exchange_timeout_s, "a timeout > 0 s")
    need(0.0 < p.lockstep_resend_s <= p.lockstep_exchange_timeout_s, "planner.lockstep_resend_s",
         p.lockstep_resend_s, "a time > 0 s and at most planner.lockstep_exchange_timeout_s")
    need(0 <= p.keep_neighbour_steps <= 50, "planner.keep_neighbour_steps", p.keep_neighbour_steps,
         "an integer in [0, 50] control periods")
    need(0.0 <= p.lost_vehicle_coast_s <= 30.0, "planner.lost_vehicle_coast_s",
         p.lost_vehicle_coast_s, "a time in [0, 30] s")
    need(0.0 <= p.unheard_avoid_s <= 60.0, "planner.unheard_avoid_s", p.unheard_avoid_s,
         "a time in [0, 60] s")
    need(0.0 <= p.radio_hold_share < 1.0, "planner.radio_hold_share", p.radio_hold_share,
         "a share in [0, 1) (0: no radio hold)")
    need(p.radio_hold_share < p.radio_resume_share <= 1.0, "planner.radio_resume_share",
         p.radio_resume_share, "a share above planner.radio_hold_share and at most 1")
    need(0 <= p.radio_silence_updates <= 100, "planner.radio_silence_updates",
         p.radio_silence_updates, "a number of updates in 0..100 (0: off)")
    need(0.0 <= p.stale_margin_max_m <= 10.0, "planner.stale_margin_max_m", p.stale_margin_max_m,
         "a distance in [0, 10] m")
    need(0 <= p.assignment_delay_steps <= 50, "planner.assignment_delay_steps",
         p.assignment_delay_steps, "an integer in [0, 50]")
    need(20.0 <= p.setpoint_rate_hz <= 200.0, "planner.setpoint_rate_hz", p.setpoint_rate_hz, "a rate in [20, 200] Hz (offboard wants a steady stream)")
    need(0.1 <= p.cruise_fraction <= 1.0, "planner.cruise_fraction", p.cruise_fraction, "a fraction in [0.1, 1]")
    need(0.0 <= p.guidance_margin_m <= 10.0, "planner.guidance_margin_m", p.guidance_margin_m, "a margin in [0, 10] m")
    need(0.0 <= p.escape_tilt_deg < 60.0, "planner.escape_tilt_deg", p.escape_tilt_deg, "an angle in [0, 60) deg")
    m = s.sim
    need(100.0 <= m.physics_rate_hz <= 2000.0, "sim.physics_rate_hz", m.physics_rate_hz, "a rate in [100, 2000] Hz")
    need(0.0 < m.tick_s <= 1.0, "sim.tick_s", m.tick_s, "a tick in (0, 1] s")
    ratio = p.ts_s / m.tick_s
    need(abs(ratio - round(ratio)) < 1e-9, "sim.tick_s", m.tick_s, f"a divisor of planner.ts_s = {p.ts_s}")
    need(m.velocity_tau_s > 0, "sim.velocity_tau_s", m.velocity_tau_s, "a time constant > 0 s")
    need(m.offboard_timeout_s > 0, "sim.offboard_timeout_s", m.offboard_timeout_s, "a timeout > 0 s")
    need(m.autopilot in ("px4", "ardupilot"), "sim.autopilot", m.autopilot, "'px4' or 'ardupilot'")
    need(m.seed >= 0, "sim.seed", m.seed, "an integer >= 0")
    need(m.disturbance_std_mps2 >= 0, "sim.disturbance_std_mps2", m.disturbance_std_mps2, "a number >= 0")
    need(1024 <= m.base_port <= 65000, "sim.base_port", m.base_port, "a UDP port in [1024, 65000]")
    need(m.gcs_port == 0 or 1024 <= m.gcs_port <= 65535, "sim.gcs_port", m.gcs_port, "0 (off) or a UDP port")
    need(1.0 <= m.position_rate_hz <= 250.0, "sim.position_rate_hz", m.position_rate_hz, "a rate in [1, 250] Hz")
    need(m.lockstep_timeout_s > 0, "sim.lockstep_timeout_s", m.lockstep_timeout_s, "a timeout > 0 s")
    need(0.0 <= m.command_lead_s <= 60.0, "sim.command_lead_s", m.command_lead_s,
         "a lead in [0, 60] s")
    need(m.start_timeout_s > 0, "sim.start_timeout_s", m.start_timeout_s, "a timeout > 0 s")
    need(-90 <= m.home_lat_deg <= 90, "sim.home_lat_deg", m.home_lat_deg, "a latitude in [-90, 90]")
    need(-180 <= m.home_lon_deg <= 180, "sim.home_lon_deg", m.home_lon_deg, "a longitude in [-180, 180]")
    need(0.0 < m.world_rate_hz <= 50.0, "sim.world_rate_hz", m.world_rate_hz, "a rate in (0, 50] Hz")
    need(m.local_frame in ("shared", "per_vehicle"), "sim.local_frame", m.local_frame,
         "'shared' or 'per_vehicle'")
    need(not m.start_on_ground or m.autopilot == "px4", "sim.start_on_ground", m.start_on_ground,
         "false with sim.autopilot = 'ardupilot' (the ground and takeoff model is PX4's)")
    w = s.world
    need(-89.0 <= w.origin_lat_deg <= 89.0, "world.origin_lat_deg", w.origin_lat_deg, "a latitude in [-89, 89]")
    need(-180.0 <= w.origin_lon_deg <= 180.0, "world.origin_lon_deg", w.origin_lon_deg,
         "a longitude in [-180, 180]")
    need(-1000.0 <= w.origin_alt_m <= 100_000.0, "world.origin_alt_m", w.origin_alt_m,
         "an altitude in [-1000, 100000] m AMSL")
    need(bool(s.swarm_id) and all(ch.isalnum() or ch in "-_" for ch in s.swarm_id), "swarm_id", s.swarm_id,
         "letters, digits, '-' or '_'")


# ---------------------------------------------------------------- loading


def builtin_scenarios() -> list[str]:
    """Names of the scenarios shipped with the package."""
    folder = resources.files("onboard") / "scenarios"
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml"))


def _read_source(name_or_path: str | Path) -> tuple[str, str]:
    """Return (source label, TOML text) of a built-in name or a path."""
    text_name = str(name_or_path)
    path = Path(text_name)
    if path.suffix == ".toml" or path.exists() or "/" in text_name:
        try:
            return str(path), path.read_text(encoding="utf-8")
        except OSError as e:
            raise ConfigError(f"{path}: cannot read scenario file: {e.strerror}") from e
    if text_name in builtin_scenarios():
        res = resources.files("onboard") / "scenarios" / f"{text_name}.toml"
        return f"scenario '{text_name}'", res.read_text(encoding="utf-8")
    raise ConfigError(
        f"unknown scenario {text_name!r}: expected a file path or one of the built-in scenarios "
        f"{builtin_scenarios()}"
    )


def load_scenario(
    name_or_path: str | Path,
    *,
    count: int | None = None,
    overrides: Sequence[str] = (),
) -> Scenario:
    """Load a built-in scenario by name or a TOML file, then apply ``-n`` and ``--set`` overrides.

    ``overrides`` are ``"section.key=value"`` strings with TOML values
    (``planner.rho=1.5``, ``sim.autopilot="ardupilot"`` or ``sim.autopilot=ardupilot``).
    """
    source, text = _read_source(name_or_path)
    return scenario_from_toml(text, source=source, count=count, overrides=overrides)


def scenario_from_toml(
    text: str,
    *,
    source: str = "<memory>",
    count: int | None = None,
    overrides: Sequence[str] = (),
) -> Scenario:
    """Build a scenario from TOML text (e.g. :func:`scenario_to_toml`'s), with the same ``-n``
    and ``--set`` overrides as :func:`load_scenario`; ``source`` names it in errors."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{source}: not valid TOML: {e}") from e
    for item in overrides:
        _apply_override(data, item, source)
    if count is not None:
        data.setdefault("vehicles", {})["count"] = count
    return scenario_from_dict(data, source=source)


def _apply_override(data: dict[str, Any], item: str, source: str) -> None:
    if "=" not in item:
        raise ConfigError(f"--set {item!r}: expected section.key=value")
    key, raw = item.split("=", 1)
    key = key.strip()
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()  # bare strings are allowed: sim.autopilot=ardupilot
    parts = key.split(".")
    if not all(parts):
        raise ConfigError(f"--set {item!r}: expected section.key=value")
    node: Any = data
    for part in parts[:-1]:
        node = node.setdefault(part, {})
        if not isinstance(node, dict):
            raise ConfigError(f"{source}: --set {key}: {part!r} is not a table")
    node[parts[-1]] = value


def scenario_to_dict(s: Scenario) -> dict[str, Any]:
    """A JSON-able dict of every parameter (for summaries and logs)."""
    out = dataclasses.asdict(s)
    return out


# ---------------------------------------------------------------- writing


def scenario_to_toml(s: Scenario) -> str:
    """The scenario as TOML text that loads back equal (every field written, defaults too, so
    that the text keeps its meaning when a later version changes a default):
    ``scenario_from_toml(scenario_to_toml(s), source=s.source) == s``."""
    lines = [f"{name} = {_toml_value(getattr(s, name))}" for name in ("name", "description", "swarm_id")]
    for section in _SECTION_TYPES:
        _toml_table(lines, section, getattr(s, section))
    for o in s.obstacles:
        _toml_table(lines, "obstacles", o, array=True)
    return "\n".join(lines) + "\n"


def _toml_table(lines: list[str], name: str, value: object, *, array: bool = False) -> None:
    """Append ``[name]`` (``[[name]]``) with the dataclass ``value``'s fields; nested
    dataclasses become sub-tables after the plain keys."""
    lines.append("")
    lines.append(f"[[{name}]]" if array else f"[{name}]")
    nested = []
    for f in fields(value):  # type: ignore[arg-type]
        v = getattr(value, f.name)
        if dataclasses.is_dataclass(v):
            nested.append((f.name, v))
        else:
            lines.append(f"{f.name} = {_toml_value(v)}")
    for sub, v in nested:
        _toml_table(lines, f"{name}.{sub}", v)


_TOML_ESCAPES = {'"': '\\"', "\\": "\\\\", "\b": "\\b", "\t": "\\t", "\n": "\\n",
                 "\f": "\\f", "\r": "\\r"}


def _toml_value(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)  # shortest text that reads back as the same double
    if isinstance(v, str):
        body = "".join(
            _TOML_ESCAPES.get(ch) or (f"\\u{ord(ch):04X}" if ord(ch) < 0x20 or ord(ch) == 0x7F else ch)
            for ch in v
        )
        return f'"{body}"'
    if isinstance(v, (tuple, list)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"no TOML form for {type(v).__name__} {v!r}")
