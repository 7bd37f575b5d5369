"""``swarm-gs monitor``: the operator's live view of a swarm.

:class:`MonitorModel` keeps the latest state, group report and telemetry of every vehicle, the
world, liveliness and recent events (split, merge, vehicle lost, new epoch); it is fed with
decoded messages (from a ``SwarmBus`` via :meth:`MonitorModel.attach`, or directly in tests).
Two renderings read it: :func:`snapshot_lines` (plain text, one line per vehicle starting with
its id, for scripts and ``--once``) and :func:`render` (a ``rich`` dashboard sized for 80x24:
vehicle table, groups with their homology classes, events and a small map).
:func:`run_live` drives the dashboard at about 5 Hz until q or Ctrl-C and restores the terminal.

Without a scenario the monitor finds the swarm: :func:`discover_swarms` listens (bounded) to the
liveliness tokens of every swarm (``swarm/*/alive/*``), :func:`choose_swarm` takes the only one
heard (or the one asked for, and refuses to guess among several), and
:func:`scenario_for_swarm` draws it with the built-in scenario of the same swarm id, or else
with what is heard (the vehicle count; the world from its ``WorldMsg``; no goal), since the
swarm's messages do not carry its scenario.
"""

from __future__ import annotations

import logging
import math
import os
import select
import sys
import termios
import threading
import time
import tty
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, replace

import numpy as np
from rich.console import Console, Group
from rich.live import Live
from rich.table import Table
from rich.text import Text

from onboard import wire
from onboard.errors import ConfigError, DecodeError
from onboard.planner.grouping import Partition, agreed_partition, change_kind
from onboard.scenario import (
    Scenario,
    VehiclesConfig,
    WorldConfig,
    builtin_scenarios,
    load_scenario,
)
from onboard.transport.base import Transport
from onboard.world import Obstacle

log = logging.getLogger(__name__)

MONITOR_ID = 65000  # bus id of monitors: neither a vehicle nor the ground station


@dataclass(frozen=True)
class VehicleRow:
    """What the dashboard shows about one vehicle."""

    vehicle_id: int
    alive: bool
    group_id: int | None
    members: tuple[int, ...]
    mode: str
    pos_m: np.ndarray | None
    speed_mps: float | None
    neighbours: tuple[int, ...]
    solve_ms: float | None
    link_drops: int | None
    seen_ago_s: float | None
    epoch: int | None
    t_s: float | None
    hclass: tuple[tuple[int, int], ...]


def _drops(counters: dict[str, int]) -> int:
    """Messages the vehicle did not consume: its dropped counters, or received - consumed."""
    dropped = [v for k, v in counters.items() if "drop" in k or "malformed" in k or "rejected" in k]
    if dropped:
        return int(sum(dropped))
    if "received" in counters and "consumed" in counters:
        return max(0, int(counters["received"]) - int(counters["consumed"]))
    return 0


class MonitorModel:
    """Thread-safe picture of the swarm for the dashboard. ``clock`` is wall time [s]."""

    def __init__(self, scenario: Scenario, *, clock: Callable[[], float] = time.monotonic,
                 max_events: int = 50, scenario_known: bool = True) -> None:
        self.scenario = scenario
        # False: a stand-in made from what was heard (its goal is not the swarm's: not drawn)
        self.scenario_known = scenario_known
        self.clock = clock
        self._lock = threading.Lock()
        self.states: dict[int, wire.AgentState] = {}
        self.reports: dict[int, wire.GroupReport] = {}
        self.telemetry: dict[int, wire.Telemetry] = {}
        self.assignments: dict[int, wire.Assignment] = {}
        self.world: wire.WorldMsg | None = None
        self.seen: dict[int, float] = {}
        self.alive: set[int] = set()
        self.ever_alive: set[int] = set()
        self.events: deque[tuple[float, str]] = deque(maxlen=max_events)
        self._partition: Partition | None = None
        self._epoch = 0
        self.track: dict[int, deque] = {}
        self.dropped = 0  # undecodable assignment samples

    # ------------------------------------------------------------ inputs

    def _touch(self, i: int) -> None:
        self.seen[i] = self.clock()

    def on_state(self, m: wire.AgentState) -> None:
        with self._lock:
            self.states[m.sender] = m
            self._touch(m.sender)
            tr = self.track.setdefault(m.sender, deque(maxlen=400))
            if not tr or np.hypot(*(tr[-1] - m.pos_m)) > 0.25:
                tr.append(np.asarray(m.pos_m, dtype=float))

    def on_group_report(self, m: wire.GroupReport) -> None:
        with self._lock:
            self.reports[m.sender] = m
            self._touch(m.sender)
            self._check_groups(m.t_s)

    def on_telemetry(self, m: wire.Telemetry) -> None:
        with self._lock:
            self.telemetry[m.sender] = m
            self._touch(m.sender)

    def on_world(self, m: wire.WorldMsg) -> None:
        with self._lock:
            self.world = m

    def on_assignment(self, m: wire.Assignment) -> None:
        with self._lock:
            old = self.assignments.get(m.receiver)
            if old is None or m.epoch > old.epoch:
                self.assignments[m.receiver] = m
            if m.epoch > self._epoch:
                self._epoch = m.epoch
                self._event(m.t_s, f"epoch {m.epoch} assigned")

    def liveliness(self) -> tuple[bool, set[int]]:
        """(whether any vehicle's liveliness token was heard, the vehicles alive now)."""
        with self._lock:
            return bool(self.ever_alive), set(self.alive)

    def on_alive(self, ident: object, alive: bool) -> None:
        if not wire.is_agent_id(ident):
            return
        i = int(ident)  # type: ignore[call-overload]
        with self._lock:
            if alive:
                if i not in self.alive and i in self.ever_alive:
                    self._event(None, f"vehicle {i} back")
                self.alive.add(i)
                self.ever_alive.add(i)
            elif i in self.alive:
                self.alive.discard(i)
                self._event(None, f"vehicle {i} lost")

    def _event(self, t_s: float | None, text: str) -> None:
        if t_s is None:
            st = [s.t_s for s in self.states.values()]
            t_s = max(st) if st else 0.0
        self.events.append((float(t_s), text))

    def _check_groups(self, t_s: float) -> None:
        part = agreed_partition({i: r.members for i, r in self.reports.items()}, closed=True)
        if part is None:
            return  # views in transition disagree or not everyone reported yet
        if self._partition is None:
            self._partition = part
            return
        if part != self._partition:
            before, self._partition = self._partition, part
            kind = change_kind(before, part)
            self._event(t_s, f"{kind}: {' | '.join(','.join(map(str, g)) for g in part)}")

    def attach(self, bus) -> list:
        """Subscribe to a ``SwarmBus`` (call before ``bus.start()``).

        A monitor's bus uses its own id (:data:`MONITOR_ID`), so that its liveliness token is not
        taken for the ground station's; the assignments to every vehicle are then subscribed to
        here, decoded (and authenticated, with the bus's key) like the bus does. Returns the extra
        subscriptions (closed with the transport).
        """
        bus.on(wire.AgentState, self.on_state)
        bus.on(wire.GroupReport, self.on_group_report)
        bus.on(wire.Telemetry, self.on_telemetry)
        bus.on(wire.WorldMsg, self.on_world)
        bus.on(wire.Assignment, self.on_assignment)
        bus.on_liveliness(self.on_alive)
        if bus.self_id in wire.SERVICE_IDS:
            return []
        expr = f"{wire.key_root(bus.swarm_id)}/gs/assign/*"

        def on_sample(key: str, payload: bytes) -> None:
            try:
                msg = wire.decode(payload, key=bus.key).msg
            except DecodeError as e:
                self.dropped += 1
                log.debug("dropped assignment sample on %s: %s", key, e)
                return
            if isinstance(msg, wire.Assignment) and msg.sender == wire.GROUND_ID:
                self.on_assignment(msg)

        return [bus.transport.subscribe(expr, on_sample)]

    # ------------------------------------------------------------ views

    def vehicle_ids(self) -> list[int]:
        with self._lock:
            return sorted(set(self.states) | set(self.reports) | set(self.telemetry) | self.alive)

    def rows(self) -> list[VehicleRow]:
        now = self.clock()
        with self._lock:
            ids = sorted(set(self.states) | set(self.reports) | set(self.telemetry) | self.alive)
            out = []
            for i in ids:
                st, rep, tel = self.states.get(i), self.reports.get(i), self.telemetry.get(i)
                newest_pos = None
                t_s = None
                speed = None
                mode = "?"
                for m in sorted((x for x in (st, tel) if x is not None), key=lambda x: x.t_s):
                    newest_pos, t_s = np.asarray(m.pos_m, float), m.t_s
                    speed = float(np.hypot(*m.vel_mps))
                    mode = m.mode
                out.append(VehicleRow(
                    vehicle_id=i,
                    alive=i in self.alive or not self.ever_alive,
                    group_id=rep.group_id if rep is not None else (tel.group_id if tel else None),
                    members=tuple(rep.members) if rep is not None else (),
                    mode=mode,
                    pos_m=newest_pos,
                    speed_mps=speed,
                    neighbours=tuple(tel.neighbours) if tel is not None else (),
                    solve_ms=float(tel.prediction_ms) if tel is not None else None,
                    link_drops=_drops(tel.counters) if tel is not None else None,
                    seen_ago_s=(now - self.seen[i]) if i in self.seen else None,
                    epoch=(rep.epoch if rep is not None else (tel.epoch if tel else None)),
                    t_s=t_s,
                    hclass=tuple(rep.hclass) if rep is not None else (),
                ))
            return out

    def groups(self) -> list[tuple[int, tuple[int, ...], list[tuple[tuple[int, int], ...]]]]:
        """``(group_id, members, distinct homology classes of its members)`` per reported group."""
        with self._lock:
            by_gid: dict[tuple[int, ...], list] = {}
            gids: dict[tuple[int, ...], int] = {}
            for r in self.reports.values():
                key = tuple(r.members)
                by_gid.setdefault(key, [])
                if tuple(r.hclass) not in by_gid[key]:
                    by_gid[key].append(tuple(r.hclass))
                gids[key] = min(gids.get(key, r.group_id), r.group_id)
            return [(gids[k], k, v) for k, v in sorted(by_gid.items(), key=lambda kv: gids[kv[0]])]

    def obstacles(self) -> tuple[Obstacle, ...]:
        with self._lock:
            if self.world is not None:
                return tuple(self.world.obstacles)
        return self.scenario.obstacles_at_start()

    def bounds_m(self) -> tuple[np.ndarray, np.ndarray]:
        """(bottom left, top right) of the world [m]: the world message's, else the scenario's."""
        with self._lock:
            if self.world is not None:
                return (np.asarray(self.world.bottom_left_m, float),
                        np.asarray(self.world.top_right_m, float))
        w = self.scenario.world
        return np.asarray(w.bottom_left, float), np.asarray(w.top_right, float)

    def sim_time_s(self) -> float | None:
        with self._lock:
            ts = [m.t_s for m in list(self.states.values()) + list(self.telemetry.values())
                  if m.t_s >= 0]
            return max(ts) if ts else None

    def epoch(self) -> int:
        with self._lock:
            e = [r.epoch for r in self.reports.values()] + [self._epoch]
            return max(e)

    def recent_events(self, n: int = 5) -> list[tuple[float, str]]:
        with self._lock:
            return list(self.events)[-n:]


# ---------------------------------------------------------------- text rendering


def hclass_text(hclass: Iterable[tuple[int, int]], obstacles: Iterable[Obstacle] = ()) -> str:
    """``tower:+1 crossing:-1`` (winding number around each obstacle); ``0`` if none."""
    names = {o.obstacle_id: (o.name or f"o{o.obstacle_id}") for o in obstacles}
    parts = [f"{names.get(oid, f'o{oid}')}:{w:+d}" for oid, w in hclass if w != 0]
    return " ".join(parts) if parts else "0"


def _ids_short(ids: Sequence[int], width: int) -> str:
    """``1,2,3`` or, if longer than ``width``, as many as fit and ``+k`` more."""
    text = ",".join(map(str, ids))
    if len(text) <= width:
        return text or "-"
    for k in range(len(ids) - 1, 0, -1):
        head = ",".join(map(str, ids[:k])) + f"+{len(ids) - k}"
        if len(head) <= width:
            return head
    return f"{len(ids)} nbrs"[:width]


def _fmt(v: float | None, spec: str, missing: str = "-") -> str:
    return missing if v is None or not math.isfinite(v) else format(v, spec)


def snapshot_lines(model: MonitorModel) -> list[str]:
    """Plain-text snapshot: ``#`` header lines, then one line per vehicle starting with its id."""
    obstacles = model.obstacles()
    t = model.sim_time_s()
    rows = model.rows()
    name = model.scenario.name if model.scenario_known else "unknown"
    lines = [
        f"# swarm {model.scenario.swarm_id} scenario {name} "
        f"t={_fmt(t, '.2f')}s vehicles={len(rows)} alive={sum(r.alive for r in rows)} "
        f"epoch={model.epoch()}"
    ]
    for r in rows:
        pos = "-" if r.pos_m is None else f"({r.pos_m[0]:.2f},{r.pos_m[1]:.2f})"
        lines.append(
            f"{r.vehicle_id} group={'-' if r.group_id is None else r.group_id} "
            f"members={','.join(map(str, r.members)) or '-'} mode={r.mode} pos={pos} "
            f"speed={_fmt(r.speed_mps, '.2f')} nb={','.join(map(str, r.neighbours)) or '-'} "
            f"solve_ms={_fmt(r.solve_ms, '.1f')} drops={'-' if r.link_drops is None else r.link_drops} "
            f"seen={_fmt(r.seen_ago_s, '.1f')}s epoch={'-' if r.epoch is None else r.epoch} "
            f"alive={'yes' if r.alive else 'no'}"
        )
    for gid, members, classes in model.groups():
        cls = "; ".join(hclass_text(c, obstacles) for c in classes)
        lines.append(f"# group {gid}: {','.join(map(str, members))} class {cls}")
    for t_s, text in model.recent_events(5):
        lines.append(f"# event t={t_s:.1f}s {text}")
    return lines


def ascii_map(model: MonitorModel, width: int = 34, height: int = 9) -> list[str]:
    """A character map of the world: x to the right, y up; obstacles ``#`` (radio-blocking
    ``X``), the goal ``G``, travelled tracks ``.``, vehicles by the last digit of their id."""
    sc = model.scenario
    bl, tr = model.bounds_m()
    grid = [[" "] * width for _ in range(height)]
    span = np.maximum(tr - bl, 1e-9)

    def cell(p: np.ndarray) -> tuple[int, int] | None:
        c = int((p[0] - bl[0]) / span[0] * (width - 1) + 0.5)
        r = int((tr[1] - p[1]) / span[1] * (height - 1) + 0.5)
        if 0 <= c < width and 0 <= r < height:
            return r, c
        return None

    t = model.sim_time_s() or 0.0
    for o in model.obstacles():
        corners = o.corners_at(t)
        lo, hi = corners.min(axis=0), corners.max(axis=0)
        xs = np.linspace(lo[0], hi[0], max(2, int((hi[0] - lo[0]) / span[0] * width * 2) + 2))
        ys = np.linspace(lo[1], hi[1], max(2, int((hi[1] - lo[1]) / span[1] * height * 2) + 2))
        for x in xs:
            for y in ys:
                rc = cell(np.array([x, y]))
                if rc is not None:
                    grid[rc[0]][rc[1]] = "X" if o.blocks_radio else "#"
    with model._lock:
        trails = [list(tr) for tr in model.track.values()]
    for trail in trails:
        for p in trail[:-1]:
            rc = cell(p)
            if rc is not None and grid[rc[0]][rc[1]] == " ":
                grid[rc[0]][rc[1]] = "."
    g = cell(np.asarray(sc.goal.center, float)) if model.scenario_known else None
    if g is not None:
        grid[g[0]][g[1]] = "G"
    for r in model.rows():
        if r.pos_m is None:
            continue
        rc = cell(r.pos_m)
        if rc is not None:
            grid[rc[0]][rc[1]] = str(r.vehicle_id % 10) if r.alive else "x"
    return ["".join(row) for row in grid]


# ---------------------------------------------------------------- rich dashboard


_BOTTOM_LINES = 9  # the map's height: groups and events share it, so 12 vehicles fit in 24 lines
_GROUP_STYLES = ("cyan", "magenta", "green", "yellow", "blue", "red", "bright_white")


def render(model: MonitorModel, status: str = "") -> Group:
    """The dashboard as one ``rich`` renderable (fits 80x24 for up to ~12 vehicles);
    ``status``: a line under the header (the operator commands' keys and answers)."""
    obstacles = model.obstacles()
    rows = model.rows()
    t = model.sim_time_s()
    head = Text.assemble(
        (f" swarm {model.scenario.swarm_id} ", "bold reverse"),
        f"  t={_fmt(t, '.1f')} s  vehicles {sum(r.alive for r in rows)}/{len(rows)} alive  "
        f"epoch {model.epoch()}   q quits",
    )
    gids = sorted({r.group_id for r in rows if r.group_id is not None})
    style_of = {g: _GROUP_STYLES[k % len(_GROUP_STYLES)] for k, g in enumerate(gids)}
    table = Table(box=None, pad_edge=False, show_edge=False, padding=(0, 1), header_style="bold")
    for name, justify in (("id", "right"), ("grp", "right"), ("mode", "left"),
                          ("x", "right"), ("y", "right"), ("v", "right"), ("nbrs", "left"),
                          ("ms", "right"), ("drop", "right"), ("seen", "right")):
        table.add_column(name, justify=justify, no_wrap=True)  # type: ignore[arg-type]
    for r in rows:
        style = style_of.get(r.group_id, "") if r.alive else "dim strike"
        table.add_row(
            str(r.vehicle_id),
            "-" if r.group_id is None else str(r.group_id),
            (r.mode if r.alive else "LOST")[:8],
            "-" if r.pos_m is None else f"{r.pos_m[0]:.1f}",
            "-" if r.pos_m is None else f"{r.pos_m[1]:.1f}",
            _fmt(r.speed_mps, ".1f"),
            _ids_short(r.neighbours, 11),
            _fmt(r.solve_ms, ".0f"),
            "-" if r.link_drops is None else str(r.link_drops),
            _fmt(r.seen_ago_s, ".1f"),
            style=style,
        )
    side = Text()
    side.append("groups\n", style="bold")
    groups = model.groups()
    shown = groups[:5]
    for gid, members, classes in shown:
        cls = "; ".join(hclass_text(c, obstacles) for c in classes)
        side.append(f" {gid}: {','.join(map(str, members))}"[:22], style=style_of.get(gid, ""))
        side.append(f"  [{cls}]"[:20] + "\n")
    if len(groups) > len(shown):
        side.append(f" ... {len(groups) - len(shown)} more\n")
    side.append("events\n", style="bold")
    room = max(1, _BOTTOM_LINES - 2 - min(len(groups), len(shown) + 1))
    for t_s, text in model.recent_events(room):
        side.append(f" {t_s:6.1f} {text}"[:42] + "\n")
    bottom = Table.grid(padding=(0, 2))
    bottom.add_column(width=42, no_wrap=True)
    bottom.add_column(no_wrap=True)
    bottom.add_row(side, Text("\n".join(ascii_map(model)), style="white on grey11"))
    if status:
        head.append("\n " + status[:78], style="bold yellow")
    return Group(head, table, bottom)


class _Keys:
    """Non-blocking single-key input on a terminal (cbreak mode; restored on close)."""

    def __init__(self, stream) -> None:
        self.stream = stream
        self.fd: int | None = None
        self._old = None
        try:
            if stream.isatty():
                self.fd = stream.fileno()
                self._old = termios.tcgetattr(self.fd)
                tty.setcbreak(self.fd)
        except (OSError, ValueError, termios.error) as e:
            log.debug("no key input: %s", e)
            self.fd = None

    def read(self, timeout_s: float) -> str:
        if self.fd is None:
            time.sleep(timeout_s)
            return ""
        ready, _, _ = select.select([self.fd], [], [], timeout_s)
        if not ready:
            return ""
        try:
            return os.read(self.fd, 32).decode("utf-8", "replace")
        except OSError:
            return ""

    def close(self) -> None:
        if self.fd is not None and self._old is not None:
            termios.tcsetattr(self.fd, termios.TCSADRAIN, self._old)
            self.fd = None


def run_live(model: MonitorModel, *, rate_hz: float = 5.0, stop: threading.Event | None = None,
             stdin=None, console=None, commands=None) -> int:
    """Show the dashboard until q, Ctrl-C or ``stop``; the terminal is restored on every exit.
    ``commands`` (a :class:`groundstation.commands.CommandKeys`): every other key goes to it,
    and its status line is shown."""
    stop = stop or threading.Event()
    console = console or Console()
    keys = _Keys(stdin or sys.stdin)
    period = 1.0 / rate_hz
    try:
        def status() -> str:
            return commands.status() if commands is not None else ""

        with Live(render(model, status()), console=console, screen=True, auto_refresh=False,
                  transient=True) as live:
            while not stop.is_set():
                pressed = keys.read(period)
                if "q" in pressed.lower():
                    break
                if commands is not None:
                    commands.on_key(pressed)
                live.update(render(model, status()), refresh=True)
    except KeyboardInterrupt:
        pass
    finally:
        keys.close()
    return 0


def wait_for_data(model: MonitorModel, *, expected: int, timeout_s: float,
                  stop: threading.Event | None = None,
                  vehicles: Iterable[int] = (), settle_s: float = 0.5) -> bool:
    """Wait (bounded) until ``expected`` vehicles, the ``vehicles`` named (those discovery
    found), every vehicle alive and every vehicle heard at all have a position and a group
    report (or at least one vehicle when the timeout is reached). Vehicles alive are known once
    the model has heard the liveliness tokens itself: discovery may have found the swarm from
    its first tokens on a busy machine, so the snapshot also waits (bounded) for the model's own
    view of who is alive, and for a vehicle whose messages came before its token (in one CI run
    a swarm's vehicle 0 was missing from both discovery and the snapshot while 1 and 2 were
    shown). The vehicles of one step come moments apart, so the set must also stay the same for
    ``settle_s``. True if any vehicle was heard."""
    want = {int(i) for i in vehicles}
    deadline = time.monotonic() + timeout_s
    stable: tuple[frozenset[int], float] | None = None  # (the complete set, since when)
    while time.monotonic() < deadline and not (stop and stop.is_set()):
        rows = model.rows()
        full = {r.vehicle_id for r in rows if r.pos_m is not None and r.group_id is not None}
        heard_alive, live = model.liveliness()
        if (len(full) >= expected and want <= full and heard_alive and live <= full
                and all(r.vehicle_id in full for r in rows)):
            now = time.monotonic()
            if stable is None or stable[0] != frozenset(full):
                stable = (frozenset(full), now)
            if now - stable[1] >= settle_s:
                return True
        else:
            stable = None
        time.sleep(0.05)
    return any(r.pos_m is not None for r in model.rows())


# ---------------------------------------------------------------- finding the swarm


@dataclass(frozen=True)
class SwarmSeen:
    """A swarm heard on the network: the vehicles and the other tokens (``recorder``, the
    ground station's and the simulator's ids) alive in it."""

    swarm_id: str
    vehicles: tuple[int, ...]
    services: tuple[str, ...] = ()

    def describe(self) -> str:
        n = len(self.vehicles)
        return f"{self.swarm_id} ({n} vehicle{'s' if n != 1 else ''})"


def discover_swarms(transport: Transport, *, timeout_s: float, settle_s: float = 1.0,
                    swarm_id: str | None = None,
                    stop: threading.Event | None = None,
                    peers: Callable[[], int] | None = None, expect_peers: int = 0,
                    peer_wait_s: float = 5.0) -> list[SwarmSeen]:
    """The swarms (or only ``swarm_id``) whose vehicles' liveliness tokens are seen within
    ``timeout_s``: once a first vehicle is heard, until none has come for ``settle_s``. With
    ``peers`` (the number of Zenoh peers connected now) and ``expect_peers`` (the endpoints the
    session was told to connect to), the quiet period also waits, up to ``peer_wait_s`` from
    the start, for that many peers: a peer whose session opens late (a loaded machine) brings
    its swarm's tokens late. Sorted by swarm id; swarms without a live vehicle are left out."""
    tokens: dict[str, set[str]] = {}
    lock = threading.Lock()
    heard = threading.Event()

    def on_alive(key: str, alive: bool) -> None:
        try:
            parsed = wire.parse_key(key)
        except DecodeError:
            return
        if parsed.kind != wire.KIND_ALIVE:
            return
        with lock:
            names = tokens.setdefault(parsed.swarm_id, set())
            if alive:
                names.add(parsed.name)
            else:
                names.discard(parsed.name)
        if alive and wire.is_agent_id(parsed.agent_id):
            heard.set()

    def count() -> int:
        with lock:
            return sum(len(names) for names in tokens.values())

    sub = transport.subscribe_liveliness(wire.key_alive_any(swarm_id), on_alive)
    start = time.monotonic()
    deadline = start + timeout_s
    peers_by = min(deadline, start + peer_wait_s)

    def peers_pending() -> bool:
        if peers is None or expect_peers <= 0 or time.monotonic() >= peers_by:
            return False
        try:
            return peers() < expect_peers
        except Exception:  # a transport that cannot say: do not wait for it
            return False

    try:
        while not heard.wait(0.05):
            if time.monotonic() >= deadline or (stop is not None and stop.is_set()):
                break
        # the others' tokens come within moments of the first (from each peer its own; later
        # on a loaded machine): wait until none has come for ``settle_s``, within the timeout
        quiet_until, seen = time.monotonic() + settle_s, count()
        while heard.is_set() and time.monotonic() < deadline and (
                time.monotonic() < quiet_until or peers_pending()):
            if stop is not None and stop.is_set():
                break
            time.sleep(0.05)
            if count() != seen:
                quiet_until, seen = time.monotonic() + settle_s, count()
    finally:
        sub.close()
    out = []
    with lock:
        for sid, names in sorted(tokens.items()):
            ids = sorted(int(n) for n in names if n.isdigit() and wire.is_agent_id(int(n)))
            if ids:
                out.append(SwarmSeen(sid, tuple(ids), tuple(sorted(n for n in names
                                                                   if not n.isdigit()
                                                                   or int(n) not in ids))))
    log.info("swarms heard: %s", ", ".join(s.describe() for s in out) or "none")
    return out


class NothingHeard(ConfigError):
    """No swarm (or not the one asked for) was heard: the monitor exits 1, as when the vehicles
    of a given scenario stay silent."""


def choose_swarm(seen: Sequence[SwarmSeen], wanted: str | None, *, waited_s: float) -> SwarmSeen:
    """The only swarm heard, or ``wanted``; NothingHeard, or ConfigError among several swarms,
    saying what was heard otherwise."""
    if wanted is not None:
        for s in seen:
            if s.swarm_id == wanted:
                return s
        raise NothingHeard(f"no vehicle of swarm {wanted} heard within {waited_s:g} s"
                          + (f" (heard: {', '.join(s.describe() for s in seen)})" if seen else ""))
    if not seen:
        raise NothingHeard(f"no swarm heard within {waited_s:g} s (no vehicle's liveliness "
                          "token): is it running, and is this the right Zenoh network "
                          "(--zenoh-base-port / --zenoh-config)?")
    if len(seen) > 1:
        raise ConfigError(f"{len(seen)} swarms heard: {', '.join(s.describe() for s in seen)}: "
                          "pass --swarm-id with the one to show")
    return seen[0]


def scenario_for_swarm(seen: SwarmSeen) -> tuple[Scenario, bool]:
    """``(scenario, known)`` to draw a discovered swarm with: the built-in scenario whose swarm id
    it has (with the heard vehicle count), else a stand-in with the count alone (``known``
    False). The swarm's messages do not carry its scenario, so either is a fallback."""
    count = max(seen.vehicles) + 1
    for name in builtin_scenarios():
        sc = load_scenario(name)
        if sc.swarm_id == seen.swarm_id:
            if sc.vehicles.count != count:
                try:
                    sc = load_scenario(name, count=count)
                except ConfigError as e:
                    log.warning("built-in scenario %r does not take %d vehicles: %s", name,
                                count, e)
                    break
            log.warning("swarm %s does not announce its scenario: drawn with the built-in "
                        "scenario %r of the same swarm id, %d vehicles as heard (--scenario "
                        "overrides)", seen.swarm_id, name, count)
            return sc, True
    log.warning("swarm %s does not announce its scenario and no built-in one has its id: "
                "showing the %d vehicles heard, the world from its messages and no goal "
                "(--scenario gives the map)", seen.swarm_id, count)
    stand_in = Scenario(name="unknown", swarm_id=seen.swarm_id, world=WorldConfig(),
                        vehicles=replace(VehiclesConfig(), count=count))
    return stand_in, False
