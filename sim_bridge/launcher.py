"""``swarm-sim launch``: fly a whole mission and leave everything needed to judge it.

The launcher runs the simulator in its own process and starts, as child processes, the
recorder, the ground-station controller and one onboard process per vehicle, each with its own
log. It supervises them (a child that dies unexpectedly is reported with the tail of its log),
shows a progress line, injects faults (``--kill I@T``), stops everything cleanly, and writes the
run folder: ``summary.json``, ``traffic.mcap``, ``vehicle<i>.tlog``, ``ground_truth.csv``,
``trajectories.png`` and ``logs/``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from onboard import wire
from onboard.errors import ConfigError
from onboard.scenario import Scenario, load_scenario, scenario_to_dict

log = logging.getLogger(__name__)


# ---------------------------------------------------------------- arguments


@dataclass(frozen=True)
class KillSpec:
    agent_id: int
    t_s: float


def parse_kill(text: str) -> KillSpec:
    try:
        i, t = text.split("@", 1)
        spec = KillSpec(int(i), float(t))
    except ValueError as e:
        raise ConfigError(f"--kill {text!r}: expected ID@SECONDS, e.g. 3@12") from e
    if spec.agent_id < 0 or not math.isfinite(spec.t_s) or spec.t_s < 0:
        raise ConfigError(f"--kill {text!r}: expected a vehicle id >= 0 and a time >= 0 s")
    return spec


def add_launch_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", default="paper")
    p.add_argument("-n", "--count", type=int, default=None)
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--lockstep", action="store_true", help="deterministic lockstep simulation")
    p.add_argument("--speed", type=float, default=1.0, help="real-time factor when not lockstep")
    p.add_argument("--out", default=None, help="run folder (default runs/<scenario>-<time>)")
    p.add_argument("--seed", type=int, default=None, help="override sim.seed")
    p.add_argument("--kill", action="append", default=[], metavar="I@T",
                   help="SIGKILL onboard process I at simulated time T (repeatable)")
    p.add_argument("--timeout", type=float, default=None,
                   help="simulated seconds before giving up (default from the scenario size)")
    p.add_argument("--wall-timeout", type=float, default=1800.0, help="wall seconds cap")
    p.add_argument("--no-gs", action="store_true", help="fly without the ground station")
    p.add_argument("--no-report", action="store_true", help="skip trajectories.png")
    p.add_argument("--zenoh-base-port", type=int, default=None,
                   help="base TCP port of the Zenoh mesh on this machine")
    p.add_argument("--base-port", type=int, default=None, help="MAVLink base port (sim.base_port)")
    p.add_argument("--key", default=None, help="pre-shared swarm key file for every process")
    p.add_argument("--log-level", default="INFO")
    p.add_argument("--quiet", action="store_true", help="no progress line")


# ---------------------------------------------------------------- children


def _die_with_parent() -> None:
    """In the child before exec: ask Linux to send SIGTERM if the launcher dies, so that no
    orphan survives even a SIGKILLed launcher (best effort elsewhere)."""
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


@dataclass
class Child:
    name: str
    argv: list[str]
    log_path: Path
    proc: subprocess.Popen | None = None
    expected_exit: bool = False
    reported: bool = False
    cpu_s: float = 0.0  # user + system CPU time, last read while the process lived

    def sample_cpu(self) -> None:
        """Read the process's CPU time from /proc (Linux; elsewhere it stays 0)."""
        if not self.alive():
            return
        try:
            fields = Path(f"/proc/{self.proc.pid}/stat").read_text().rsplit(")", 1)[1].split()
            self.cpu_s = (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
        except (OSError, ValueError, IndexError):
            pass

    def start(self, env: dict[str, str]) -> None:
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        fh = open(self.log_path, "wb")  # noqa: SIM115 - kept open for the child's lifetime
        self.proc = subprocess.Popen(
            self.argv, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env,
            start_new_session=True, preexec_fn=_die_with_parent,
        )
        fh.close()

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def tail(self, lines: int = 15) -> str:
        try:
            text = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join(text[-lines:])

    def signal(self, sig: int) -> None:
        if self.alive():
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, sig)


# ---------------------------------------------------------------- what the launcher observes


@dataclass
class Observer:
    """Collects the vehicles' telemetry and group reports from Zenoh during the run."""

    n: int
    telemetry: dict[int, list[wire.Telemetry]] = field(default_factory=dict)
    last_telemetry: dict[int, wire.Telemetry] = field(default_factory=dict)
    partitions: list[tuple[int, float, tuple[tuple[int, ...], ...]]] = field(default_factory=list)
    _reports: dict[int, dict[int, wire.GroupReport]] = field(default_factory=dict)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def on_telemetry(self, msg: wire.Telemetry) -> None:
        with self.lock:
            self.telemetry.setdefault(msg.sender, []).append(msg)
            self.last_telemetry[msg.sender] = msg

    def on_group(self, msg: wire.GroupReport) -> None:
        with self.lock:
            step = self._reports.setdefault(msg.step, {})
            step[msg.sender] = msg
            for old in [s for s in self._reports if s < msg.step - 20]:
                del self._reports[old]

    def close_step(self, step: int, alive: set[int]) -> None:
        """Record the partition of a step once every live vehicle reported it."""
        with self.lock:
            reports = self._reports.get(step)
            if not reports or not alive <= set(reports):
                return
            groups = tuple(sorted({tuple(sorted(r.members)) for j, r in reports.items() if j in alive}))
            t = max(r.t_s for r in reports.values())
            members = [i for g in groups for i in g]
            consistent = len(members) == len(set(members)) and set(members) >= alive
            # while a split or merge is being confirmed the views disagree for a step or two; only
            # partitions every vehicle agrees on are recorded
            if consistent and (not self.partitions or self.partitions[-1][2] != groups):
                self.partitions.append((step, t, groups))
            del self._reports[step]

    def steps_pending(self) -> list[int]:
        with self.lock:
            return sorted(self._reports)

    def arrived(self) -> set[int]:
        with self.lock:
            return {i for i, t in self.last_telemetry.items() if t.arrived}

    def arrival_time(self, live: set[int]) -> float | None:
        """The first control-update time at which every vehicle of ``live`` reported itself
        arrived (each by its latest telemetry up to then); None if that never happened."""
        with self.lock:
            series = {i: sorted(self.telemetry.get(i, []), key=lambda m: m.t_s) for i in live}
        if not live or any(not v for v in series.values()):
            return None
        times = sorted({m.t_s for v in series.values() for m in v})
        idx = dict.fromkeys(live, -1)
        for t in times:
            for i, v in series.items():
                while idx[i] + 1 < len(v) and v[idx[i] + 1].t_s <= t:
                    idx[i] += 1
            if all(idx[i] >= 0 and series[i][idx[i]].arrived for i in live):
                return float(t)
        return None


def partition_events(
    partitions: Sequence[tuple[int, float, tuple[tuple[int, ...], ...]]],
) -> list[dict]:
    """Turn the sequence of partitions into split/merge events."""
    events = []
    prev = None
    for _step, t, groups in partitions:
        if prev is not None:
            kind = None
            if len(groups) > len(prev):
                kind = "split"
            elif len(groups) < len(prev):
                kind = "merge"
            elif groups != prev:
                kind = "regroup"
            if kind:
                events.append({"t": round(float(t), 3), "kind": kind,
                               "groups": [list(g) for g in groups]})
        prev = groups
    return events


# ---------------------------------------------------------------- metrics


def formation_scale(pos_m: np.ndarray, nominal_radius_m: float) -> float:
    """Size of the formation relative to the nominal: RMS distance from the centroid over the
    nominal RMS distance of the slots (for a circle, its radius)."""
    if len(pos_m) < 2 or nominal_radius_m <= 0:
        return 1.0
    c = pos_m.mean(axis=0)
    rms = float(np.sqrt(np.mean(np.sum((pos_m - c) ** 2, axis=1))))
    return rms / nominal_radius_m


def _percentile(vals: Sequence[float], q: float) -> float:
    if not vals:
        return float("nan")
    s = sorted(vals)
    return float(s[min(len(s) - 1, int(q * len(s)))])


# ---------------------------------------------------------------- the launcher


class Launcher:
    def __init__(self, scenario: Scenario, args: argparse.Namespace, out_dir: Path) -> None:
        self.scenario = scenario
        self.args = args
        self.out = out_dir
        self.n = scenario.vehicles.count
        self.kills = sorted((parse_kill(k) for k in args.kill), key=lambda k: k.t_s)
        for k in self.kills:
            if k.agent_id >= self.n:
                raise ConfigError(f"--kill {k.agent_id}@{k.t_s}: no vehicle {k.agent_id} "
                                  f"(scenario has {self.n})")
        self.killed: set[int] = set()
        self.children: list[Child] = []
        self.onboard: dict[int, Child] = {}
        self.stop_requested = threading.Event()
        self.zenoh_base = args.zenoh_base_port or 7447
        self.timeout_s = args.timeout or self._default_timeout()
        self.arrival_time: float | None = None

    def _default_timeout(self) -> float:
        start = np.asarray(self.scenario.vehicles.formation.center)
        goal = np.asarray(self.scenario.goal.center)
        dist = float(np.hypot(*(goal - start)))
        return max(60.0, 4.0 * dist / self.scenario.vehicles.max_speed_mps + 30.0)

    # ------------------------------------------------------------ processes

    def _child_argv(self) -> list[tuple[str, list[str]]]:
        py = sys.executable
        common = ["--scenario", str(self.args.scenario), "--log-level", self.args.log_level]
        for o in self.overrides:
            common += ["--set", o]
        key = ["--key", self.args.key] if self.args.key else []
        out = [("recorder", [py, "-m", "onboard.recording", "--swarm-id", self.scenario.swarm_id,
                             "--out", str(self.out / "traffic.mcap"),
                             "--zenoh-base-port", str(self.zenoh_base), "--n-agents", str(self.n)])]
        if not self.args.no_gs:
            out.append(("gs", [py, "-m", "groundstation.cli", "run", *common,
                               "--zenoh-base-port", str(self.zenoh_base), *key]))
        for i in range(self.n):
            argv = [py, "-m", "onboard.cli", "--id", str(i), *common,
                    "--zenoh-base-port", str(self.zenoh_base), *key]
            if self.args.lockstep:
                argv.append("--lockstep")
            # a repeatable run records from the first message and is answered from the first step
            argv += ["--wait-for", "recorder"] + ([] if self.args.no_gs else ["--wait-for", "gs"])
            out.append((f"onboard{i}", argv))
        return out

    @property
    def overrides(self) -> list[str]:
        o = list(self.args.overrides)
        if self.args.count is not None:
            o.append(f"vehicles.count={self.args.count}")
        if self.args.seed is not None:
            o.append(f"sim.seed={self.args.seed}")
        if self.args.base_port is not None:
            o.append(f"sim.base_port={self.args.base_port}")
        return o

    def start_children(self) -> None:
        env = dict(os.environ)
        env["PYTHONUNBUFFERED"] = "1"
        env.setdefault("OMP_NUM_THREADS", "1")
        env.setdefault("OPENBLAS_NUM_THREADS", "1")
        for name, argv in self._child_argv():
            c = Child(name, argv, self.out / "logs" / f"{name}.log")
            c.start(env)
            self.children.append(c)
            if name.startswith("onboard"):
                self.onboard[int(name[len("onboard"):])] = c
        log.info("started %d child processes (logs in %s)", len(self.children), self.out / "logs")

    def check_children(self) -> list[str]:
        problems = []
        for c in self.children:
            if not c.alive() and not c.expected_exit and not c.reported:
                c.reported = True
                code = c.proc.returncode if c.proc else None
                msg = f"{c.name} exited unexpectedly (code {code}); last lines of {c.log_path}:\n{c.tail()}"
                log.error(msg)
                problems.append(msg)
        return problems

    def stop_children(self) -> None:
        for c in self.children:
            c.expected_exit = True
            c.sample_cpu()
        # onboard first (they hold), then the ground station, the recorder last
        order = [c for c in self.children if c.name.startswith("onboard")]
        order += [c for c in self.children if c.name == "gs"]
        order += [c for c in self.children if c.name == "recorder"]
        for group in (order[:-1], order[-1:]):
            for c in group:
                c.signal(signal.SIGTERM)
            deadline = time.monotonic() + 10.0
            for c in group:
                while c.alive() and time.monotonic() < deadline:
                    with contextlib.suppress(subprocess.TimeoutExpired):
                        c.proc.wait(timeout=0.2)
                if c.alive():
                    log.warning("%s did not stop on SIGTERM; SIGKILL", c.name)
                    c.signal(signal.SIGKILL)
                    c.proc.wait(timeout=5.0)

    def kill_agent(self, i: int) -> None:
        c = self.onboard[i]
        log.warning("fault injection: SIGKILL onboard %d at t=%.2f s", i, self.sim.time_s)
        c.expected_exit = True
        c.sample_cpu()
        c.signal(signal.SIGKILL)
        self.killed.add(i)

    # ------------------------------------------------------------ the run

    def run(self) -> dict:
        from onboard.transport.bus import SwarmBus
        from onboard.transport.zenoh_transport import ZenohTransport, mesh_endpoints
        from sim_bridge.simulator import Simulator

        self.out.mkdir(parents=True, exist_ok=True)
        listen, connect = mesh_endpoints(self.zenoh_base, self.n, "sim")
        transport = ZenohTransport.open(listen=listen, connect=connect)
        from onboard.auth import SwarmKey

        bus = SwarmBus(transport, self.scenario.swarm_id, wire.SIM_ID, subscribe_admm=False,
                       key=SwarmKey.load(self.args.key))  # the world must be signed like the rest
        obs = Observer(self.n)
        bus.on(wire.Telemetry, obs.on_telemetry)
        bus.on(wire.GroupReport, obs.on_group)
        bus.start()
        self.sim = Simulator(self.scenario, lockstep=self.args.lockstep, speed=self.args.speed,
                             out_dir=self.out, world_publisher=bus.publish)
        wall0 = time.monotonic()
        problems: list[str] = []
        interrupted = False
        try:
            self.sim.start()
            self.start_children()
            problems = self._supervise(obs, wall0)
        except KeyboardInterrupt:
            interrupted = True
            log.warning("interrupted: stopping every process")
        finally:
            sim_wall = time.monotonic() - (self._t_started_wall or wall0)
            self.stop_children()
            self.sim.stop()
            for step in obs.steps_pending():
                obs.close_step(step, set(range(self.n)) - self.killed)
            bus.close()
            transport.close()
        summary = self._summary(obs, time.monotonic() - wall0, sim_wall, problems, interrupted)
        (self.out / "summary.json").write_text(json.dumps(summary, indent=2, default=_json_default))
        if not self.args.no_report:
            try:
                from groundstation.report import render_report

                render_report(self.out)
            except Exception as e:  # the run is judged by summary.json; the picture is extra
                log.error("could not render trajectories.png: %s", e)
        return summary

    _t_started_wall: float | None = None
    _last_cpu_sample: float = 0.0

    def _cpu_summary(self, sim_s: float) -> dict:
        """CPU seconds per kind of process over the run, and the cores a real-time run needs."""
        import resource

        me = resource.getrusage(resource.RUSAGE_SELF)
        onboard = [c.cpu_s for c in self.onboard.values()]
        other = {c.name: c.cpu_s for c in self.children if not c.name.startswith("onboard")}
        total = me.ru_utime + me.ru_stime + sum(onboard) + sum(other.values())
        return {
            "launcher_and_simulator": round(me.ru_utime + me.ru_stime, 2),
            "onboard_total": round(sum(onboard), 2),
            "onboard_median": round(_percentile(onboard, 0.5), 2) if onboard else None,
            **{k: round(v, 2) for k, v in sorted(other.items())},
            "total": round(total, 2),
            "cores_for_realtime": round(total / sim_s, 2) if sim_s > 0 else None,
            "cores": os.cpu_count(),
        }

    def _supervise(self, obs: Observer, wall0: float) -> list[str]:
        problems: list[str] = []
        last_progress = 0.0
        kills = list(self.kills)
        while not self.stop_requested.is_set():
            self.sim.wait_until(lambda: False, timeout_s=0.1)
            t = self.sim.time_s
            if self._t_started_wall is None and self.sim.started:
                self._t_started_wall = time.monotonic()
            while kills and t >= kills[0].t_s:
                self.kill_agent(kills.pop(0).agent_id)
            live = set(range(self.n)) - self.killed
            for step in obs.steps_pending()[:-1]:
                obs.close_step(step, live)
            arrived = obs.arrived() & live
            problems += self.check_children()
            now = time.monotonic()
            if now - self._last_cpu_sample > 1.0:
                self._last_cpu_sample = now
                for c in self.children:
                    c.sample_cpu()
            if not self.args.quiet and now - last_progress > 2.0:
                last_progress = now
                groups = obs.partitions[-1][2] if obs.partitions else (tuple(range(self.n)),)
                log.info("t=%6.1f s  groups %s  arrived %d/%d  collisions %d  wall %.0f s",
                         t, [len(g) for g in groups], len(arrived), len(live),
                         len(self.sim.referee.collisions), now - wall0)
            if live and arrived >= live:
                self.arrival_time = t
                log.info("every live vehicle arrived at t=%.1f s", t)
                break
            if t >= self.timeout_s:
                log.error("timeout: %.0f simulated seconds", self.timeout_s)
                break
            if now - wall0 > self.args.wall_timeout:
                log.error("wall-clock timeout: %.0f s", self.args.wall_timeout)
                break
            if all(not self.onboard[i].alive() for i in live):
                log.error("every onboard process has exited")
                break
        return problems

    # ------------------------------------------------------------ summary

    def _summary(self, obs: Observer, wall_s: float, sim_wall_s: float, problems: list[str],
                 interrupted: bool) -> dict:
        """Metrics of the run. Everything that lockstep makes repeatable (fitness, effort,
        separation, clearance, formation scale, events, arrival time) is computed from the
        ground truth and the vehicles' telemetry up to the arrival time, so that it does not
        depend on when the launcher happened to notice the arrival."""
        from sim_bridge.referee import Referee

        live_ref = self.sim.referee
        sim_s = float(self.sim.time_s)
        live = set(range(self.n)) - self.killed
        t_arr = obs.arrival_time(live)
        t_end = t_arr if t_arr is not None else sim_s
        arrived = sorted(obs.arrived() & live)
        gt = self.sim.ground_truth()
        ticks = np.unique(gt["t"])
        ticks = ticks[ticks <= t_end + 1e-9]
        dt = self.scenario.sim.tick_s
        ref = Referee(self.n, self.scenario.vehicles.radius_m, self.scenario.obstacles_at_start())
        pos_all = np.column_stack([gt["x"], gt["y"]]).reshape(-1, self.n, 2)
        acc_all = np.column_stack([gt["ax"], gt["ay"]]).reshape(-1, self.n, 2)
        scale_min = math.inf
        nominal = float(np.sqrt(np.mean(np.sum(self.scenario.formation_offsets() ** 2, axis=1))))
        parts = obs.partitions
        for k, t in enumerate(ticks):
            # a killed vehicle's autopilot holds it where it is: it is still judged
            ref.update(float(t), pos_all[k], acc_all[k], dt)
            groups = _groups_at(parts, float(t), self.n)
            members = sorted(set(range(self.n)) - self.killed)
            if len(groups) == 1 and len(members) >= 3 and t > 0:
                scale_min = min(scale_min, formation_scale(pos_all[k][members], nominal))
        cut = ref.report()
        tel = sorted((m for msgs in obs.telemetry.values() for m in msgs if m.t_s <= t_end + 1e-9),
                     key=lambda m: (m.t_s, m.sender))
        update_ms = [m.update_ms for msgs in obs.telemetry.values() for m in msgs]
        # the update without its waits for other vehicles' messages: what the planner computes
        compute_ms = [max(0.0, m.update_ms - m.waiting_ms)
                      for msgs in obs.telemetry.values() for m in msgs]
        per_agent = {}
        for i in range(self.n):
            msgs = [m for m in obs.telemetry.get(i, []) if m.t_s <= t_end + 1e-9]
            per_agent[str(i)] = {
                "arrived": i in arrived,
                "killed": i in self.killed,
                "fitness_deg": math.fsum(m.fitness_deg for m in msgs),
                "control_updates": len(msgs),
                "control_update_ms": {"median": _percentile([m.update_ms for m in msgs], 0.5),
                                      "p95": _percentile([m.update_ms for m in msgs], 0.95)},
                "prediction_ms_median": _percentile([m.prediction_ms for m in msgs], 0.5),
                "waiting_ms_median": _percentile([m.waiting_ms for m in msgs], 0.5),
                "control_effort": float(cut.control_effort[i]),
                "fallbacks": sum(1 for m in msgs if m.solver_status not in ("converged", "max_iterations")),
            }
        counters: dict[str, int] = {}
        for m in obs.last_telemetry.values():
            for k, v in m.counters.items():
                counters[k] = counters.get(k, 0) + int(v)
        messages = {
            "sent": counters.get("sent", 0),
            "received": counters.get("received", 0),
            "dropped_link": sum(v for k, v in counters.items() if k.startswith("dropped_link")),
            "malformed": sum(v for k, v in counters.items() if k.startswith("malformed")),
            "rejected_auth": sum(v for k, v in counters.items() if k.startswith("rejected_auth")),
            "by_counter": counters,
        }
        events = partition_events([p for p in parts if p[1] <= t_end + 1e-9])
        collisions = live_ref.to_dict()["collisions"]
        success = (t_arr is not None and set(arrived) >= live and not collisions
                   and not interrupted)
        return {
            "scenario": self.scenario.name,
            "n_agents": self.n,
            "seed": self.scenario.sim.seed,
            "lockstep": bool(self.args.lockstep),
            "success": success,
            "arrived": arrived,
            "killed": sorted(self.killed),
            "collisions": collisions,
            "min_separation_m": _finite_or_none(cut.min_separation_m),
            "min_obstacle_clearance_m": _finite_or_none(cut.min_obstacle_clearance_m),
            "time_to_destination_s": t_arr,
            "fitness_deg": math.fsum(m.fitness_deg for m in tel),
            "control_effort": float(sum(cut.control_effort)),
            "splits": sum(1 for e in events if e["kind"] == "split"),
            "merges": sum(1 for e in events if e["kind"] == "merge"),
            "events": events,
            "formation_scale_min": None if not math.isfinite(scale_min) else scale_min,
            "control_update_ms": {"median": _percentile(update_ms, 0.5),
                                  "p95": _percentile(update_ms, 0.95)},
            "control_compute_ms": {"median": _percentile(compute_ms, 0.5),
                                   "p95": _percentile(compute_ms, 0.95)},
            "realtime_factor": sim_s / sim_wall_s if sim_wall_s > 0 else None,
            "cpu_s": self._cpu_summary(sim_s),
            "wall_s": wall_s,
            "sim_s": sim_s,
            "metrics_until_s": t_end,
            "messages": messages,
            "late_ticks": list(self.sim.late_counts),
            "whole_run": {"min_separation_m": _finite_or_none(live_ref.min_separation_m),
                          "min_obstacle_clearance_m": _finite_or_none(live_ref.min_obstacle_clearance_m)},
            "problems": problems,
            "per_agent": per_agent,
            "parameters": scenario_to_dict(self.scenario),
        }

def _groups_at(parts, t_s: float, n: int) -> tuple[tuple[int, ...], ...]:
    groups: tuple[tuple[int, ...], ...] = (tuple(range(n)),)
    for _step, t, g in parts:
        if t > t_s:
            break
        groups = g
    return groups


def _finite_or_none(x: float) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, (set, tuple)):
        return list(o)
    if hasattr(o, "__dataclass_fields__"):
        import dataclasses

        return dataclasses.asdict(o)
    return str(o)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="swarm-sim launch", description=__doc__.split("\n\n")[0])
    add_launch_arguments(p)
    return p


def main(argv: Sequence[str] | argparse.Namespace) -> int:
    """Run ``swarm-sim launch``; exit 0 on success (every vehicle not killed arrived, no
    collision), 1 otherwise, 2 on bad arguments."""
    args = argv if isinstance(argv, argparse.Namespace) else build_parser().parse_args(list(argv))
    logging.basicConfig(level=getattr(logging, args.log_level.upper(), logging.INFO),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return _launch(args)
    except ConfigError as e:
        print(f"swarm-sim launch: {e}", file=sys.stderr)
        return 2


def _launch(args: argparse.Namespace) -> int:
    scenario = load_scenario(args.scenario, count=args.count, overrides=_overrides(args))
    out = Path(args.out) if args.out else Path("runs") / f"{scenario.name}-{time.strftime('%Y%m%d-%H%M%S')}"
    launcher = Launcher(scenario, args, out)

    def _on_term(signum, _frame):
        launcher.stop_requested.set()

    signal.signal(signal.SIGTERM, _on_term)
    summary = launcher.run()
    log.info("run folder %s: success=%s arrived=%d/%d collisions=%d splits=%d merges=%d "
             "fitness=%.0f deg t=%.1f s rtf=%.2f",
             out, summary["success"], len(summary["arrived"]), summary["n_agents"],
             len(summary["collisions"]), summary["splits"], summary["merges"],
             summary["fitness_deg"], summary["sim_s"], summary["realtime_factor"] or 0.0)
    return 0 if summary["success"] else 1


def _overrides(args: argparse.Namespace) -> list[str]:
    o = list(args.overrides)
    if args.seed is not None:
        o.append(f"sim.seed={args.seed}")
    if args.base_port is not None:
        o.append(f"sim.base_port={args.base_port}")
    return o
