"""``swarm-gs report RUN_DIR``: the picture and the summary of one run.

Works from whatever the run folder holds:

- ``traffic.mcap``'s own description (:func:`onboard.recording.read_recording_info`): the
  scenario, unless ``--scenario`` is given;
- ``summary.json`` (the launcher's): scenario parameters (for older recordings), metrics,
  split/merge events;
- ``ground_truth.csv`` (columns t,id,x,y,vx,vy,ax,ay,armed,mode) or ``ground_truth.npz`` (same
  arrays): the travelled paths;
- ``traffic.mcap``: plans (``Telemetry.plan_m``), groups (the ground station's ``Assignment``
  members; without a ground station the vehicles' views, ``GroupReport`` /
  ``Telemetry.members``), the world (``WorldMsg``: obstacles, the moving ones' tracks), and the
  vehicles' own positions when there is no ground truth.

``trajectories.png`` follows the paper's Figures 1-3: an overview (obstacles, radio-blocking ones
hatched, travelled paths in grey, the moving obstacles' tracks, split and merge points) and one
panel per snapshot time with the plans of that moment coloured by group. ``--animate`` adds
``trajectories.gif`` (:func:`render_animation`): the same map as the swarm flies, at a chosen
speed-up, the frame count bounded. Matplotlib, Agg backend.
"""

from __future__ import annotations

import contextlib
import csv
import json
import logging
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from onboard import wire
from onboard.errors import ConfigError, DecodeError
from onboard.planner.grouping import agreed_partition, group_changes
from onboard.recording import SOURCE_DATA, read_recording, read_recording_info
from onboard.scenario import Scenario, load_scenario, scenario_from_dict
from onboard.world import Obstacle

log = logging.getLogger(__name__)


# ---------------------------------------------------------------- loading


@dataclass
class RunData:
    """What could be read from a run folder (every part optional)."""

    run_dir: Path
    sources: list[str] = field(default_factory=list)
    summary: dict | None = None
    scenario: Scenario | None = None
    # travelled paths: id -> (T,) times [s] and (T, 2) positions [m]
    paths: dict[int, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    # telemetry: id -> list of (t_s, plan (H, 2), members or (), group_id)
    plans: dict[int, list[tuple[float, np.ndarray, tuple[int, ...], int]]] = field(default_factory=dict)
    # group views: id -> list of (t_s, step, members)
    views: dict[int, list[tuple[float, int, tuple[int, ...]]]] = field(default_factory=dict)
    # ground-station assignments: id -> list of (t_s, epoch, members), first copy of each epoch
    assignments: dict[int, list[tuple[float, int, tuple[int, ...]]]] = field(default_factory=dict)
    worlds: list[wire.WorldMsg] = field(default_factory=list)
    events: list[dict] = field(default_factory=list)  # {"t", "kind", "groups"}
    malformed: int = 0

    @property
    def t_end_s(self) -> float:
        ts = [float(t[-1]) for t, _ in self.paths.values() if len(t)]
        ts += [p[-1][0] for p in self.plans.values() if p]
        return max(ts) if ts else 0.0

    def obstacles(self) -> tuple[Obstacle, ...]:
        if self.worlds:
            return tuple(self.worlds[0].obstacles)
        if self.scenario is not None:
            return self.scenario.obstacles_at_start()
        return ()


def scenario_from_summary(summary: dict) -> Scenario | None:
    """The scenario recorded in a launcher summary (``parameters``), or None."""
    params = summary.get("parameters")
    if not isinstance(params, dict):
        return None
    data = {k: v for k, v in params.items() if k != "source"}
    try:
        return scenario_from_dict(data, source="summary.json")
    except (ConfigError, TypeError, ValueError) as e:
        log.warning("summary.json parameters are not a usable scenario: %s", e)
        return None


def recorded_scenario(run_dir: Path) -> Scenario | None:
    """The scenario that the run's ``traffic.mcap`` names (None: no recording, or an older one
    that does not name it; an unreadable one is only warned about, the report goes on)."""
    path = run_dir / "traffic.mcap"
    if not path.is_file():
        return None
    try:
        info = read_recording_info(path)
    except ConfigError as e:
        log.warning("%s", e)
        return None
    return info.scenario if info is not None else None


def _read_ground_truth(run_dir: Path) -> dict[str, np.ndarray] | None:
    npz = run_dir / "ground_truth.npz"
    if npz.exists():
        with np.load(npz, allow_pickle=False) as z:
            return {k: np.asarray(z[k]) for k in ("t", "id", "x", "y") if k in z}
    path = run_dir / "ground_truth.csv"
    if not path.exists():
        return None
    cols: dict[str, list[float]] = {"t": [], "id": [], "x": [], "y": []}
    with path.open(newline="", encoding="utf-8") as fh:
        reader = csv.DictReader(fh)
        missing = {"t", "id", "x", "y"} - set(reader.fieldnames or ())
        if missing:
            raise ConfigError(f"{path}: missing column(s) {sorted(missing)}")
        for n, row in enumerate(reader, start=2):
            try:
                vals = [float(row[k]) for k in ("t", "id", "x", "y")]
            except (TypeError, ValueError) as e:
                raise ConfigError(f"{path}: line {n}: not a number: {e}") from e
            for k, v in zip(("t", "id", "x", "y"), vals, strict=True):
                cols[k].append(v)
    return {k: np.asarray(v) for k, v in cols.items()}


def _paths_from_columns(gt: dict[str, np.ndarray]) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    out = {}
    ids = gt["id"].astype(int)
    for i in sorted(set(ids.tolist())):
        sel = ids == i
        t = gt["t"][sel]
        order = np.argsort(t, kind="stable")
        xy = np.column_stack([gt["x"][sel], gt["y"][sel]])[order]
        ok = np.all(np.isfinite(xy), axis=1)
        out[i] = (t[order][ok], xy[ok])
    return out


def _read_traffic(run_dir: Path, data: RunData) -> None:
    path = run_dir / "traffic.mcap"
    if not path.exists():
        return
    state_paths: dict[int, list[tuple[float, np.ndarray]]] = {}
    for s in read_recording(path):
        if s.source != SOURCE_DATA:
            continue
        if "/admm/" in s.key:
            continue  # not needed here and the bulk of the traffic
        try:
            msg = wire.decode(s.payload).msg
        except DecodeError:
            data.malformed += 1
            continue
        if isinstance(msg, wire.Telemetry):
            data.plans.setdefault(msg.sender, []).append(
                (msg.t_s, np.asarray(msg.plan_m, float), tuple(getattr(msg, "members", ()) or ()),
                 msg.group_id))
            state_paths.setdefault(msg.sender, []).append((msg.t_s, np.asarray(msg.pos_m, float)))
        elif isinstance(msg, wire.GroupReport):
            data.views.setdefault(msg.sender, []).append((msg.t_s, msg.step, tuple(msg.members)))
        elif isinstance(msg, wire.AgentState):
            if msg.t_s >= 0:
                state_paths.setdefault(msg.sender, []).append((msg.t_s, np.asarray(msg.pos_m, float)))
        elif isinstance(msg, wire.WorldMsg):
            data.worlds.append(msg)
        elif isinstance(msg, wire.Assignment):
            rows = data.assignments.setdefault(msg.receiver, [])
            if all(e != msg.epoch for _, e, _ in rows):
                rows.append((msg.t_s, msg.epoch, tuple(msg.members)))
    for v in data.plans.values():
        v.sort(key=lambda r: r[0])
    for v in data.views.values():
        v.sort(key=lambda r: r[0])
    for v in data.assignments.values():
        v.sort(key=lambda r: (r[0], r[1]))
    if not data.paths:
        for i, rows in state_paths.items():
            rows.sort(key=lambda r: r[0])
            data.paths[i] = (np.array([r[0] for r in rows]), np.array([r[1] for r in rows]))
    data.sources.append("traffic.mcap")


def events_from_views(data: RunData) -> list[dict]:
    """Split/merge events from the recorded group views (when summary.json has none)."""
    by_step: dict[int, dict[int, tuple[int, ...]]] = {}
    t_of: dict[int, float] = {}
    for i, rows in data.views.items():
        for t, k, members in rows:
            by_step.setdefault(k, {})[i] = members
            t_of[k] = max(t_of.get(k, t), t)
    ids = set(data.views)
    parts = []
    for k in sorted(by_step):
        if set(by_step[k]) != ids:
            continue
        part = agreed_partition(by_step[k])
        if part is not None:  # else the views disagree at this step
            parts.append((k, t_of[k], part))
    return [{"t": c.t_s, "kind": c.kind, "groups": [list(g) for g in c.groups]}
            for c in group_changes(parts)]


def load_run(run_dir: str | os.PathLike[str], scenario: Scenario | None = None) -> RunData:
    """Read what exists in ``run_dir``; ConfigError if it is not a folder or holds nothing usable."""
    d = Path(run_dir)
    if not d.is_dir():
        raise ConfigError(f"{d}: not a run folder")
    data = RunData(run_dir=d, scenario=scenario)
    if data.scenario is None:
        data.scenario = recorded_scenario(d)
    sp = d / "summary.json"
    if sp.exists():
        try:
            data.summary = json.loads(sp.read_text(encoding="utf-8"))
        except (OSError, ValueError) as e:
            raise ConfigError(f"{sp}: not readable JSON: {e}") from e
        data.sources.append("summary.json")
        if data.scenario is None:
            data.scenario = scenario_from_summary(data.summary)
            if data.scenario is None and isinstance(data.summary.get("scenario"), str):
                with contextlib.suppress(ConfigError):
                    data.scenario = load_scenario(data.summary["scenario"])
        ev = data.summary.get("events")
        if isinstance(ev, list):
            data.events = [e for e in ev if isinstance(e, dict) and "t" in e and "kind" in e]
    gt = _read_ground_truth(d)
    if gt is not None:
        data.paths = _paths_from_columns(gt)
        data.sources.append("ground_truth")
    _read_traffic(d, data)
    if not data.events and data.views:
        data.events = events_from_views(data)
    if not data.paths and not data.plans and data.summary is None:
        raise ConfigError(
            f"{d}: nothing to report: expected summary.json, ground_truth.csv/.npz or traffic.mcap"
        )
    return data


# ---------------------------------------------------------------- queries


def position_at(data: RunData, i: int, t_s: float) -> np.ndarray | None:
    if i not in data.paths:
        return None
    t, xy = data.paths[i]
    if len(t) == 0:
        return None
    return np.array([np.interp(t_s, t, xy[:, 0]), np.interp(t_s, t, xy[:, 1])])


def plan_at(data: RunData, i: int, t_s: float):
    """The last telemetry of vehicle i at or before ``t_s`` (None if there is none)."""
    rows = data.plans.get(i)
    if not rows:
        return None
    times = [r[0] for r in rows]
    k = int(np.searchsorted(times, t_s, side="right")) - 1
    return rows[k] if k >= 0 else None


def members_at(data: RunData, i: int, t_s: float) -> tuple[int, ...]:
    """Vehicle i's group at ``t_s``: the ground station's latest assignment (the whole swarm
    before the first one), or, in a run without ground station, its own reported view."""
    if data.assignments:
        rows = data.assignments.get(i, [])
        k = int(np.searchsorted([r[0] for r in rows], t_s, side="right")) - 1
        if k >= 0:
            return rows[k][2]
        n = data.scenario.vehicles.count if data.scenario is not None else len(data.paths)
        return tuple(range(n))
    p = plan_at(data, i, t_s)
    if p is not None and p[2]:
        return p[2]
    rows = data.views.get(i)
    if rows:
        times = [r[0] for r in rows]
        k = int(np.searchsorted(times, t_s, side="right")) - 1
        if k >= 0:
            return rows[k][2]
    return ()


def snapshot_times(data: RunData, n: int) -> list[float]:
    """``n`` moments worth a panel: each split/merge (a little after, once the new plans are
    made), filled up with evenly spaced times of the run."""
    t_end = data.t_end_s
    if t_end <= 0 or n <= 0:
        return []
    lead = 1.0
    chosen = sorted({min(t_end, float(e["t"]) + lead) for e in data.events
                     if e.get("kind") in ("split", "merge")})[:n]
    spacing = t_end / (n + 1)
    k = 1
    while len(chosen) < n and k <= 4 * n:
        cand = min(t_end, k * t_end / (n + 1) * 1.0)
        if all(abs(cand - c) > 0.5 * spacing for c in chosen):
            chosen.append(cand)
        k += 1
    return sorted(chosen)[:n]


# ---------------------------------------------------------------- drawing


_COLOURS = ("tab:green", "tab:purple", "tab:orange", "tab:blue", "tab:red", "tab:brown",
            "tab:pink", "tab:olive", "tab:cyan")


def _draw_obstacles(ax, obstacles: Sequence[Obstacle], t_s: float | None, *, track_t=None) -> None:
    from matplotlib.patches import Polygon  # heavy, only for the figure (see render_report)

    for o in obstacles:
        when = 0.0 if t_s is None else t_s
        if o.moving and track_t is not None:
            c0, c1 = o.center_at(track_t[0]), o.center_at(track_t[1])
            ax.plot([c0[0], c1[0]], [c0[1], c1[1]], ls="--", color="0.35", lw=1.0, zorder=2)
            ax.annotate("", xy=c1, xytext=c0 + 0.85 * (c1 - c0),
                        arrowprops={"arrowstyle": "->", "color": "0.35"}, zorder=2)
            for tt in np.linspace(track_t[0], track_t[1], 5)[:-1]:
                ax.add_patch(Polygon(o.corners_at(tt), closed=True, fc="none", ec="0.6",
                                     lw=0.6, ls=":", zorder=2))
        face = "#f4c7c3" if o.blocks_radio else "0.75"
        ax.add_patch(Polygon(o.corners_at(when), closed=True, fc=face, ec="black", lw=0.8,
                             hatch="xx" if o.blocks_radio else None, zorder=3))
        if o.blocks_radio:
            corners = o.corners_at(when)
            top = (float(corners[:, 0].mean()), float(corners[:, 1].max()))
            ax.annotate("blocks radio", top, xytext=(0, 3), textcoords="offset points",
                        ha="center", va="bottom", fontsize=7, color="darkred", zorder=6)


def _group_colour(members: tuple[int, ...], palette: dict[tuple[int, ...], str]) -> str:
    if members not in palette:
        palette[members] = _COLOURS[len(palette) % len(_COLOURS)]
    return palette[members]


def _event_points(data: RunData) -> list[tuple[str, float, np.ndarray]]:
    out = []
    for e in data.events:
        if e.get("kind") == "command":  # an operator command: at the swarm's centre then
            t = float(e["t"])
            pts = [position_at(data, i, t) for i in sorted(data.paths)]
            pts = [p for p in pts if p is not None]
            if pts:
                out.append((str(e.get("command", "command")), t, np.mean(pts, axis=0)))
            continue
        if e.get("kind") not in ("split", "merge"):
            continue
        t = float(e["t"])
        for g in e.get("groups", []):
            pts = [position_at(data, int(i), t) for i in g]
            pts = [p for p in pts if p is not None]
            if pts:
                out.append((e["kind"], t, np.mean(pts, axis=0)))
    return out


def _setup_axes(ax, data: RunData) -> None:
    sc = data.scenario
    if data.worlds:
        bl, tr = data.worlds[0].bottom_left_m, data.worlds[0].top_right_m
    elif sc is not None:
        bl, tr = np.array(sc.world.bottom_left), np.array(sc.world.top_right)
    else:
        allp = np.concatenate([xy for _, xy in data.paths.values() if len(xy)] or [np.zeros((1, 2))])
        bl, tr = allp.min(axis=0) - 5, allp.max(axis=0) + 5
    ax.set_xlim(bl[0], tr[0])
    ax.set_ylim(bl[1], tr[1])
    ax.set_aspect("equal")
    ax.set_xlabel("x north [m]", fontsize=8)
    ax.set_ylabel("y east [m]", fontsize=8)
    ax.tick_params(labelsize=7)
    ax.grid(True, lw=0.3, alpha=0.5)
    if sc is not None:
        g = np.asarray(sc.goal.center)
        ax.plot(*g, marker="*", ms=11, color="gold", mec="black", zorder=7, ls="none")


def _draw_paths(ax, data: RunData, until_s: float | None) -> None:
    for _i, (t, xy) in sorted(data.paths.items()):
        sel = xy if until_s is None else xy[t <= until_s]
        if len(sel) > 1:
            ax.plot(sel[:, 0], sel[:, 1], color="0.55", lw=0.8, zorder=4)


def _draw_events(ax, data: RunData, until_s: float | None, *, labels: bool = True) -> None:
    for kind, t, p in _event_points(data):
        if until_s is not None and t > until_s:
            continue
        if kind == "split":
            ax.plot(*p, marker="v", ms=9, color="tab:red", mec="black", zorder=8, ls="none")
        elif kind == "merge":
            ax.plot(*p, marker="D", ms=8, color="tab:blue", mec="black", zorder=8, ls="none")
        else:  # an operator command
            ax.plot(*p, marker="s", ms=8, color="tab:orange", mec="black", zorder=8, ls="none")
        if labels:
            ax.annotate(f"{kind} {t:.1f} s", p, xytext=(4, -11), textcoords="offset points",
                        fontsize=7, zorder=8)


def _draw_snapshot(ax, data: RunData, t_s: float, palette, *, marker_ms: float = 4.0) -> list[str]:
    """Plans and positions at ``t_s``; returns a text per group for the title."""
    seen: dict[tuple[int, ...], str] = {}
    for i in sorted(set(data.plans) | set(data.paths)):
        members = members_at(data, i, t_s) or ()
        colour = _group_colour(members, palette) if members else "black"
        p = plan_at(data, i, t_s)
        if p is not None and len(p[1]):
            ax.plot(p[1][:, 0], p[1][:, 1], color=colour, lw=1.4, zorder=5)
        pos = position_at(data, i, t_s)
        if pos is not None:
            ax.plot(*pos, marker="o", ms=marker_ms, color=colour, mec="black", mew=0.4, zorder=6)
        if members:
            seen[members] = colour
    return [f"{','.join(map(str, g))}" for g in sorted(seen)]


@dataclass(frozen=True)
class AnimationOptions:
    """``trajectories.gif``: ``speedup`` simulated seconds per second shown, at ``fps`` frames
    per second unless that would take more than ``max_frames`` (then fewer frames per second,
    the speed-up kept); ``width_in`` x ``dpi`` pixels wide. ``out`` None: RUN_DIR/trajectories.gif."""

    speedup: float = 4.0
    fps: float = 10.0
    max_frames: int = 240
    width_in: float = 8.0
    dpi: float = 80.0
    hold_s: float = 1.5  # the last frame is shown this long before the loop starts again
    out: Path | None = None

    def __post_init__(self) -> None:
        for name, ok, expected in (("speedup", self.speedup > 0, "a factor > 0"),
                                   ("fps", 0 < self.fps <= 50, "a rate in (0, 50] Hz"),
                                   ("max_frames", 2 <= self.max_frames <= 5000, "2..5000 frames"),
                                   ("width_in", 2 <= self.width_in <= 30, "2..30 inches"),
                                   ("dpi", 20 <= self.dpi <= 300, "20..300"),
                                   ("hold_s", 0 <= self.hold_s <= 30, "0..30 s")):
            if not ok:
                raise ConfigError(f"animation {name} = {getattr(self, name)!r}: expected {expected}")

    def frame_times(self, t_end_s: float) -> tuple[np.ndarray, float]:
        """Simulated times of the frames [s] and the frame rate [Hz] that keeps the speed-up."""
        shown_s = max(t_end_s, 0.0) / self.speedup
        intervals = max(1, min(self.max_frames - 1, round(shown_s * self.fps)))
        fps = intervals / shown_s if shown_s > 0 else self.fps
        return np.linspace(0.0, max(t_end_s, 0.0), intervals + 1), fps


def _figure_size(data: RunData, width_in: float) -> tuple[float, float]:
    """(width, height) [in] of one map panel with room for its title and axis labels."""
    if data.worlds:
        span = np.asarray(data.worlds[0].top_right_m) - np.asarray(data.worlds[0].bottom_left_m)
    elif data.scenario is not None:
        span = np.subtract(data.scenario.world.top_right, data.scenario.world.bottom_left)
    else:
        span = np.array([2.0, 1.0])
    aspect = float(span[1] / span[0]) if span[0] > 0 else 0.5
    return width_in, width_in * aspect + 0.9


def render_animation(data: RunData, options: AnimationOptions = AnimationOptions()) -> Path:
    """Write the swarm flying as an animated GIF (matplotlib's PillowWriter): obstacles where
    they are at each moment (radio-blocking ones hatched), travelled paths, vehicles and their
    current plans coloured by group, split (triangle) and merge (diamond) points once they
    happened, the goal (star). Returns the file written."""
    import matplotlib  # heavy, only for the figure (see render_report)

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt
    from matplotlib.animation import PillowWriter

    gif = options.out if options.out is not None else data.run_dir / "trajectories.gif"
    times, fps = options.frame_times(data.t_end_s)
    hold = round(options.hold_s * fps)
    obstacles = data.obstacles()
    name = data.scenario.name if data.scenario is not None else data.run_dir.name
    fig, ax = plt.subplots(figsize=_figure_size(data, options.width_in))
    palette: dict[tuple[int, ...], str] = {}
    gif.parent.mkdir(parents=True, exist_ok=True)
    log.info("animating %s: %d frames at %.3g fps (%gx, %.1f s simulated)", gif, len(times), fps,
             options.speedup, data.t_end_s)
    writer = PillowWriter(fps=fps)
    step = max(1, len(times) // 10)
    try:
        with writer.saving(fig, str(gif), options.dpi):
            for k, t in enumerate(times):
                ax.cla()
                _setup_axes(ax, data)
                _draw_obstacles(ax, obstacles, float(t))
                _draw_paths(ax, data, float(t))
                _draw_events(ax, data, float(t), labels=False)  # text would cover vehicles
                groups = _draw_snapshot(ax, data, float(t), palette, marker_ms=6.0)
                ax.set_title(f"{name}: t = {t:.1f} s ({options.speedup:g}x), "
                             f"{len(groups)} group{'s' if len(groups) != 1 else ''}: "
                             f"{' | '.join(groups)}", fontsize=9)
                if k == 0:
                    fig.tight_layout()
                for _ in range(1 + (hold if k == len(times) - 1 else 0)):
                    writer.grab_frame()
                if k % step == 0:
                    log.info("animation: frame %d/%d (t = %.1f s)", k + 1, len(times), t)
    finally:
        plt.close(fig)
    log.info("wrote %s (%.2f MB)", gif, gif.stat().st_size / 1e6)
    return gif


@dataclass(frozen=True)
class ReportResult:
    png: Path
    sources: tuple[str, ...]
    snapshot_times_s: tuple[float, ...]
    events: tuple[dict, ...]
    lines: tuple[str, ...]
    gif: Path | None = None


def summary_lines(data: RunData) -> list[str]:
    s = data.summary or {}
    sc = data.scenario
    lines = [f"run {data.run_dir}"]
    lines.append(f"  read: {', '.join(data.sources) or 'nothing'}")
    name = s.get("scenario") or (sc.name if sc else "?")
    n = s.get("n_agents") or (sc.vehicles.count if sc else len(data.paths) or len(data.plans))
    lines.append(f"  scenario {name}, {n} vehicles, {data.t_end_s:.1f} s simulated")
    if s:
        lines.append(f"  success {s.get('success')}, arrived {len(s.get('arrived', []))}/{n}, "
                     f"collisions {len(s.get('collisions', []))}, time to destination "
                     f"{s.get('time_to_destination_s')}")
        for key, label in (("min_separation_m", "min separation [m]"),
                           ("min_obstacle_clearance_m", "min obstacle clearance [m]"),
                           ("fitness_deg", "fitness [deg]"), ("control_effort", "control effort"),
                           ("realtime_factor", "real-time factor")):
            v = s.get(key)
            if isinstance(v, (int, float)):
                lines.append(f"  {label}: {v:.3f}")
    elif len(data.paths) >= 2:
        lines.append(f"  min separation [m]: {_min_separation(data):.3f}")
    splits = [e for e in data.events if e.get("kind") == "split"]
    merges = [e for e in data.events if e.get("kind") == "merge"]
    lines.append(f"  splits {len(splits)}, merges {len(merges)}")
    for e in data.events:
        groups = " | ".join(",".join(map(str, g)) for g in e.get("groups", []))
        if e.get("kind") == "command":
            groups = f"{e.get('command', '')}, acknowledged by {e.get('acknowledged', [])}"
            if e.get("missing"):
                groups += f", missing {e['missing']}"
        lines.append(f"    t={float(e['t']):.1f} s {e['kind']}: {groups}")
    if data.malformed:
        lines.append(f"  undecodable samples skipped: {data.malformed}")
    return lines


def _min_separation(data: RunData) -> float:
    ids = sorted(data.paths)
    t_all = np.unique(np.concatenate([data.paths[i][0] for i in ids]))
    if len(t_all) > 2000:
        t_all = np.linspace(t_all[0], t_all[-1], 2000)
    pos = np.stack([[position_at(data, i, t) for i in ids] for t in t_all])  # (T, n, 2)
    best = math.inf
    for a in range(len(ids)):
        for b in range(a + 1, len(ids)):
            best = min(best, float(np.min(np.hypot(*(pos[:, a] - pos[:, b]).T))))
    return best


def render_report(
    run_dir: str | os.PathLike[str],
    out: str | os.PathLike[str] | None = None,
    *,
    scenario: Scenario | None = None,
    snapshots: int = 3,
    animation: AnimationOptions | None = None,
) -> ReportResult:
    """Write ``trajectories.png`` (or ``out``) for the run in ``run_dir``, and with ``animation``
    ``trajectories.gif`` too; return what it did."""
    # matplotlib is heavy and only needed for the figure: imported here, not at module top
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    data = load_run(run_dir, scenario)
    png = Path(out) if out is not None else data.run_dir / "trajectories.png"
    times = snapshot_times(data, snapshots) if data.plans else []
    obstacles = data.obstacles()
    t_end = data.t_end_s
    n_panels = 1 + len(times)
    width, height = _figure_size(data, 9.0)
    fig, axes = plt.subplots(n_panels, 1, figsize=(width, n_panels * height), squeeze=False)
    palette: dict[tuple[int, ...], str] = {}

    ax = axes[0][0]
    _setup_axes(ax, data)
    _draw_obstacles(ax, obstacles, None, track_t=(0.0, t_end) if t_end > 0 else None)
    _draw_paths(ax, data, None)
    _draw_events(ax, data, None)
    title = "travelled paths"
    if data.scenario is not None:
        title = f"{data.scenario.name}: {title} ({t_end:.1f} s)"
    ax.set_title(title, fontsize=9)
    handles = [Line2D([], [], color="0.55", lw=1, label="travelled"),
               Patch(fc="0.75", ec="black", label="obstacle"),
               Patch(fc="#f4c7c3", ec="black", hatch="xx", label="blocks radio"),
               Line2D([], [], ls="--", color="0.35", label="moving obstacle track"),
               Line2D([], [], marker="v", color="tab:red", mec="black", ls="none", label="split"),
               Line2D([], [], marker="D", color="tab:blue", mec="black", ls="none", label="merge"),
               Line2D([], [], marker="*", color="gold", mec="black", ls="none", ms=10, label="goal")]
    ax.legend(handles=handles, fontsize=6, loc="upper left", ncol=4, framealpha=0.85)

    for k, t in enumerate(times, start=1):
        ax = axes[k][0]
        _setup_axes(ax, data)
        _draw_obstacles(ax, obstacles, t)
        _draw_paths(ax, data, t)
        _draw_events(ax, data, t)
        groups = _draw_snapshot(ax, data, t, palette)
        ax.set_title(f"t = {t:.1f} s: plans by group ({len(groups)}: {' | '.join(groups)})",
                     fontsize=9)
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=110)
    plt.close(fig)
    lines = summary_lines(data)
    lines.append(f"  wrote {png} ({n_panels} panels; snapshots at "
                 f"{', '.join(f'{t:.1f}' for t in times) or 'none'} s)")
    gif = render_animation(data, animation) if animation is not None else None
    if gif is not None:
        lines.append(f"  wrote {gif} ({animation.speedup:g}x, {gif.stat().st_size / 1e6:.2f} MB)")
    return ReportResult(png, tuple(data.sources), tuple(times), tuple(data.events), tuple(lines),
                        gif)
