"""``swarm-sim launch``: fly a whole mission and leave everything needed to judge it.

The launcher runs the simulator in its own process and starts, as child processes, the
recorder, the ground-station controller and one onboard process per vehicle, each with its own
log. It supervises them (a child that dies unexpectedly is reported with the tail of its log),
shows a progress line, injects faults (``--kill I@T``, ``--kill-gs T[:R]``), stops everything
cleanly, and writes the run folder: ``summary.json``, ``traffic.mcap``, ``vehicle<i>.tlog``,
``ground_truth.csv``, ``trajectories.png`` and ``foxglove.mcap`` (unless ``--no-report``),
``logs/`` and ``swarm.key``.

Secure by default: every run makes a new random swarm key, ``<out>/swarm.key`` (mode 0600), and
every process of the run (the simulator's world publisher, the vehicles, the ground station,
the recorder) signs and checks with it. ``--key FILE`` flies with that key instead; ``--no-auth``
flies an open swarm: no key anywhere (``$SWARM_KEY`` is not passed on), and the vehicles and the
ground station are started with ``--insecure``.

The MAVLink links between the simulated autopilots and the vehicles are signed on request:
``--mavlink-signing`` makes a new key per vehicle (``<out>/mavlink/vehicle<i>.key``, mode
0600) and hands it to the simulator and to that vehicle's process; ``--mavlink-key FILE``
gives every vehicle one key (:mod:`onboard.mavlink_signing`).

The library takes typed options: ``launch(LaunchOptions(scenario="tower", lockstep=True))``.
The command line (``swarm-sim launch``, in :mod:`sim_bridge.cli`) parses argv into them;
:meth:`LaunchOptions.to_argv` goes back, for callers that fly a mission in a child process.
"""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import json
import logging
import math
import os
import resource
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from groundstation.commands import CommandIssuer, CommandSpec, parse_command
from groundstation.foxglove_io import FOXGLOVE_FILE, export_recording
from groundstation.report import render_report
from onboard import wire
from onboard.auth import INSECURE_FLAG, SwarmKey, write_key_file
from onboard.core import RADIO_HOLD_CAUSES, initial_mission
from onboard.cpu import median_per_update
from onboard.cpu import read_report as read_cpu_report
from onboard.errors import ConfigError
from onboard.mavlink_signing import SigningKey, write_signing_key
from onboard.planner.grouping import Partition, agreed_partition, group_changes
from onboard.planner.metrics import fitness_term_deg
from onboard.scenario import Scenario, load_scenario, scenario_to_dict
from onboard.transport.bus import SwarmBus
from onboard.transport.zenoh_transport import (
    DEFAULT_BASE_PORT,
    DEFAULT_LEASE_MS,
    LOSSLESS_LEASE_MS,
    ROLE_OFFSETS,
    open_transport,
    role_port,
    router_endpoint,
)
from sim_bridge import netns
from sim_bridge.linkcut import BlackoutSpec, LinkRelay
from sim_bridge.referee import Referee
from sim_bridge.simulator import Simulator, sample_at

log = logging.getLogger(__name__)


# ---------------------------------------------------------------- options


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


@dataclass(frozen=True)
class GsKillSpec:
    """SIGKILL the ground station at simulated time ``t_s``; start it again
    ``restart_after_s`` simulated seconds later (None: never)."""

    t_s: float
    restart_after_s: float | None = None


def parse_kill_gs(text: str) -> GsKillSpec:
    try:
        t, _, after = text.partition(":")
        spec = GsKillSpec(float(t), float(after) if after else None)
    except ValueError as e:
        raise ConfigError(f"--kill-gs {text!r}: expected SECONDS[:RESTART_AFTER], e.g. 8:3") from e
    if not all(math.isfinite(v) and v >= 0 for v in (spec.t_s, spec.restart_after_s or 0.0)):
        raise ConfigError(f"--kill-gs {text!r}: expected times >= 0 s")
    return spec


@dataclass(frozen=True)
class CommandAt:
    """``--cmd "SPEC@T"``: send operator command SPEC (``hold``, ``goto 40 10``...) so that the
    vehicles fly it from simulated time ``t_s`` (the control step of ``t_s``)."""

    spec: CommandSpec
    t_s: float
    text: str = ""


def parse_command_at(text: str) -> CommandAt:
    spec_text, sep, t = text.rpartition("@")
    try:
        if not sep:
            raise ValueError(text)
        t_s = float(t)
    except ValueError as e:
        raise ConfigError(f"--cmd {text!r}: expected COMMAND@SECONDS, e.g. hold@8 or "
                          "'goto 40 10@25'") from e
    if not math.isfinite(t_s) or t_s < 0:
        raise ConfigError(f"--cmd {text!r}: expected a time >= 0 s")
    try:
        spec = parse_command(spec_text)
    except ConfigError as e:
        raise ConfigError(f"--cmd {text!r}: {e}") from e
    return CommandAt(spec, t_s, text)


def command_text(spec: CommandSpec) -> str:
    """The ``--cmd`` text of ``spec`` (without its time)."""
    words = [spec.kind]
    if spec.goal_m is not None:
        words += [repr(float(v)) for v in spec.goal_m]
    if spec.formation:
        words.append(spec.formation)
    return " ".join(words)


_LOG_LEVELS = ("CRITICAL", "FATAL", "ERROR", "WARNING", "WARN", "INFO", "DEBUG", "NOTSET")


def _invalid(name: str, value: object, expected: str) -> ConfigError:
    return ConfigError(f"launch option {name}={value!r}: expected {expected}")


def _is_int(v: object) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def ephemeral_port_range(path: Path = Path("/proc/sys/net/ipv4/ip_local_port_range"),
                         ) -> tuple[int, int] | None:
    """The kernel's range of ports for outgoing connections (``ip_local_port_range``), or None
    where it cannot be read."""
    try:
        lo, hi = (int(v) for v in path.read_text().split())
    except (OSError, ValueError):
        return None
    return lo, hi


def meets_range(first: int, last: int, rng: tuple[int, int] | None) -> bool:
    """True when ports ``first..last`` share a port with ``rng`` (None: an unknown range)."""
    return rng is not None and first <= rng[1] and last >= rng[0]


def warn_if_ephemeral(what: str, first: int, last: int,
                      rng: tuple[int, int] | None = None) -> bool:
    """Warn (and return True) when ports ``first..last`` meet the ephemeral range ``rng``
    (default: the kernel's): any outgoing connection on the machine may then hold one of them,
    and a process of the run fails to listen on it."""
    rng = rng or ephemeral_port_range()
    hit = meets_range(first, last, rng)
    if hit:
        log.warning("%s ports %d..%d overlap the kernel's ephemeral range %d..%d: a listener may "
                    "find its port taken by an outgoing connection ('Address already in use'); "
                    "choose base ports below %d", what, first, last, rng[0], rng[1], rng[0])
    return hit


def _is_seconds(v: object) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0


@dataclass(frozen=True)
class LaunchOptions:
    """What ``swarm-sim launch`` is asked to fly (its command-line flags, typed).

    Validated on construction: a ConfigError (a ValueError) names the field. ``count``, ``seed``
    and ``base_port`` override the scenario's ``vehicles.count``, ``sim.seed`` and
    ``sim.base_port`` (for the launcher and every child); ``overrides`` are ``--set`` strings.
    ``timeout_s`` None: from the scenario's size; ``out`` None: ``runs/<scenario>-<time>``.
    ``key`` None and not ``no_auth``: a random key made for the run (``<out>/swarm.key``).
    """

    scenario: str = "paper"
    count: int | None = None
    overrides: tuple[str, ...] = ()
    lockstep: bool = False
    speed: float = 1.0  # real-time factor when not lockstep
    out: Path | None = None
    seed: int | None = None
    kills: tuple[KillSpec, ...] = ()
    gs_kill: GsKillSpec | None = None  # kill (and restart) the ground station mid-mission
    # vehicles' links to the router cut mid-mission (sim_bridge.linkcut; needs the router)
    blackouts: tuple[BlackoutSpec, ...] = ()
    timeout_s: float | None = None  # simulated seconds before giving up
    wall_timeout_s: float = 1800.0  # wall seconds cap
    ground_station: bool = True
    report: bool = True  # render trajectories.png
    zenoh_base_port: int = DEFAULT_BASE_PORT
    base_port: int | None = None  # MAVLink base port
    key: str | None = None  # swarm key file for every process; None: a new one per run
    no_auth: bool = False  # fly unauthenticated: no key, the children run --insecure
    # MAVLink 2 signing of each vehicle's autopilot link: this key file for every vehicle, or
    # (mavlink_signing) a new key per vehicle and run, OUT/mavlink/vehicle<i>.key
    mavlink_key: str | None = None
    mavlink_signing: bool = False
    netns: bool = False  # every process on its own network namespace (sim_bridge.netns)
    # a Zenoh router for the run, every process its client (see Launcher._start_router); False
    # (--mesh): every process a peer of every other, a full mesh
    router: bool = True
    # fault injection: each vehicle loses this share of its states and ADMM messages on their
    # way out (onboard.transport.faulty), to show that lockstep recovers them by resending
    transport_loss: float = 0.0
    log_level: str = "INFO"
    quiet: bool = False  # no progress line
    commands: tuple[CommandAt, ...] = ()  # operator commands at simulated times (--cmd)

    def __post_init__(self) -> None:
        if not isinstance(self.scenario, str) or not self.scenario:
            raise _invalid("scenario", self.scenario, "a built-in scenario name or a TOML file")
        if self.count is not None and not (_is_int(self.count) and self.count >= 1):
            raise _invalid("count", self.count, "a number of vehicles >= 1")
        if not isinstance(self.overrides, tuple) or not all(isinstance(o, str)
                                                              for o in self.overrides):
            raise _invalid("overrides", self.overrides, 'a tuple of "KEY=VALUE" strings')
        for name, flag in (("lockstep", self.lockstep), ("ground_station", self.ground_station),
                           ("report", self.report), ("quiet", self.quiet),
                           ("no_auth", self.no_auth), ("router", self.router)):
            if not isinstance(flag, bool):
                raise _invalid(name, flag, "True or False")
        if not _is_seconds(self.speed):
            raise _invalid("speed", self.speed, "a finite real-time factor > 0")
        if self.out is not None and not isinstance(self.out, Path):
            raise _invalid("out", self.out, "a Path or None")
        if self.seed is not None and not _is_int(self.seed):
            raise _invalid("seed", self.seed, "an integer or None")
        if not isinstance(self.kills, tuple) or not all(isinstance(k, KillSpec) for k in self.kills):
            raise _invalid("kills", self.kills, "a tuple of KillSpec")
        if self.gs_kill is not None and not (isinstance(self.gs_kill, GsKillSpec)
                                             and self.ground_station):
            raise _invalid("gs_kill", self.gs_kill, "a GsKillSpec (with the ground station) or None")
        if not isinstance(self.blackouts, tuple) or not all(
                isinstance(b, BlackoutSpec) for b in self.blackouts):
            raise _invalid("blackouts", self.blackouts, "a tuple of BlackoutSpec")
        if self.blackouts and not self.router:
            raise _invalid("blackouts", self.blackouts, "none without the router (--router): "
                           "the link cut is a relay between a vehicle and the router")
        if len({b.agent_id for b in self.blackouts}) != len(self.blackouts):
            raise _invalid("blackouts", self.blackouts, "at most one blackout per vehicle")
        if self.timeout_s is not None and not _is_seconds(self.timeout_s):
            raise _invalid("timeout_s", self.timeout_s, "a number of seconds > 0 or None")
        if not _is_seconds(self.wall_timeout_s):
            raise _invalid("wall_timeout_s", self.wall_timeout_s, "a number of seconds > 0")
        if not (_is_int(self.zenoh_base_port) and 1 <= self.zenoh_base_port <= 65535):
            raise _invalid("zenoh_base_port", self.zenoh_base_port, "a TCP port in [1, 65535]")
        if self.base_port is not None and not (_is_int(self.base_port)
                                               and 1024 <= self.base_port <= 65000):
            raise _invalid("base_port", self.base_port, "a UDP port in [1024, 65000] or None")
        if self.key is not None and not isinstance(self.key, str):
            raise _invalid("key", self.key, "a key file name or None")
        if self.no_auth and self.key is not None:
            raise _invalid("no_auth", self.no_auth, "False when a key file is given")
        if self.mavlink_key is not None and not isinstance(self.mavlink_key, str):
            raise _invalid("mavlink_key", self.mavlink_key, "a MAVLink key file name or None")
        if not isinstance(self.mavlink_signing, bool) or (self.mavlink_signing and self.mavlink_key):
            raise _invalid("mavlink_signing", self.mavlink_signing,
                           "True or False (False when a MAVLink key file is given)")
        if not isinstance(self.netns, bool):
            raise _invalid("netns", self.netns, "True or False")
        if not (isinstance(self.transport_loss, (int, float)) and not isinstance(
                self.transport_loss, bool) and 0.0 <= self.transport_loss < 1.0):
            raise _invalid("transport_loss", self.transport_loss, "a share in [0, 1)")
        if not isinstance(self.log_level, str) or self.log_level.upper() not in _LOG_LEVELS:
            raise _invalid("log_level", self.log_level, f"one of {', '.join(_LOG_LEVELS)}")
        if not isinstance(self.commands, tuple) or not all(isinstance(c, CommandAt)
                                                             for c in self.commands):
            raise _invalid("commands", self.commands, "a tuple of CommandAt")

    def scenario_overrides(self) -> list[str]:
        """``overrides`` and the ones ``seed`` and ``base_port`` stand for (``count`` aside)."""
        o = list(self.overrides)
        if self.seed is not None:
            o.append(f"sim.seed={self.seed}")
        if self.base_port is not None:
            o.append(f"sim.base_port={self.base_port}")
        return o

    def to_argv(self) -> list[str]:
        """The ``swarm-sim launch`` arguments that stand for these options (the defaults left
        out): what a caller flying the mission in a child process passes."""
        d = LaunchOptions()
        argv = ["--scenario", self.scenario]
        if self.count is not None:
            argv += ["-n", str(self.count)]
        for o in self.overrides:
            argv += ["--set", o]
        if self.lockstep:
            argv.append("--lockstep")
        if self.speed != d.speed:
            argv += ["--speed", repr(float(self.speed))]
        if self.out is not None:
            argv += ["--out", str(self.out)]
        if self.seed is not None:
            argv += ["--seed", str(self.seed)]
        for k in self.kills:
            argv += ["--kill", f"{k.agent_id}@{float(k.t_s)!r}"]
        if self.gs_kill is not None:
            after = self.gs_kill.restart_after_s
            argv += ["--kill-gs", f"{float(self.gs_kill.t_s)!r}"
                     + ("" if after is None else f":{float(after)!r}")]
        for b in self.blackouts:
            argv += ["--blackout", str(b)]
        if self.timeout_s is not None:
            argv += ["--timeout", repr(float(self.timeout_s))]
        if self.wall_timeout_s != d.wall_timeout_s:
            argv += ["--wall-timeout", repr(float(self.wall_timeout_s))]
        if not self.ground_station:
            argv.append("--no-gs")
        if not self.report:
            argv.append("--no-report")
        if self.zenoh_base_port != d.zenoh_base_port:
            argv += ["--zenoh-base-port", str(self.zenoh_base_port)]
        if self.base_port is not None:
            argv += ["--base-port", str(self.base_port)]
        if self.key is not None:
            argv += ["--key", self.key]
        if self.no_auth:
            argv.append("--no-auth")
        if self.mavlink_key is not None:
            argv += ["--mavlink-key", self.mavlink_key]
        if self.mavlink_signing:
            argv.append("--mavlink-signing")
        if self.netns:
            argv.append("--netns")
        if not self.router:
            argv.append("--mesh")
        if self.transport_loss:
            argv += ["--inject-transport-loss", repr(float(self.transport_loss))]
        if self.log_level != d.log_level:
            argv += ["--log-level", self.log_level]
        if self.quiet:
            argv.append("--quiet")
        for c in self.commands:
            argv += ["--cmd", c.text or f"{command_text(c.spec)}@{float(c.t_s)!r}"]
        return argv


# ---------------------------------------------------------------- children


def _die_with_parent() -> None:
    """In the child before exec: ask Linux to send SIGTERM if the launcher dies, so that no
    orphan survives even a SIGKILLed launcher (best effort elsewhere)."""
    try:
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
    rss_peak_kb: int = 0  # peak resident memory (VmHWM), last read while the process lived
    cpu_at_clock_s: float | None = None  # CPU time when the simulated clock started

    def sample_cpu(self) -> None:
        """Read the process's CPU time and peak resident memory from /proc (Linux; elsewhere
        they stay 0)."""
        if not self.alive():
            return
        try:
            fields = Path(f"/proc/{self.proc.pid}/stat").read_text().rsplit(")", 1)[1].split()
            self.cpu_s = (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
            for line in Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
                if line.startswith("VmHWM:"):
                    self.rss_peak_kb = max(self.rss_peak_kb, int(line.split()[1]))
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


def truth_fitness_deg(
    telemetry: Sequence[wire.Telemetry], ticks_s: np.ndarray, positions_m: np.ndarray,
    offsets: dict[tuple[int, int], dict[int, np.ndarray]],
) -> tuple[float, int]:
    """The paper's fitness [deg] from the ground truth: each control update's term
    (:func:`fitness_term_deg`) with the vehicle's neighbours and offsets of that update (its
    telemetry and the epoch it flew), but the true positions of the vehicle and its neighbours
    at the update's time (``positions_m`` (ticks, n, 2) at ``ticks_s``).

    The telemetry's own ``fitness_deg`` uses where the vehicle believes its neighbours are: a
    neighbour's state of the update if it came, else an older one standing in. Under loss that
    adds the staleness of those beliefs to the formation's error. An update in real time falls
    between two ticks: the positions are interpolated there (:func:`sample_at`). Returns
    (fitness, number of updates left out: no offsets known for their epoch, or a time outside
    the ground truth)."""
    total, missing = 0.0, 0
    n = positions_m.shape[1] if positions_m.ndim == 3 else 0
    times = [float(t) for t in ticks_s]
    for m in telemetry:
        offs = offsets.get((m.sender, m.epoch))
        pos = None if offs is None else sample_at(times, positions_m, m.t_s)
        if pos is None:
            missing += 1
            continue
        nbrs = [j for j in m.neighbours if 0 <= j < n]
        total += fitness_term_deg(pos[m.sender], {j: pos[j] for j in nbrs}, offs)
    return total, missing


# how far the simulator's ground truth may be from what a vehicle judged its arrival on (its
# position and speed at the update, from its autopilot) for the claim to stand: a real-time
# update's time is interpolated between two ticks, and a stamp has millisecond resolution
ARRIVAL_POS_MARGIN_M = 0.1
ARRIVAL_SPEED_MARGIN_MPS = 0.1


@dataclass
class Observer:
    """Collects the vehicles' telemetry and group reports from Zenoh during the run.

    A telemetry's ``arrived`` is a claim. With ``confirm`` (telemetry -> True: the ground truth
    agrees, False: it refutes the claim, None: not known yet), a claim counts for
    :meth:`arrived` and :meth:`arrival_time` only once confirmed, and the refuted ones are
    counted per vehicle (``refuted``): on a swarm without a key anyone can send a vehicle's
    telemetry, and a forged ``arrived`` once ended a campaign mission at 1 s.

    A vehicle sends one telemetry per control update; a further one of the same step (a copy
    sent by someone else on an open swarm: the bus drops only exact repeats) is counted in
    ``duplicates`` and kept out of every figure, so that copies cannot add to the sums."""

    n: int
    telemetry: dict[int, list[wire.Telemetry]] = field(default_factory=dict)
    last_telemetry: dict[int, wire.Telemetry] = field(default_factory=dict)
    partitions: list[tuple[int, float, Partition]] = field(default_factory=list)
    _reports: dict[int, dict[int, wire.GroupReport]] = field(default_factory=dict)
    # (vehicle, epoch) -> its offsets j -> desired p_i - p_j [m], from the assignments
    offsets: dict[tuple[int, int], dict[int, np.ndarray]] = field(default_factory=dict)
    # (vehicle, epoch) -> every destination [m] an assignment of that epoch gave it
    destinations: dict[tuple[int, int], list[np.ndarray]] = field(default_factory=dict)
    confirm: Callable[[wire.Telemetry], bool | None] | None = None
    refuted: dict[int, int] = field(default_factory=dict)
    duplicates: dict[int, int] = field(default_factory=dict)  # vehicle -> further telemetry of a step
    _steps: set[tuple[int, int]] = field(default_factory=set)  # (vehicle, step) telemetry kept
    _verdicts: dict[int, bool] = field(default_factory=dict)  # id(telemetry) -> final verdict
    lock: threading.Lock = field(default_factory=threading.Lock)

    def destinations_of(self, vehicle: int, epoch: int) -> list[np.ndarray]:
        with self.lock:
            return list(self.destinations.get((vehicle, epoch), ()))

    def claims_arrival(self, m: wire.Telemetry) -> bool:
        """``m`` says arrived and (with ``confirm``) the ground truth agrees. Call without
        ``lock`` held: ``confirm`` reads the simulator."""
        if not m.arrived or self.confirm is None:
            return m.arrived
        key = id(m)  # every message stays referenced by ``telemetry``: its id is its own
        with self.lock:
            done = self._verdicts.get(key)
        if done is not None:
            return done
        verdict = self.confirm(m)
        if verdict is None:
            return False  # not yet known (the assignment or the tick not seen yet)
        first = False
        with self.lock:
            self._verdicts[key] = verdict
            if not verdict:
                self.refuted[m.sender] = self.refuted.get(m.sender, 0) + 1
                first = self.refuted[m.sender] == 1
        if not verdict:
            (log.warning if first else log.debug)(
                "vehicle %d's telemetry of t=%.2f s (step %d) says arrived; the simulator's "
                "ground truth does not agree: not counted", m.sender, m.t_s, m.step)
        return verdict

    def on_telemetry(self, msg: wire.Telemetry) -> None:
        with self.lock:
            if (msg.sender, msg.step) in self._steps:
                self.duplicates[msg.sender] = self.duplicates.get(msg.sender, 0) + 1
                return
            self._steps.add((msg.sender, msg.step))
            self.telemetry.setdefault(msg.sender, []).append(msg)
            self.last_telemetry[msg.sender] = msg

    def on_assignment(self, msg: wire.Assignment) -> None:
        """Keep each vehicle's formation offsets (for the true fitness) and destinations (for
        its arrival) by epoch."""
        with self.lock:
            self.offsets.setdefault((msg.receiver, msg.epoch), {
                int(j): np.asarray(v, dtype=float) for j, v in msg.offsets_m.items()})
            dests = self.destinations.setdefault((msg.receiver, msg.epoch), [])
            dest = np.asarray(msg.destination_m, dtype=float)
            if not any(np.array_equal(dest, d) for d in dests):
                dests.append(dest)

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
            groups = agreed_partition({j: r.members for j, r in reports.items() if j in alive})
            t = max(r.t_s for r in reports.values())
            # while a split or merge is being confirmed the views disagree for a step or two; only
            # partitions every vehicle agrees on are recorded
            if groups is not None and (not self.partitions or self.partitions[-1][2] != groups):
                self.partitions.append((step, t, groups))
            del self._reports[step]

    def steps_pending(self) -> list[int]:
        with self.lock:
            return sorted(self._reports)

    def arrived(self, until_s: float | None = None) -> set[int]:
        """Vehicles whose latest telemetry (up to ``until_s`` of simulated time, if given)
        claims arrival (:meth:`claims_arrival`)."""
        with self.lock:
            if until_s is None:
                latest = list(self.last_telemetry.values())
            else:
                latest = []
                for msgs in self.telemetry.values():
                    upto = [m for m in msgs if m.t_s <= until_s + 1e-9]
                    if upto:
                        latest.append(max(upto, key=lambda m: m.t_s))
        return {m.sender for m in latest if self.claims_arrival(m)}

    def arrival_time(self, live: set[int]) -> float | None:
        """The first control-update time at which every vehicle of ``live`` claimed arrival
        (each by its latest telemetry up to then); None if that never happened."""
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
            # the claims first, the ground truth only once every vehicle claims (so a claim is
            # judged, and a refuted one counted, only where it could have ended the mission)
            if all(idx[i] >= 0 and series[i][idx[i]].arrived for i in live) and all(
                    self.claims_arrival(series[i][idx[i]]) for i in live):
                return float(t)
        return None


def partition_events(partitions: Sequence[tuple[int, float, Partition]]) -> list[dict]:
    """Turn the sequence of partitions into split/merge events (summary.json's)."""
    return [{"t": round(c.t_s, 3), "kind": c.kind, "groups": [list(g) for g in c.groups]}
            for c in group_changes(partitions)]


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
    """One mission of ``scenario`` (loaded with ``options``' overrides) into ``out_dir``."""

    def __init__(self, scenario: Scenario, options: LaunchOptions, out_dir: Path) -> None:
        self.scenario = scenario
        self.options = options
        self.out = out_dir
        self.n = scenario.vehicles.count
        self.kills = sorted(options.kills, key=lambda k: k.t_s)
        for k in self.kills:
            if k.agent_id >= self.n:
                raise ConfigError(f"--kill {k.agent_id}@{k.t_s}: no vehicle {k.agent_id} "
                                  f"(scenario has {self.n})")
        self.killed: set[int] = set()
        self.killed_at_s: dict[int, float] = {}  # vehicle -> simulated time of its SIGKILL
        for b in options.blackouts:
            if b.agent_id >= self.n:
                raise ConfigError(f"--blackout {b}: no vehicle "
                                  f"{b.agent_id} (scenario has {self.n})")
        if options.blackouts and (options.netns or scenario.radio.mode == "kernel"):
            raise ConfigError("--blackout: not with network namespaces (--netns, radio.mode = "
                              "'kernel'); the link cut is a relay on loopback")
        self.blackouts = sorted(options.blackouts, key=lambda b: b.t_s)
        self.relays: dict[int, LinkRelay] = {}  # vehicle -> the relay of its router link
        self.blackout_log: dict[int, dict] = {}  # vehicle -> when its link was cut, restored
        self.children: list[Child] = []
        self.onboard: dict[int, Child] = {}
        self.stop_requested = threading.Event()
        self.zenoh_base = options.zenoh_base_port
        self.timeout_s = options.timeout_s or self._default_timeout()
        self.arrival_time: float | None = None
        self.key_file: Path | None = None  # the run's swarm key file (None: --no-auth)
        self.mavlink_key_files: dict[int, Path] = {}  # vehicle -> its MAVLink signing key file
        self.pending_commands = sorted(options.commands, key=lambda c: c.t_s)
        self._kills_pending = list(self.kills)  # sorted by time
        self._bus: SwarmBus | None = None  # the launcher's own bus, once the run opened it
        # lockstep: what the clock holds for (a vehicle id, "gs", "commands") -> since [wall s]
        self._held_since: dict[int | str, float] = {}
        self._gs_rejoined = False  # lockstep: the restarted ground station was heard
        self._gs_seen_gone = False  # lockstep: the killed ground station's token seen gone
        self._commands_given_up: set[int] = set()  # lockstep: cmd_seqs no longer waited for
        self.issuer: CommandIssuer | None = None

    def _default_timeout(self) -> float:
        start = np.asarray(self.scenario.vehicles.formation.center)
        goal = np.asarray(self.scenario.goal.center)
        dist = float(np.hypot(*(goal - start)))
        return max(60.0, 4.0 * dist / self.scenario.vehicles.max_speed_mps + 30.0)

    # ------------------------------------------------------------ processes

    def _child_argv(self) -> list[tuple[str, list[str]]]:
        opts = self.options
        py = sys.executable
        common = ["--scenario", opts.scenario, "--log-level", opts.log_level]
        for o in self.overrides:
            common += ["--set", o]
        key = ["--key", str(self.key_file)] if self.key_file is not None else []
        def zenoh_args(router: str | None) -> list[str]:
            return (["--zenoh-base-port", str(self.zenoh_base)]
                    + ([] if router is None else ["--zenoh-router", router]))

        zenoh = zenoh_args(self.router)
        # a process that publishes to the swarm runs without a key only when told so
        auth = key or [INSECURE_FLAG]
        # the recorder writes the scenario into the recording (self-describing)
        out = [("recorder", [py, "-m", "onboard.recording", *common,
                             "--swarm-id", self.scenario.swarm_id,
                             "--out", str(self.out / "traffic.mcap"), *key,
                             *zenoh, "--n-agents", str(self.n)])]
        if opts.ground_station:
            out.append(("gs", [py, "-m", "groundstation.cli", "run", *common,
                               *zenoh, *auth,
                               *(["--lossless", "--swarm-clock"] if opts.lockstep else [])]))
        for i in range(self.n):
            # a vehicle with a blackout reaches the router through the relay that can cut it
            own = zenoh_args(self.relays[i].endpoint) if i in self.relays else zenoh
            argv = [py, "-m", "onboard.cli", "--id", str(i), *common,
                    *own, *auth, "--cpu-report", str(self._cpu_report_path(i))]
            if opts.lockstep:
                argv.append("--lockstep")
            if opts.transport_loss:
                argv += ["--inject-transport-loss", repr(float(opts.transport_loss))]
            if i in self.mavlink_key_files:
                argv += ["--mavlink-key", str(self.mavlink_key_files[i])]
            # a repeatable run records from the first message and is answered from the first step
            argv += ["--wait-for", "recorder"] + (["--wait-for", "gs"] if opts.ground_station else [])
            out.append((f"onboard{i}", argv))
        return out

    @property
    def overrides(self) -> list[str]:
        """The children's ``--set``s: the scenario overrides, ``count`` among them."""
        o = list(self.options.overrides)
        if self.options.count is not None:
            o.append(f"vehicles.count={self.options.count}")
        if self.options.seed is not None:
            o.append(f"sim.seed={self.options.seed}")
        if self.options.base_port is not None:
            o.append(f"sim.base_port={self.options.base_port}")
        return o

    def start_children(self) -> None:
        warn_if_ephemeral("Zenoh", self.zenoh_base, self.zenoh_base + ROLE_OFFSETS["monitor"])
        mav = self.scenario.sim.base_port
        warn_if_ephemeral("MAVLink", mav, mav + self.n)
        env = dict(os.environ)
        if self.options.no_auth:
            env.pop("SWARM_KEY", None)  # an open swarm: no process finds a key
        env["PYTHONUNBUFFERED"] = "1"
        env.setdefault("OMP_NUM_THREADS", "1")
        env.setdefault("OPENBLAS_NUM_THREADS", "1")
        self._env = env
        for name, argv in self._child_argv():
            c = Child(name, self.net_argv(name, argv), self.out / "logs" / f"{name}.log")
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
        # onboard first (they hold), then the ground station, then the recorder, the router
        # (which carries everything they send) last
        order = [c for c in self.children if c.name.startswith("onboard")]
        order += [c for c in self.children if c.name == "gs"]
        recorder = [c for c in self.children if c.name == "recorder"]
        router = [c for c in self.children if c.name == "router"]
        for group in (order, recorder, router):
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
        self._close_relays()

    def kill_agent(self, i: int) -> None:
        c = self.onboard[i]
        log.warning("fault injection: SIGKILL onboard %d at t=%.2f s", i, self.sim.time_s)
        c.expected_exit = True
        c.sample_cpu()
        c.signal(signal.SIGKILL)
        self.killed_at_s.setdefault(i, float(self.sim.time_s))
        self.killed.add(i)

    gs_killed_at_s: float | None = None
    gs_restarted_at_s: float | None = None

    def _gs_fault(self, t_s: float) -> None:
        """``--kill-gs``: SIGKILL the ground station once its time came, and start a new one
        (log ``gs-restart.log``) once the restart delay passed."""
        spec = self.options.gs_kill
        if spec is None or self.gs_restarted_at_s is not None:
            return
        gs = next(c for c in reversed(self.children) if c.name == "gs")
        if self.gs_killed_at_s is None and t_s >= spec.t_s:
            log.warning("fault injection: SIGKILL the ground station at t=%.2f s", t_s)
            gs.expected_exit = True
            gs.sample_cpu()
            gs.signal(signal.SIGKILL)
            self.gs_killed_at_s = t_s
        elif (self.gs_killed_at_s is not None and spec.restart_after_s is not None
              and t_s >= self.gs_killed_at_s + spec.restart_after_s):
            log.warning("fault injection: ground station restarted at t=%.2f s", t_s)
            again = Child("gs", gs.argv, self.out / "logs" / "gs-restart.log")
            again.start(self._env)
            self.children.append(again)
            self.gs_restarted_at_s = t_s

    # ------------------------------------------------------------ the run

    def _mavlink_keys(self) -> dict[int, SigningKey]:
        """Every vehicle's MAVLink signing key (``--mavlink-key``'s file for all, or with
        ``--mavlink-signing`` a new one each in ``<out>/mavlink/``), their files in
        ``mavlink_key_files``; empty without signing. ConfigError for an unusable file."""
        opts = self.options
        if opts.mavlink_key is not None:
            self.mavlink_key_files = dict.fromkeys(range(self.n), Path(opts.mavlink_key))
        elif opts.mavlink_signing:
            folder = self.out / "mavlink"
            try:
                folder.mkdir(parents=True, exist_ok=True)
                self.mavlink_key_files = {i: write_signing_key(folder / f"vehicle{i}.key")
                                          for i in range(self.n)}
            except OSError as e:
                raise ConfigError(f"{folder}: cannot write the run's MAVLink keys: {e.strerror or e}") from e
        keys = {i: SigningKey.from_file(p) for i, p in self.mavlink_key_files.items()}
        if keys:
            log.info("MAVLink signing on every vehicle's link (%s)",
                     opts.mavlink_key or f"a key each in {self.out / 'mavlink'}")
        return keys

    def _swarm_key(self) -> SwarmKey | None:
        """The run's key (``--key``'s, else a new random one in ``<out>/swarm.key``), its file in
        ``key_file``; None with ``--no-auth``. ConfigError for an unusable key file."""
        if self.options.no_auth:
            log.warning("--no-auth: the swarm flies unauthenticated")
            return None
        if self.options.key is not None:
            self.key_file = Path(self.options.key)
        else:
            try:
                self.key_file = write_key_file(self.out / "swarm.key")
            except OSError as e:
                raise ConfigError(f"{self.out / 'swarm.key'}: cannot write the run's swarm key: "
                                  f"{e.strerror or e}") from e
        return SwarmKey.from_file(self.key_file)

    def run(self) -> dict:
        if self.net is None and (self.options.netns or self.scenario.radio.mode == "kernel"):
            return netns.run_launcher(self)  # the run's namespaces around this very method
        self.out.mkdir(parents=True, exist_ok=True)
        key = self._swarm_key()
        if self.net is None and self.options.router:
            self._start_router()
            self._start_relays()
        try:
            transport = open_transport(config_file=self.net_zenoh_config("sim"),
                                       base_port=self.zenoh_base, count=self.n,
                                       role="sim", lossless=self.options.lockstep,
                                       router=self.router)
        except BaseException:
            self.stop_children()  # the router
            raise
        try:
            bus = SwarmBus(transport, self.scenario.swarm_id, wire.SIM_ID, subscribe_admm=False,
                           key=key)  # the world must be signed like the rest
            if self.pending_commands:
                self.issuer = CommandIssuer(transport, self.scenario.swarm_id, key=key)
                self.issuer.start()
            self._bus = bus
            obs = Observer(self.n)
            bus.on(wire.Telemetry, obs.on_telemetry)
            bus.on(wire.GroupReport, obs.on_group)
            bus.on(wire.Assignment, obs.on_assignment)
            bus.start()
            self.sim = Simulator(self.scenario, lockstep=self.options.lockstep,
                                 speed=self.options.speed, out_dir=self.out,
                                 world_publisher=bus.publish,
                                 vehicle_gone=lambda i: self._vehicle_gone(bus, i),
                                 vehicle_alive=self._vehicle_alive,
                                 vehicle_hosts=self.net_vehicle_hosts(),
                                 mavlink_keys=self._mavlink_keys())
            if self.options.lockstep:
                # faults and scripted commands on the simulator's own ticks, a command holding
                # the clock until answered: the same tick in every run however loaded the machine
                self.sim.tick_gate = self._lockstep_tick
            # arrival claims count once the simulator's ground truth agrees
            obs.confirm = lambda m: self._confirm_arrival(obs, m)
        except BaseException:
            transport.close()
            self.stop_children()
            raise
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
            if self.issuer is not None:
                self.issuer.close()
            bus.close()
            transport.close()
        summary = self._summary(obs, time.monotonic() - wall0, sim_wall, problems, interrupted)
        (self.out / "summary.json").write_text(json.dumps(summary, indent=2, default=_json_default))
        if self.options.report:
            try:
                render_report(self.out)
            except Exception as e:  # the run is judged by summary.json; the picture is extra
                log.error("could not render trajectories.png: %s", e)
            try:  # the run as Foxglove opens it (the topics of swarm-gs foxglove)
                export_recording(self.out / "traffic.mcap", self.out / FOXGLOVE_FILE,
                                 self.scenario, key=key)
            except Exception as e:
                log.warning("could not write %s: %s", FOXGLOVE_FILE, e)
        return summary

    _t_started_wall: float | None = None
    _last_cpu_sample: float = 0.0

    # ------------------------------------------------------------ the run's Zenoh router

    router: str | None = None  # endpoint of the run's router (--router); None: a mesh of peers

    def _start_router(self, timeout_s: float = 15.0) -> None:
        """Start the run's Zenoh router (``swarm-gs router``, log ``logs/router.log``) on the
        simulator's port of the plan and wait until it listens; every process of the run is
        then a client of it. A vehicle hands each message to Zenoh once and receives on one
        link, where in the mesh it sent each message on a link per peer. ConfigError if the
        router does not come up."""
        ep = router_endpoint(self.zenoh_base)
        port = role_port(self.zenoh_base, "sim")
        lease = LOSSLESS_LEASE_MS if self.options.lockstep else DEFAULT_LEASE_MS
        argv = [sys.executable, "-m", "groundstation.cli", "router", "--listen", ep,
                "--lease-ms", str(lease), "--log-level", self.options.log_level]
        env = dict(os.environ)
        env["PYTHONUNBUFFERED"] = "1"
        c = Child("router", argv, self.out / "logs" / "router.log")
        c.start(env)
        self.children.append(c)
        deadline = time.monotonic() + timeout_s
        while True:
            if not c.alive():
                c.expected_exit = True
                raise ConfigError(f"the run's Zenoh router on {ep} exited (code "
                                  f"{c.proc.returncode if c.proc else None}):\n{c.tail()}")
            try:
                with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                    break
            except OSError:
                if time.monotonic() > deadline:
                    self.stop_children()
                    raise ConfigError(f"the run's Zenoh router does not listen on {ep} after "
                                      f"{timeout_s:.0f} s; last lines of {c.log_path}:\n"
                                      f"{c.tail()}") from None
                time.sleep(0.05)
        self.router = ep
        log.info("zenoh router on %s (every process of the run is its client)", ep)

    # ------------------------------------------------------------ --netns (sim_bridge.netns)

    net: netns.RadioNetwork | None = None  # the run's namespaces, while it flies in them
    net_configs: dict[str, Path] = {}  # Zenoh configuration file of each host  # noqa: RUF012

    def net_zenoh_config(self, host: str) -> str | None:
        return None if self.net is None else str(self.net_configs[host])

    def net_vehicle_hosts(self) -> list[str] | None:
        if self.net is None:
            return None
        return [self.net.hosts[netns.vehicle_host(i)].address for i in range(self.n)]

    def net_argv(self, name: str, argv: list[str]) -> list[str]:
        """A child's command line in its own namespace, with its host's Zenoh configuration."""
        if self.net is None:
            return argv
        host = netns.child_host(name)
        if host in self.net_configs and host != "sim":
            argv = [*argv, "--zenoh-config", str(self.net_configs[host])]
        return self.net.wrap(host if host in self.net.hosts else "sim", argv)

    def _scripted_commands(self, t_s: float, live: set[int]) -> None:
        """``--cmd``: send each command ``sim.command_lead_s`` before its time, to be flown from
        the control step of its time (lockstep: the same step in every run, see
        :meth:`_command_gate`); send again what some vehicle has not answered yet."""
        if self.issuer is None:
            return
        ts = self.scenario.planner.ts_s
        lead_s = self.scenario.sim.command_lead_s
        while self.pending_commands and t_s >= self.pending_commands[0].t_s - lead_s - 1e-9:
            c = self.pending_commands.pop(0)
            step = math.ceil(c.t_s / ts - 1e-6)
            log.info("t=%.2f s: command %s for t=%.2f s (step %d)", t_s,
                     command_text(c.spec), c.t_s, step)
            self.issuer.issue(c.spec, live, apply_step=step, t_s=c.t_s)
        self.issuer.resend_due()

    def _timed_faults(self, t_s: float) -> None:
        """The faults due at simulated time ``t_s``: ``--kill``, ``--blackout``, ``--kill-gs``."""
        while self._kills_pending and t_s >= self._kills_pending[0].t_s - 1e-9:
            self.kill_agent(self._kills_pending.pop(0).agent_id)
        self._blackouts(t_s)
        self._gs_fault(t_s)

    def _lockstep_tick(self, t_s: float) -> bool:
        """Lockstep, asked by the simulator before the tick of ``t_s`` (``Simulator.tick_gate``):
        inject the faults due and send the scripted commands due at that simulated time, so
        that they act at the same tick in every run however loaded the machine; False holds the
        tick (see :meth:`_command_gate`)."""
        self._timed_faults(t_s)
        return self._links_back(t_s) and self._gs_back(t_s) and self._command_gate(t_s)

    def _held_too_long(self, what: int | str, t_s: float, why: str) -> bool:
        """Lockstep: True (warned, and the hold for ``what`` forgotten) once the clock has held
        for ``what`` longer than ``sim.lockstep_timeout_s`` of wall time; the first call starts
        the count."""
        now = time.monotonic()
        since = self._held_since.setdefault(what, now)
        if now - since <= self.scenario.sim.lockstep_timeout_s:
            return False
        log.warning("lockstep: t=%.2f s: %s after %.0f s; flying on", t_s, why, now - since)
        del self._held_since[what]
        return True

    def _gs_back(self, t_s: float) -> bool:
        """Lockstep: after ``--kill-gs T:R`` restarted the ground station, hold the clock until
        the new one is up (its liveliness token, declared once it listens), so that it takes
        over at the same tick in every run instead of after a start-up of wall-clock length
        (bounded by ``sim.lockstep_timeout_s``)."""
        if self.gs_restarted_at_s is None or self._gs_rejoined or self._bus is None:
            return True
        parsed = wire.parse_key(wire.key_alive(self.scenario.swarm_id, wire.GROUND_ID))
        ident = parsed.agent_id if parsed.agent_id is not None else parsed.name  # as the bus's
        if ident not in self._bus.alive_all():
            self._gs_seen_gone = True  # the killed one's token went (a later one is the new one)
        elif self._gs_seen_gone:
            self._gs_rejoined = True
            return True
        if self._held_too_long("gs", t_s, "the restarted ground station is not up"):
            self._gs_rejoined = True
            return True
        return False

    def _links_back(self, t_s: float) -> bool:
        """Lockstep: after a blackout's end, hold the clock until the vehicle's session is
        heard again (its liveliness token back in the launcher's session), so that it rejoins at
        the same tick in every run instead of after a reconnection of wall-clock length; a
        vehicle not back after ``sim.lockstep_timeout_s`` is flown on without (warned)."""
        bus = self._bus
        for agent, entry in self.blackout_log.items():
            if entry["restored_at_s"] is None or entry.get("rejoined_at_s") is not None:
                continue
            if (bus is None or agent in bus.alive() or not self._vehicle_alive(agent)
                    or self._held_too_long(agent, t_s,
                                           f"vehicle {agent} not heard since its link came back")):
                entry["rejoined_at_s"] = t_s
                continue
            return False
        return True

    def _command_gate(self, t_s: float) -> bool:
        """Lockstep, asked by the simulator before the tick of ``t_s``: send the scripted
        commands due, and let the tick go only once every live vehicle has answered each
        command flown from this step or before, so that every vehicle flies it from its
        ``apply_step`` however late the machine let the command out. A vehicle killed, gone or
        behind a cut link is not waited for; a command still unanswered after
        ``sim.lockstep_timeout_s`` wall seconds is given up (and its ``missing`` reported)."""
        if self.issuer is None:
            return True
        live = set(range(self.n)) - self.killed
        self._scripted_commands(t_s, live)
        step = math.floor(t_s / self.scenario.planner.ts_s + 1e-6)
        unanswered = {seq: miss for seq, miss in self.issuer.unanswered(step).items()
                      if seq not in self._commands_given_up}
        if unanswered:
            reachable = {i for i in live if self._vehicle_alive(i)
                         and not (i in self.relays and self.relays[i].is_cut)}
            unanswered = {seq: miss & reachable for seq, miss in unanswered.items()}
        waiting = {seq: miss for seq, miss in unanswered.items() if miss}
        if not waiting:
            self._held_since.pop("commands", None)
            return True
        who = sorted(set().union(*waiting.values()))
        if "commands" not in self._held_since:
            log.info("lockstep: t=%.2f s: holding the clock for the answers of %s to command(s) "
                     "%s", t_s, who, sorted(waiting))
        if self._held_too_long("commands", t_s, f"command(s) {sorted(waiting)} unanswered by {who}"):
            self._commands_given_up.update(waiting)
            return True
        return False

    def _commands_done(self, live: set[int]) -> bool:
        """Every scripted command sent, and after a ``land`` every live vehicle disarmed (on
        the ground): the run ends at arrival only then."""
        if self.issuer is None:
            return True
        if self.pending_commands:
            return False
        landing = any(it.command.kind == "land" for it in self.issuer.issued.values())
        return not landing or not (self.armed_vehicles() & live)

    def armed_vehicles(self) -> set[int]:
        return {ep.cfg.vehicle_id for ep in self.sim.endpoints if ep.autopilot.armed}

    def _vehicle_alive(self, i: int) -> bool:
        """Lockstep waits for vehicle i however slow it is while its process lives (a stopped
        or starved process included)."""
        c = self.onboard.get(i)
        return c is not None and c.alive()

    def _vehicle_gone(self, bus: SwarmBus, i: int) -> bool:
        """Vehicle i's process exited (known at once), else its liveliness token went."""
        c = self.onboard.get(i)
        if c is not None and c.proc is not None:
            return not c.alive()
        return bus.is_gone(i)

    def _cpu_report_path(self, i: int) -> Path:
        return self.out / "cpu" / f"vehicle{i}.json"

    def _cpu_by_part(self) -> dict:
        """Where each vehicle's control thread spent its CPU (the reports the onboard processes
        wrote on exit, onboard/cpu.py): the median over vehicles per part and control update."""
        reports = [r for r in (read_cpu_report(self._cpu_report_path(i)) for i in range(self.n))
                   if r is not None]
        return {"vehicles": sum(1 for r in reports if r.get("updates")),
                "median_ms_per_update": median_per_update(reports)}

    def _cpu_summary(self, sim_s: float) -> dict:
        """CPU seconds per kind of process over the run, and the cores a real-time run needs."""
        me = resource.getrusage(resource.RUSAGE_SELF)
        onboard = [c.cpu_s for c in self.onboard.values()]
        other = {c.name: c.cpu_s for c in self.children if not c.name.startswith("onboard")}
        total = me.ru_utime + me.ru_stime + sum(onboard) + sum(other.values())
        return {
            "launcher_and_simulator": round(me.ru_utime + me.ru_stime, 2),
            "onboard_total": round(sum(onboard), 2),
            "onboard_median": round(_percentile(onboard, 0.5), 2) if onboard else None,
            "onboard_per_process": [round(c.cpu_s, 3) for _, c in sorted(self.onboard.items())],
            "onboard_rss_peak_mb": [round(c.rss_peak_kb / 1024, 1)
                                    for _, c in sorted(self.onboard.items())],
            # CPU from the clock's start to the end of the process (the flight, start-up aside)
            "onboard_flight_per_process": [
                None if c.cpu_at_clock_s is None else round(c.cpu_s - c.cpu_at_clock_s, 3)
                for _, c in sorted(self.onboard.items())],
            **{k: round(v, 2) for k, v in sorted(other.items())},
            "total": round(total, 2),
            "cores_for_realtime": round(total / sim_s, 2) if sim_s > 0 else None,
            "cores": os.cpu_count(),
        }

    def _start_relays(self) -> None:
        """A relay per vehicle with a blackout, to the router's port (sim_bridge.linkcut)."""
        upstream = ("127.0.0.1", role_port(self.zenoh_base, "sim"))
        for b in self.blackouts:
            self.relays[b.agent_id] = LinkRelay(upstream, name=f"link{b.agent_id}")

    def _blackouts(self, t_s: float) -> None:
        for b in self.blackouts:
            relay = self.relays.get(b.agent_id)
            if relay is None:
                continue
            cut = b.t_s <= t_s < b.end_s
            if cut and b.agent_id not in self.blackout_log:
                log.info("blackout: vehicle %d's link %s at %.2f s (for %.1f s)", b.agent_id,
                         "silenced" if b.silent else "cut", t_s, b.duration_s)
                if b.silent:
                    relay.silence()
                else:
                    relay.cut()
                self.blackout_log[b.agent_id] = {"agent": b.agent_id, "silent": b.silent,
                                                 "cut_at_s": t_s, "restored_at_s": None,
                                                 # lockstep: heard again (the clock held)
                                                 "rejoined_at_s": None}
            elif not cut and relay.is_cut:
                log.info("blackout: vehicle %d's link restored at %.2f s", b.agent_id, t_s)
                relay.restore()
                self.blackout_log[b.agent_id]["restored_at_s"] = t_s

    def _confirm_arrival(self, obs: Observer, m: wire.Telemetry) -> bool | None:
        """Does the ground truth agree with ``m``'s ``arrived``: at ``m.t_s`` the vehicle within
        the arrival tolerance of a destination its epoch's assignment gave it, and no faster
        than the arrival speed (with :data:`ARRIVAL_POS_MARGIN_M`,
        :data:`ARRIVAL_SPEED_MARGIN_MPS`)? None while the assignment or the tick is not known."""
        if not 0 <= m.sender < self.n:
            return False
        dests = obs.destinations_of(m.sender, m.epoch)
        if m.epoch == 0:
            dests.append(initial_mission(self.scenario, m.sender).destination_m)
        truth = self.sim.truth_at(m.t_s)
        if not dests or truth is None:
            return None
        pos, vel = truth[0][m.sender], truth[1][m.sender]
        goal = self.scenario.goal
        near = min(float(np.hypot(*(pos - d))) for d in dests)
        return bool(near <= goal.arrival_tolerance_m + ARRIVAL_POS_MARGIN_M
                    and float(np.hypot(*vel)) <= goal.arrival_speed_mps + ARRIVAL_SPEED_MARGIN_MPS)

    def _close_relays(self) -> None:
        for relay in self.relays.values():
            relay.close()

    def _supervise(self, obs: Observer, wall0: float) -> list[str]:
        problems: list[str] = []
        last_progress = 0.0
        while not self.stop_requested.is_set():
            self.sim.wait_until(lambda: False, timeout_s=0.1)
            t = self.sim.time_s
            if self._t_started_wall is None and self.sim.started:
                self._t_started_wall = time.monotonic()
                for c in self.children:  # start-up and arming apart from the flight's CPU
                    c.sample_cpu()
                    c.cpu_at_clock_s = c.cpu_s
            live = set(range(self.n)) - self.killed
            if self.sim.tick_gate is None:  # real time (lockstep: on the simulator's ticks)
                self._timed_faults(t)
                self._scripted_commands(t, live)
            for step in obs.steps_pending()[:-1]:
                obs.close_step(step, live)
            arrived = obs.arrived() & live
            problems += self.check_children()
            now = time.monotonic()
            if now - self._last_cpu_sample > 1.0:
                self._last_cpu_sample = now
                for c in self.children:
                    c.sample_cpu()
            if not self.options.quiet and now - last_progress > 2.0:
                last_progress = now
                groups = obs.partitions[-1][2] if obs.partitions else (tuple(range(self.n)),)
                log.info("t=%6.1f s  groups %s  arrived %d/%d  collisions %d  wall %.0f s",
                         t, [len(g) for g in groups], len(arrived), len(live),
                         len(self.sim.referee.collisions), now - wall0)
            if live and arrived >= live and self._commands_done(live):
                self.arrival_time = t
                log.info("every live vehicle arrived at t=%.1f s", t)
                break
            if t >= self.timeout_s:
                log.error("timeout: %.0f simulated seconds", self.timeout_s)
                break
            if now - wall0 > self.options.wall_timeout_s:
                log.error("wall-clock timeout: %.0f s", self.options.wall_timeout_s)
                break
            if all(not self.onboard[i].alive() for i in live):
                log.error("every onboard process has exited")
                break
            if any(c.name == "router" and not c.alive() for c in self.children):
                # every process was its client: none reaches another, the launcher sees nothing
                log.error("the run's Zenoh router is gone: no process reaches another; "
                          "ending the mission")
                break
        return problems

    # ------------------------------------------------------------ summary

    def _summary(self, obs: Observer, wall_s: float, sim_wall_s: float, problems: list[str],
                 interrupted: bool) -> dict:
        """Metrics of the run. Everything that lockstep makes repeatable (fitness, effort,
        separation, clearance, formation scale, events, arrival time) is computed from the
        ground truth and the vehicles' telemetry up to the arrival time, so that it does not
        depend on when the launcher happened to notice the arrival."""
        live_ref = self.sim.referee
        sim_s = float(self.sim.time_s)
        live = set(range(self.n)) - self.killed
        t_arr = obs.arrival_time(live)
        # without an arrival: up to the simulated timeout (the clock runs on a little until the
        # processes stop, by an amount that depends on the wall clock)
        t_end = t_arr if t_arr is not None else min(sim_s, float(self.timeout_s))
        # at the end of the judged flight: a vehicle that reported arrived and then, stopped
        # after the arrival, reported holding is still one that arrived (48 vehicles: the last
        # one's holding report came in after the launcher had seen every vehicle arrived)
        arrived = sorted(obs.arrived(t_end) & live)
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
        with obs.lock:
            offsets = dict(obs.offsets)
        for i in range(self.n):
            offsets.setdefault((i, 0), initial_mission(self.scenario, i).offsets_m)
        truth, truth_missing = truth_fitness_deg(tel, ticks, pos_all, offsets)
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
                "control_updates_total": len(obs.telemetry.get(i, [])),  # the whole run's
                "control_update_ms": {"median": _percentile([m.update_ms for m in msgs], 0.5),
                                      "p95": _percentile([m.update_ms for m in msgs], 0.95)},
                "prediction_ms_median": _percentile([m.prediction_ms for m in msgs], 0.5),
                "waiting_ms_median": _percentile([m.waiting_ms for m in msgs], 0.5),
                "control_effort": float(cut.control_effort[i]),
                "fallbacks": sum(1 for m in msgs if m.solver_status not in ("converged", "max_iterations")),
                # real time: control steps without an update (the one before overran the period)
                "steps_skipped": int(obs.last_telemetry[i].counters.get("steps_skipped", 0))
                if i in obs.last_telemetry else 0,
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
            "resent": counters.get("resent", 0),  # lockstep: sent again after a stall
            "by_counter": counters,
        }
        events = partition_events([p for p in parts if p[1] <= t_end + 1e-9])
        commands = self.issuer.events() if self.issuer is not None else []
        events = sorted(events + commands, key=lambda e: float(e["t"]))
        collisions = live_ref.to_dict()["collisions"]
        success = (t_arr is not None and set(arrived) >= live and not collisions
                   and not interrupted)
        return {
            "scenario": self.scenario.name,
            "n_agents": self.n,
            "seed": self.scenario.sim.seed,
            "lockstep": self.options.lockstep,
            "success": success,
            "arrived": arrived,
            "killed": sorted(self.killed),
            # lockstep: at the tick of the --kill time in every run; real time: when polled
            "killed_at_s": {str(i): t for i, t in sorted(self.killed_at_s.items())},
            "collisions": collisions,
            "min_separation_m": _finite_or_none(cut.min_separation_m),
            "min_obstacle_clearance_m": _finite_or_none(cut.min_obstacle_clearance_m),
            "time_to_destination_s": t_arr,
            "fitness_deg": math.fsum(m.fitness_deg for m in tel),
            "fitness_truth_deg": truth,
            "fitness_truth_missing": truth_missing,
            # telemetry that said arrived where the simulator's ground truth did not agree
            "arrival_claims_refuted": {str(i): c for i, c in sorted(obs.refuted.items())},
            "telemetry_duplicates": {str(i): c for i, c in sorted(obs.duplicates.items())},
            "control_effort": float(sum(cut.control_effort)),
            "splits": sum(1 for e in events if e["kind"] == "split"),
            "merges": sum(1 for e in events if e["kind"] == "merge"),
            "events": events,
            "commands": commands,
            "disarmed_at_end": sorted(set(range(self.n)) - self.armed_vehicles()),
            "formation_scale_min": None if not math.isfinite(scale_min) else scale_min,
            "control_update_ms": {"median": _percentile(update_ms, 0.5),
                                  "p95": _percentile(update_ms, 0.95),
                                  "max": max(update_ms, default=None)},
            "wait_timeouts": self._wait_timeouts(obs),
            "steps_skipped": self._steps_skipped(per_agent),
            # radio holds started over the run, by cause (onboard.core.RADIO_HOLD_CAUSES)
            "radio_holds": {c: counters.get(f"radio_hold.{c}", 0) for c in RADIO_HOLD_CAUSES},
            "blackouts": [dict(e, **{"relayed_bytes": self.relays[e["agent"]].counters["bytes"],
                                     "refused": self.relays[e["agent"]].counters["refused"]})
                          for e in self.blackout_log.values()],
            "ground_station_fault": {"killed_at_s": self.gs_killed_at_s,
                                     "restarted_at_s": self.gs_restarted_at_s},
            "control_compute_ms": {"median": _percentile(compute_ms, 0.5),
                                   "p95": _percentile(compute_ms, 0.95)},
            "realtime_factor": sim_s / sim_wall_s if sim_wall_s > 0 else None,
            "cpu_s": self._cpu_summary(sim_s),
            "cpu_by_part": self._cpu_by_part(),
            "wall_s": wall_s,
            "sim_s": sim_s,
            "metrics_until_s": t_end,
            "messages": messages,
            "late_ticks": list(self.sim.late_counts),
            # lockstep: ticks the launcher held (a scripted command due and unanswered, a cut
            # vehicle or a restarted ground station not heard yet), and the commands given up
            # after sim.lockstep_timeout_s (by cmd_seq)
            "command_held_ticks": self.sim.gate_held_ticks,
            "commands_given_up": sorted(self._commands_given_up),
            # MAVLink 2 signing: messages the simulated autopilots refused, by reason
            "mavlink_refused": {k[len("refused_"):]: v for k, v in sorted(self.sim.counters.items())
                                if k.startswith("refused_")},
            "whole_run": {"min_separation_m": _finite_or_none(live_ref.min_separation_m),
                          "min_obstacle_clearance_m": _finite_or_none(live_ref.min_obstacle_clearance_m)},
            "problems": problems,
            "per_agent": per_agent,
            "parameters": scenario_to_dict(self.scenario),
        }

    @staticmethod
    def _steps_skipped(per_agent: Mapping[str, Mapping]) -> dict:
        """Control steps that had no update, over all vehicles and the whole run, and their
        share of all steps (updates + skipped): in real time, how far the computer fell behind
        the control period (lockstep: 0)."""
        skipped = sum(int(a["steps_skipped"]) for a in per_agent.values())
        updates = sum(int(a["control_updates_total"]) for a in per_agent.values())
        return {"total": skipped, "share": skipped / (skipped + updates) if skipped else 0.0}

    def _wait_timeouts(self, obs: Observer) -> dict:
        """Control updates whose waits for other vehicles' messages took as long as one exchange
        timeout (lockstep: planner.lockstep_exchange_timeout_s; real time: the smaller of
        planner.exchange_timeout_s and the update's wait budget), so at least one ran out."""
        p = self.scenario.planner
        limit_s = (p.lockstep_exchange_timeout_s if self.options.lockstep
                   else min(p.exchange_timeout_s, p.update_budget_fraction * p.ts_s))
        waits = [m.waiting_ms for msgs in obs.telemetry.values() for m in msgs]
        return {"updates": len(waits), "threshold_ms": 1e3 * limit_s,
                "timed_out": sum(1 for w in waits if w >= 1e3 * limit_s - 1.0)}


def _groups_at(parts: Sequence[tuple[int, float, Partition]], t_s: float, n: int) -> Partition:
    groups: Partition = (tuple(range(n)),)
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
    if dataclasses.is_dataclass(o) and not isinstance(o, type):
        return dataclasses.asdict(o)
    return str(o)


def launch(options: LaunchOptions) -> dict:
    """Fly the mission ``options`` describe and return its summary (also in the run folder's
    ``summary.json``; ``summary["success"]``: every vehicle not killed arrived, no collision).
    SIGTERM stops the run early. ConfigError if the scenario or the options do not fit."""
    scenario = load_scenario(options.scenario, count=options.count,
                             overrides=options.scenario_overrides())
    out = options.out or Path("runs") / f"{scenario.name}-{time.strftime('%Y%m%d-%H%M%S')}"
    launcher = Launcher(scenario, options, out)

    def _on_term(signum, _frame):
        launcher.stop_requested.set()

    signal.signal(signal.SIGTERM, _on_term)
    summary = launcher.run()
    log.info("run folder %s: success=%s arrived=%d/%d collisions=%d splits=%d merges=%d "
             "fitness=%.0f deg t=%.1f s rtf=%.2f",
             out, summary["success"], len(summary["arrived"]), summary["n_agents"],
             len(summary["collisions"]), summary["splits"], summary["merges"],
             summary["fitness_deg"], summary["sim_s"], summary["realtime_factor"] or 0.0)
    return summary
