"""The simulator: N point-mass vehicles, each a MAVLink endpoint, the moving world and a referee.

:class:`Simulator` runs one background thread with a single ``select()`` over every vehicle's
socket. Two clock modes:

- real time: simulated time follows the wall clock times ``speed`` from :meth:`Simulator.start`;
  setpoints are applied as they arrive.
- lockstep: simulated time stays frozen at 0 until every vehicle is armed in offboard (PX4) or
  GUIDED (ArduPilot), or until ``sim.start_timeout_s`` wall seconds have passed and none of
  the vehicles still missing is known to be alive (a live one is waited for). Then each tick
  of ``sim.tick_s`` it sends every vehicle one LOCAL_POSITION_NED stamped with the tick's time
  (``time_boot_ms``), waits until every *gating* vehicle (armed, in offboard/guided, not late)
  has answered with a setpoint stamped with that time (a vehicle whose process is known to be
  alive, however long it takes; one not known alive at most ``sim.lockstep_timeout_s`` wall
  seconds: it is then counted late and stops gating until it answers a tick
  again: any tick from the missed one on; a gone one at once), applies the setpoints and
  integrates one tick in physics substeps. Before each tick it asks ``tick_gate`` (when set)
  and waits while it says no: the launcher holds the clock there until every live vehicle has
  answered a scripted command due at that step, and after a blackout or a ground-station
  restart until the process is heard again. The result is deterministic: the same
  scenario, seed and setpoints give the same ground truth.

Vehicles start at the scenario's nominal slots, each moved by up to ``vehicles.start_jitter_m``
(uniform in a disc, drawn from ``sim.seed``): only the physical start changes, a vehicle learns
where it is from its autopilot. ``sim.seed`` also drives the acceleration disturbance.

Other telemetry is sent at its rate on simulated time once the clock runs (wall time before).
The read-only views (``time_s``, ``started``, :meth:`snapshot`, ``referee``, ``late_counts``,
``counters``, :meth:`wait_until`) are safe to call from other threads.
"""

from __future__ import annotations

import bisect
import csv
import json
import logging
import math
import select
import threading
import time
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from onboard.mavlink_signing import SigningKey
from onboard.scenario import Scenario
from onboard.wire import SIM_ID, WorldMsg
from sim_bridge import physics
from sim_bridge.autopilot import Flavour
from sim_bridge.frames import endpoint_frame_fields, vehicle_origins
from sim_bridge.mavlink_endpoint import Clock, EndpointConfig, Kinematics, VehicleEndpoint
from sim_bridge.referee import Referee, RefereeReport

log = logging.getLogger(__name__)

SPEED_LIMIT_FACTOR = 1.5  # the emulated autopilot clips commanded speed at this x max_speed_mps
START_STREAM = 1  # seed word of the start-position draws (vehicles.start_jitter_m)


@dataclass(frozen=True)
class VehicleSnapshot:
    """One vehicle's ground truth [m, m/s, m/s^2; local NED x north, y east]."""

    vehicle_id: int
    pos_m: np.ndarray  # (2,)
    vel_mps: np.ndarray  # (2,)
    acc_mps2: np.ndarray  # (2,)
    armed: bool
    mode: str


TICK_MATCH_S = 1e-6  # a time this close to a tick's is that tick's


def sample_at(times_s: Sequence[float], values: np.ndarray, t_s: float) -> np.ndarray | None:
    """``values`` (one row per time of ``times_s``, ascending) at ``t_s``: the row of a time
    within :data:`TICK_MATCH_S` of it, else linear between the rows of the two times around it;
    None before the first time or after the last. Lockstep updates fall on ticks; real-time
    ones (stamped with the position's time) between them."""
    k = bisect.bisect_left(times_s, t_s - TICK_MATCH_S)
    if k >= len(times_s):
        return None
    if abs(times_s[k] - t_s) <= TICK_MATCH_S:
        return np.array(values[k], dtype=float)
    if k == 0:
        return None
    t0, t1 = times_s[k - 1], times_s[k]
    w = (t_s - t0) / (t1 - t0)
    return (1.0 - w) * np.asarray(values[k - 1], dtype=float) + w * np.asarray(values[k], dtype=float)


class Simulator:
    """Point-mass swarm simulator speaking MAVLink on UDP (see the module docstring)."""

    def __init__(
        self,
        scenario: Scenario,
        *,
        lockstep: bool,
        speed: float = 1.0,
        out_dir: Path | None = None,
        world_publisher: Callable[[WorldMsg], None] | None = None,
        base_port: int | None = None,
        vehicle_gone: Callable[[int], bool] | None = None,
        vehicle_alive: Callable[[int], bool] | None = None,
        vehicle_hosts: Sequence[str] | None = None,
        mavlink_keys: Mapping[int, SigningKey] | None = None,
    ) -> None:
        """``vehicle_gone(i)``: True once vehicle i's process is known to be gone (its Zenoh
        liveliness withdrawn); lockstep stops waiting for it at once instead of after
        ``sim.lockstep_timeout_s``, which is kept long for live vehicles on a busy machine.
        ``vehicle_alive(i)``: True while vehicle i's process is known to be alive (the launcher's
        child process, or its liveliness token); lockstep waits for such a vehicle however long
        it takes (``sim.lockstep_timeout_s`` then only spaces the "still waiting" warnings), so
        a slow, loaded or stopped-and-continued vehicle makes the run slower, never different.
        ``vehicle_hosts[i]``: the address vehicle i's MAVLink goes to (another host or network
        namespace; the sockets then bind every interface), default 127.0.0.1.
        ``mavlink_keys[i]``: vehicle i signs its MAVLink and refuses unsigned or wrongly signed
        messages (a vehicle without a key answers any client)."""
        if not (math.isfinite(speed) and speed > 0):
            raise ValueError(f"speed = {speed!r}: expected a finite factor > 0")
        self.scenario = scenario
        self.lockstep = bool(lockstep)
        self.speed = float(speed)
        self.out_dir = Path(out_dir) if out_dir is not None else None
        self._publisher = world_publisher
        self._gone = vehicle_gone or (lambda _i: False)
        self._alive = vehicle_alive or (lambda _i: False)
        self._waited_live = 0  # lockstep: ticks that waited past the timeout for a live vehicle
        # lockstep: asked before each tick with its time [s]; the tick waits while it says False
        self.tick_gate: Callable[[float], bool] | None = None
        self._gate_held_ticks = 0  # lockstep: ticks held back by tick_gate
        sim = scenario.sim
        self.base_port = sim.base_port if base_port is None else int(base_port)
        self.n = scenario.vehicles.count
        self.flavour = Flavour(sim.autopilot)
        v = scenario.vehicles
        self.params = physics.PhysicsParams(
            velocity_tau_s=sim.velocity_tau_s,
            max_accel_mps2=v.max_accel_mps2,
            max_speed_mps=SPEED_LIMIT_FACTOR * v.max_speed_mps,
            disturbance_std_mps2=sim.disturbance_std_mps2,
        )
        self.subs_per_tick = max(1, round(sim.tick_s * sim.physics_rate_hz))
        self.dt_sub_s = sim.tick_s / self.subs_per_tick
        self.obstacles = scenario.obstacles_at_start()
        self._rng = np.random.default_rng(sim.seed)

        self._pos = scenario.start_positions().astype(float)
        if v.start_jitter_m > 0.0:  # a generator of its own: the disturbance draws stay the same
            start_rng = np.random.default_rng([sim.seed, START_STREAM])
            self._pos = self._pos + physics.start_offsets(start_rng, self.n, v.start_jitter_m)
        self._vel = np.zeros((self.n, 2))
        self._acc = np.zeros((self.n, 2))
        self._vel_sp = np.zeros((self.n, 2))
        self._hold_mask = np.ones(self.n, dtype=bool)
        self._active = np.zeros(self.n, dtype=bool)
        self._hold_pos = np.full((self.n, 2), np.nan)
        self._n_sub = 0
        self._referee = Referee(self.n, v.radius_m, self.obstacles)

        self._lock = threading.RLock()
        self._cond = threading.Condition(self._lock)
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._started = False
        self._frozen_s = 0.0  # wall seconds spent frozen before the clock ran (lockstep)
        self._wall0 = 0.0
        self._error: BaseException | None = None
        self._late = np.zeros(self.n, dtype=bool)
        self._late_counts = [0] * self.n
        self._late_since_ms = [0] * self.n  # tick at which a late vehicle missed its answer
        self._tick_answer: dict[int, tuple[float, float]] = {}  # this tick's answers [m/s]
        self._ticks = 0
        self._counters: Counter[str] = Counter()
        self._gt_times: list[float] = []  # the rows' times, for truth_at's search
        self._gt_rows: list[tuple[float, np.ndarray, np.ndarray, np.ndarray, list[bool], list[str],
                                  list[float]]] = []
        self._next_world_s = 0.0
        self._world_errors_logged = 0

        if self.out_dir is not None:
            self.out_dir.mkdir(parents=True, exist_ok=True)
        epoch = time.time()
        origins = vehicle_origins(scenario, self._pos)  # sim.local_frame (sim_bridge.frames)
        keys = dict(mavlink_keys or {})
        self.endpoints: list[VehicleEndpoint] = []
        try:
            for i in range(self.n):
                cfg = EndpointConfig(
                    vehicle_id=i,
                    flavour=self.flavour,
                    remote_port=self.base_port + i,
                    offboard_timeout_s=sim.offboard_timeout_s,
                    position_rate_hz=sim.position_rate_hz,
                    altitude_m=v.altitude_m,
                    on_ground=sim.start_on_ground,
                    **endpoint_frame_fields(scenario, origins[i]),
                    signing_key=keys.get(i),
                    gcs_port=sim.gcs_port,  # every vehicle streams to the one GCS port
                    # vehicle i on a host of its own (swarm-sim launch --netns): its address
                    **({"remote_host": vehicle_hosts[i], "bind_host": "0.0.0.0"}
                       if vehicle_hosts else {}),
                )
                tlog = self.out_dir / f"vehicle{i}.tlog" if self.out_dir is not None else None
                self.endpoints.append(VehicleEndpoint(cfg, tlog, epoch_unix_s=epoch))
        except OSError:
            for ep in self.endpoints:
                ep.close()
            raise

    # ------------------------------------------------------------ lifecycle

    def start(self) -> None:
        """Start the simulation loop in a background thread."""
        if self._thread is not None:
            raise RuntimeError("Simulator already started")
        self._wall0 = time.monotonic()
        if not self.lockstep:
            self._started = True
        self._thread = threading.Thread(target=self._run, name="swarm-sim", daemon=True)
        self._thread.start()
        log.info("simulator: %d %s vehicle(s), %s, MAVLink to 127.0.0.1:%d..%d", self.n,
                 self.flavour.value, "lockstep" if self.lockstep else f"real time x{self.speed:g}",
                 self.base_port, self.base_port + self.n - 1)

    def stop(self) -> None:
        """Stop the loop, close the sockets and write the run's files (if ``out_dir``)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10.0)
            if self._thread.is_alive():
                log.error("simulator thread did not stop within 10 s")
        for ep in self.endpoints:
            ep.close()
        if self.out_dir is not None:
            self._write_outputs()

    def __enter__(self) -> Simulator:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------ views (thread-safe)

    @property
    def time_s(self) -> float:
        """Simulated time [s]."""
        with self._lock:
            return self._n_sub * self.dt_sub_s

    @property
    def started(self) -> bool:
        """True once the clock runs (lockstep: every vehicle armed in offboard, or timed out)."""
        with self._lock:
            return self._started

    @property
    def error(self) -> BaseException | None:
        """The exception that ended the loop, if any."""
        return self._error

    @property
    def ticks(self) -> int:
        with self._lock:
            return self._ticks

    def snapshot(self) -> tuple[VehicleSnapshot, ...]:
        with self._lock:
            return tuple(
                VehicleSnapshot(
                    vehicle_id=i,
                    pos_m=self._pos[i].copy(),
                    vel_mps=self._vel[i].copy(),
                    acc_mps2=self._acc[i].copy(),
                    armed=ep.autopilot.armed,
                    mode=ep.autopilot.mode,
                )
                for i, ep in enumerate(self.endpoints)
            )

    @property
    def referee(self) -> RefereeReport:
        with self._lock:
            return self._referee.report()

    @property
    def waited_live_ticks(self) -> int:
        """Lockstep ticks that waited longer than ``sim.lockstep_timeout_s`` for a live vehicle."""
        with self._lock:
            return self._waited_live

    @property
    def gate_held_ticks(self) -> int:
        """Lockstep ticks that ``tick_gate`` held back."""
        with self._lock:
            return self._gate_held_ticks

    @property
    def late_counts(self) -> tuple[int, ...]:
        """Per vehicle: lockstep ticks it failed to answer in time."""
        with self._lock:
            return tuple(self._late_counts)

    @property
    def counters(self) -> dict[str, int]:
        """Message counters summed over all vehicles (plus the simulator's own)."""
        with self._lock:
            total: Counter[str] = Counter(self._counters)
            for ep in self.endpoints:
                total.update(ep.counters)
            return dict(total)

    def vehicle_counters(self, i: int) -> dict[str, int]:
        with self._lock:
            return dict(self.endpoints[i].counters)

    def wait_until(self, predicate: Callable[[], bool], timeout_s: float) -> bool:
        """Block until ``predicate()`` is true (re-checked on every loop round); False on timeout."""
        with self._cond:
            return bool(self._cond.wait_for(predicate, timeout=timeout_s))

    def ground_truth(self) -> dict[str, np.ndarray]:
        """Ground truth sampled at every tick: arrays t, id, x, y, vx, vy, ax, ay, armed, mode,
        alt (altitude above home [m]; not in ``ground_truth.csv``)."""
        with self._lock:
            rows = list(self._gt_rows)
        n = self.n
        t = np.repeat([r[0] for r in rows], n)
        pos = np.concatenate([r[1] for r in rows]) if rows else np.zeros((0, 2))
        vel = np.concatenate([r[2] for r in rows]) if rows else np.zeros((0, 2))
        acc = np.concatenate([r[3] for r in rows]) if rows else np.zeros((0, 2))
        return {
            "t": t,
            "id": np.tile(np.arange(n), len(rows)),
            "x": pos[:, 0], "y": pos[:, 1],
            "vx": vel[:, 0], "vy": vel[:, 1],
            "ax": acc[:, 0], "ay": acc[:, 1],
            "armed": np.array([a for r in rows for a in r[4]], dtype=bool),
            "mode": np.array([m for r in rows for m in r[5]], dtype=str),
            "alt": np.array([a for r in rows for a in r[6]], dtype=float),
        }

    def truth_at(self, t_s: float) -> tuple[np.ndarray, np.ndarray] | None:
        """Every vehicle's true position (n, 2) [m] and velocity (n, 2) [m/s] at simulated time
        ``t_s`` (:func:`sample_at`: a tick's own, or linear between the two around it); None
        outside the ticks recorded so far."""
        with self._lock:
            k = bisect.bisect_left(self._gt_times, t_s - TICK_MATCH_S)
            rows = self._gt_rows[max(0, k - 1):k + 1]
        if not rows:
            return None
        times = [r[0] for r in rows]
        pos = sample_at(times, np.stack([r[1] for r in rows]), t_s)
        vel = sample_at(times, np.stack([r[2] for r in rows]), t_s)
        return None if pos is None or vel is None else (pos, vel)

    # ------------------------------------------------------------ loop

    def _clock(self, wall_s: float) -> Clock:
        sim_s = self._n_sub * self.dt_sub_s
        if not self._started:
            frozen = wall_s - self._wall0
            return Clock(sim_s=0.0, ap_s=frozen, sched_s=frozen, wall_s=wall_s)
        return Clock(sim_s=sim_s, ap_s=self._frozen_s + sim_s, sched_s=sim_s, wall_s=wall_s)

    def _kin(self, i: int) -> Kinematics:
        p, v, a = self._pos[i], self._vel[i], self._acc[i]
        return Kinematics(float(p[0]), float(p[1]), float(v[0]), float(v[1]), float(a[0]), float(a[1]))

    def _run(self) -> None:
        try:
            self._publish_world(0.0)
            if self.lockstep:
                self._run_lockstep()
            else:
                self._run_realtime()
        except BaseException as e:
            self._error = e
            log.exception("simulator loop failed: %s", e)
        finally:
            with self._cond:
                self._cond.notify_all()

    def _notify(self) -> None:
        with self._cond:
            self._cond.notify_all()

    def _poll(self, timeout_s: float) -> list[tuple[int, list]]:
        """One select() over all sockets; read (bounded) from every ready one."""
        fds = self.endpoints
        try:
            ready, _, _ = select.select(fds, [], [], max(0.0, timeout_s))
        except (OSError, ValueError):
            if self._stop.is_set():
                return []
            raise
        out: list[tuple[int, list]] = []
        if not ready:
            return out
        wall = time.monotonic()
        with self._lock:
            clock = self._clock(wall)
            for ep in ready:
                i = ep.cfg.vehicle_id
                events = ep.receive(clock, self._kin(i))
                if events:
                    out.append((i, events))
        return out

    def _refresh_intents(self, clock: Clock) -> None:
        for i, ep in enumerate(self.endpoints):
            ep.update(clock)
            it = ep.autopilot.intent(clock.ap_s)
            self._active[i] = it.active
            self._hold_mask[i] = it.hold
            self._vel_sp[i] = it.vel_sp_mps

    def _advance(self, steps: int) -> None:
        """Integrate ``steps`` physics substeps (caller holds the lock)."""
        dt = self.dt_sub_s
        for _ in range(steps):
            hold_cmd, self._hold_pos = physics.hold_command(
                self._pos, self._vel, self._hold_mask & self._active, self._hold_pos, self.params
            )
            cmd = np.where(self._hold_mask[:, None], hold_cmd, self._vel_sp)
            noise = physics.disturbance(self._rng, self.n, self.params)
            if noise is not None:
                noise = np.where(self._active[:, None], noise, 0.0)
            self._pos, self._vel, self._acc = physics.step(
                self._pos, self._vel, cmd, dt, self.params, self._active, noise
            )
            self._n_sub += 1
            self._referee.update(self._n_sub * dt, self._pos, self._acc, dt)

    def _record_tick(self) -> None:
        self._gt_times.append(self._n_sub * self.dt_sub_s)
        self._gt_rows.append((
            self._n_sub * self.dt_sub_s,
            self._pos.copy(), self._vel.copy(), self._acc.copy(),
            [ep.autopilot.armed for ep in self.endpoints],
            [ep.autopilot.mode for ep in self.endpoints],
            [ep.autopilot.alt_m for ep in self.endpoints],
        ))

    def _publish_world(self, t_s: float) -> None:
        if self._publisher is None:
            return
        w = self.scenario.world
        msg = WorldMsg(
            sender=SIM_ID,
            t_s=t_s,
            bottom_left_m=np.array(w.bottom_left),
            top_right_m=np.array(w.top_right),
            # each obstacle with its own reference time (constant velocity since then), not
            # re-referenced to t_s: a vehicle then predicts the same positions bit for bit from
            # whichever world message it happens to hold, which keeps lockstep runs repeatable
            obstacles=tuple(self.obstacles),
        )
        try:
            self._publisher(msg)
            self._counters["world_published"] += 1
        except Exception as e:  # the world feed must never stop the vehicles
            self._counters["world_publish_errors"] += 1
            if self._world_errors_logged < 5:
                self._world_errors_logged += 1
                log.warning("world publisher failed: %s", e)

    def _maybe_publish_world(self, clock: Clock) -> None:
        if clock.sched_s >= self._next_world_s:
            period = 1.0 / self.scenario.sim.world_rate_hz
            self._next_world_s = max(self._next_world_s + period, clock.sched_s)
            self._publish_world(clock.sim_s)

    def _engaged(self, i: int) -> bool:
        """``sim.start_on_ground``: vehicle i's companion answers positions (it has sent a
        setpoint). Such a vehicle gates the lockstep clock on the ground, in its takeoff and after
        its landing too, so that what it does there happens at the same tick in every run."""
        return self.endpoints[i].counters["setpoints"] > 0

    def _all_in_offboard(self) -> bool:
        return all(ep.autopilot.armed and ep.autopilot.external_control for ep in self.endpoints)

    def _begin_clock(self, wall_s: float) -> None:
        self._frozen_s = wall_s - self._wall0
        self._started = True
        self._next_world_s = 0.0
        for ep in self.endpoints:
            ep.reset_schedule()

    # ------------------------------------------------------------ real time

    def _run_realtime(self) -> None:
        last_progress = time.monotonic()
        while not self._stop.is_set():
            wall = time.monotonic()
            with self._lock:
                target = int((wall - self._wall0) * self.speed / self.dt_sub_s)
                while self._n_sub < target:
                    to_tick = self.subs_per_tick - (self._n_sub % self.subs_per_tick)
                    chunk = min(target - self._n_sub, to_tick)
                    self._refresh_intents(self._clock(wall))
                    self._advance(chunk)
                    if self._n_sub % self.subs_per_tick == 0:
                        self._ticks += 1
                        self._record_tick()
                clock = self._clock(wall)
                self._refresh_intents(clock)
                for i, ep in enumerate(self.endpoints):
                    ep.send_due(clock, self._kin(i))
                self._maybe_publish_world(clock)
                next_due = min(ep.next_due_s() for ep in self.endpoints)
                next_sub = (self._n_sub + 1) * self.dt_sub_s
            self._notify()
            wait_sim = max(0.0, min(next_due, next_sub + 4 * self.dt_sub_s) - clock.sim_s)
            self._poll(min(wait_sim / self.speed, 0.02))
            if wall - last_progress >= 5.0:
                last_progress = wall
                self._log_progress()

    # ------------------------------------------------------------ lockstep

    def _run_lockstep(self) -> None:
        sim = self.scenario.sim
        last_progress = start_warn_wall = time.monotonic()
        # frozen phase: wall-clock telemetry at t = 0 until everyone is armed in offboard
        while not self._stop.is_set():
            wall = time.monotonic()
            with self._lock:
                clock = self._clock(wall)
                self._refresh_intents(clock)
                for i, ep in enumerate(self.endpoints):
                    ep.send_due(clock, self._kin(i))
                self._maybe_publish_world(clock)
                if self._all_in_offboard():
                    log.info("lockstep: all %d vehicle(s) armed in offboard after %.1f s; clock starts",
                             self.n, wall - self._wall0)
                    self._begin_clock(wall)
                    break
                if self.scenario.sim.start_on_ground and all(map(self._engaged, range(self.n))):
                    log.info("lockstep: all %d vehicle(s) on the ground answer positions after "
                             "%.1f s; clock starts", self.n, wall - self._wall0)
                    self._begin_clock(wall)
                    break
                if wall - start_warn_wall > sim.start_timeout_s:
                    missing = [ep.cfg.vehicle_id for ep in self.endpoints
                               if not (ep.autopilot.armed and ep.autopilot.external_control)
                               and not (sim.start_on_ground and self._engaged(ep.cfg.vehicle_id))]
                    live = [i for i in missing if self._alive(i)]
                    if live:  # a live vehicle still taking control (a starved one) is waited for
                        start_warn_wall = wall
                        log.warning("lockstep: still waiting for live vehicle(s) %s to take "
                                    "control (%.0f s so far)", live, wall - self._wall0)
                    else:
                        log.warning("lockstep: start timeout %.1f s; starting without vehicle(s) "
                                    "%s armed in offboard", sim.start_timeout_s, missing)
                        self._begin_clock(wall)
                        break
                wait = max(0.0, min(ep.next_due_s() for ep in self.endpoints) - clock.sched_s)
            self._notify()
            self._poll(min(wait, 0.02))
            if wall - last_progress >= 5.0:
                last_progress = wall
                self._log_progress()
        self._notify()

        while not self._stop.is_set():
            if self.tick_gate is not None:
                self._hold_for_gate()
            wall = time.monotonic()
            with self._lock:
                clock = self._clock(wall)
                self._refresh_intents(clock)
                tick_ms = clock.time_boot_ms
                self._record_tick()
                for i, ep in enumerate(self.endpoints):
                    kin = self._kin(i)
                    ep.send_position(clock, kin)
                    ep.send_due(clock, kin, include_position=False)
                self._maybe_publish_world(clock)
            self._notify()
            answered: set[int] = set()
            tick_wall = keepalive_wall = warn_wall = wall
            while not self._stop.is_set():
                with self._lock:
                    gating = [i for i, ep in enumerate(self.endpoints)
                              if ((ep.autopilot.armed and ep.autopilot.external_control)
                                  or (sim.start_on_ground and self._engaged(i)))
                              and not self._late[i] and not self._gone(i)]
                    missing = [i for i in gating if i not in answered]
                now = time.monotonic()
                if not gating:
                    # nobody gates the clock (none in offboard, or all late): run in real time
                    # x speed instead of racing ahead
                    remaining = tick_wall + sim.tick_s / self.speed - now
                    if remaining <= 0:
                        break
                    self._handle_answers(self._poll(min(remaining, 0.25)), tick_ms, answered)
                    continue
                if not missing:
                    break
                if now - warn_wall > sim.lockstep_timeout_s:
                    live = [i for i in missing if self._alive(i)]
                    unknown = [i for i in missing if i not in live]
                    if unknown:  # not known to be alive: counted late, not waited for
                        with self._lock:
                            for i in unknown:
                                self._late[i] = True
                                self._late_since_ms[i] = tick_ms
                                self._late_counts[i] += 1
                        log.warning("lockstep: t=%.2f s: vehicle(s) %s did not answer within "
                                    "%.1f s; not waiting for them until they answer a tick again",
                                    clock.sim_s, unknown, sim.lockstep_timeout_s)
                    if not live:
                        break
                    # a live vehicle is waited for however slow it is: only a warning now and then
                    if warn_wall == tick_wall:
                        self._waited_live += 1
                    warn_wall = now
                    log.warning("lockstep: t=%.2f s: still waiting for live vehicle(s) %s "
                                "(%.0f s so far)", clock.sim_s, live, now - tick_wall)
                    continue
                remaining = sim.lockstep_timeout_s - (now - warn_wall)
                self._handle_answers(self._poll(min(remaining, 0.25)), tick_ms, answered)
                keepalive_wall = self._keepalive(keepalive_wall)
            if self._stop.is_set():
                break
            with self._lock:
                c = self._clock(time.monotonic())
                for i, vel in self._tick_answer.items():
                    if i in answered:
                        self.endpoints[i].autopilot.setpoint(vel, c.ap_s)
                self._tick_answer.clear()
                self._refresh_intents(c)
                self._advance(self.subs_per_tick)
                self._ticks += 1
            self._notify()
            if time.monotonic() - last_progress >= 5.0:
                last_progress = time.monotonic()
                self._log_progress()

    def _hold_for_gate(self) -> None:
        """Lockstep: before sending the next tick, wait until ``tick_gate`` lets its time go
        (the launcher's: a scripted command answered by every live vehicle before the step it
        is flown from, a cut vehicle or a restarted ground station heard again), keeping the heartbeats and the MAVLink links served meanwhile. The gate
        bounds its own wait; it is called outside the lock."""
        gate = self.tick_gate
        t_s = self.time_s
        if gate is None or gate(t_s):
            return
        with self._lock:
            self._gate_held_ticks += 1
        keepalive_wall = time.monotonic()
        while not self._stop.is_set() and not gate(t_s):
            self._poll(0.01)  # the tick was answered already: what comes now is streamed
            keepalive_wall = self._keepalive(keepalive_wall)

    def _keepalive(self, last_wall: float) -> float:
        """While the clock waits: every 0.2 s of wall time send what is due but the position
        (heartbeats), so that the links stay up; returns the time of the latest send."""
        now = time.monotonic()
        if now - last_wall < 0.2:
            return last_wall
        with self._lock:
            c = self._clock(now)
            for i, ep in enumerate(self.endpoints):
                ep.send_due(c, self._kin(i), include_position=False)
        return now

    def _handle_answers(self, events: list[tuple[int, list]], tick_ms: int, answered: set[int]) -> None:
        """Mark who answered the current tick; a late vehicle gates again once it answers any
        tick from the one it missed on (a slow but live client rejoins, then is waited for)."""
        for i, evs in events:
            stamps = [ev.time_boot_ms for ev in evs]
            if tick_ms in stamps:
                answered.add(i)
                # the tick is flown with the answer to it, whatever else the client streams
                self._tick_answer[i] = next(ev.vel_mps for ev in reversed(evs)
                                            if ev.time_boot_ms == tick_ms)
            with self._lock:
                if self._late[i] and max(stamps) >= self._late_since_ms[i]:
                    self._late[i] = False
                    log.info("lockstep: vehicle %d answers again (tick %.2f s) at t=%.2f s",
                             i, max(stamps) / 1000, tick_ms / 1000)

    def _log_progress(self) -> None:
        with self._lock:
            armed = sum(ep.autopilot.armed for ep in self.endpoints)
            ext = sum(ep.autopilot.armed and ep.autopilot.external_control for ep in self.endpoints)
            t = self._n_sub * self.dt_sub_s
            late = sum(self._late_counts)
            modes = ",".join(sorted({ep.autopilot.mode for ep in self.endpoints}))
        log.info("sim t=%.1f s (%s): %d/%d armed, %d in offboard/guided, modes %s, late ticks %d",
                 t, "running" if self._started else "waiting for vehicles", armed, self.n, ext,
                 modes, late)

    # ------------------------------------------------------------ outputs

    def _write_outputs(self) -> None:
        assert self.out_dir is not None
        gt = self.ground_truth()
        path = self.out_dir / "ground_truth.csv"
        with path.open("w", newline="", encoding="utf-8") as fh:
            w = csv.writer(fh)
            w.writerow(["t", "id", "x", "y", "vx", "vy", "ax", "ay", "armed", "mode"])
            for k in range(len(gt["t"])):
                w.writerow([
                    f"{gt['t'][k]:.3f}", int(gt["id"][k]),
                    repr(float(gt["x"][k])), repr(float(gt["y"][k])),
                    repr(float(gt["vx"][k])), repr(float(gt["vy"][k])),
                    repr(float(gt["ax"][k])), repr(float(gt["ay"][k])),
                    int(gt["armed"][k]), gt["mode"][k],
                ])
        report = self.referee.to_dict()
        report["late_counts"] = list(self.late_counts)
        report["ticks"] = self.ticks
        report["sim_time_s"] = self.time_s
        report["counters"] = self.counters
        (self.out_dir / "collisions.json").write_text(json.dumps(report, indent=2), encoding="utf-8")
        log.info("simulator: wrote %s and collisions.json to %s", path.name, self.out_dir)
