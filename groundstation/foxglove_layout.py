"""The Foxglove layout of the swarm's topics (``docs/foxglove-layout.json``).

Built with the sdk's own layout types (``foxglove.layouts``), so the file is in Foxglove's
layout format: the 3-D scene (``/scene``, seen from above, centred on ``centre_m``) beside plots
of speed, update time and the primal and dual residuals of every vehicle, and the events
(``/events``). Regenerate the file with ``python -m groundstation.foxglove_layout OUT.json``;
a unit test checks that the file in ``docs/`` is what this module makes.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence

import foxglove.layouts as fl

from groundstation.foxglove import EVENTS_TOPIC, FRAME_ID, PALETTE, SCENE_TOPIC, telemetry_topic

LAYOUT_VEHICLES = 12  # plot series for vehicles 0..11 (the paper's swarm); absent ones stay empty
PLOTS: tuple[tuple[str, str], ...] = (
    ("speed_mps", "speed [m/s]"),
    ("update_ms", "control update [ms]"),
    ("primal_residual", "primal residual"),
    ("dual_residual", "dual residual"),
)


def _hex(rgb: tuple[float, float, float]) -> str:
    return "#" + "".join(f"{round(255 * c):02x}" for c in rgb)


def plot_panel(field: str, title: str, vehicles: int = LAYOUT_VEHICLES) -> fl.PlotPanel:
    """One plot of ``field`` of every vehicle's telemetry over time."""
    series = [fl.PlotSeries(value=f"{telemetry_topic(i)}.{field}", label=f"vehicle {i}",
                            color=_hex(PALETTE[i % len(PALETTE)]), enabled=True)
              for i in range(vehicles)]
    return fl.PlotPanel(title=title, config=fl.PlotConfig(
        paths=series, show_legend=True, legend_display="floating", x_axis_val="timestamp",
        y_axis_label=title, is_synced=True))


def scene_panel(centre_m: Sequence[float] = (16.0, 0.0), distance_m: float = 45.0) -> fl.ThreeDeePanel:
    return fl.ThreeDeePanel(title="swarm", config=fl.ThreeDeeConfig(
        follow_tf=FRAME_ID,
        fixed_frame=FRAME_ID,
        camera_state=fl.ThreeDeeCameraState(distance=distance_m, perspective=False, phi=0.0,
                                            theta_offset=0.0,
                                            target=(float(centre_m[0]), float(centre_m[1]), 0.0)),
        topics={SCENE_TOPIC: fl.BaseRendererSceneUpdateTopicSettings(visible=True)},
    ))


def swarm_layout(vehicles: int = LAYOUT_VEHICLES) -> fl.Layout:
    plots = [fl.SplitItem(content=plot_panel(f, t, vehicles)) for f, t in PLOTS]
    events = fl.SplitItem(proportion=0.6, content=fl.LogPanel(
        title="events", config=fl.LogConfig(topic_to_render=EVENTS_TOPIC, show_time=True)))
    return fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=3, content=fl.SplitContainer(direction="column", items=[
            fl.SplitItem(proportion=3, content=scene_panel()), events])),
        fl.SplitItem(proportion=2, content=fl.SplitContainer(direction="column", items=plots)),
    ]))


def layout_json(vehicles: int = LAYOUT_VEHICLES) -> str:
    """The layout as the JSON text of ``docs/foxglove-layout.json`` (indented, newline at end)."""
    return json.dumps(json.loads(swarm_layout(vehicles).to_json()), indent=2) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if len(args) != 1:
        print("usage: python -m groundstation.foxglove_layout OUT.json", file=sys.stderr)
        return 2
    with open(args[0], "w", encoding="utf-8") as f:
        f.write(layout_json())
    return 0


if __name__ == "__main__":
    sys.exit(main())
