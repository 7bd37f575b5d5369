"""The conversion of the swarm's messages to Foxglove's (groundstation.foxglove), decoded the way
Foxglove decodes them (protobuf with the schema the message travels with)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from groundstation.foxglove import (
    EVENTS_TOPIC,
    LATE_STEPS,
    SCENE_TOPIC,
    TELEMETRY_SCHEMA,
    SceneTracker,
    StepView,
    group_rgb,
    obstacle_entity,
    radio_links,
    scene_update,
    stamp,
    telemetry_record,
    telemetry_topic,
)
from groundstation.foxglove_layout import PLOTS, layout_json
from onboard import wire
from onboard.auth import SwarmKey
from onboard.scenario import load_scenario
from onboard.world import Obstacle
from tests.foxglove_decode import decode_message

pytestmark = pytest.mark.unit

DOCS = Path(__file__).resolve().parents[2] / "docs"
TOWER = Obstacle(obstacle_id=0, center_m=[14.0, 0.0], size_m=[3.0, 3.0], blocks_radio=True,
                 name="tower")


def tel(i: int, step: int, pos=(0.0, 0.0), *, group: int = 0, members=(), epoch: int = 0,
        vel=(0.0, 0.0), residual: float = 0.1) -> wire.Telemetry:
    pos = np.asarray(pos, float)
    return wire.Telemetry(
        sender=i, t_s=0.2 * step, step=step, mode="flying", pos_m=pos,
        vel_mps=np.asarray(vel, float), plan_m=pos + np.outer(np.arange(1, 6), [0.5, 0.0]),
        neighbours=(), group_id=group, epoch=epoch, prediction_ms=10.0, coordination_ms=2.0,
        waiting_ms=1.0, update_ms=14.0, primal_residual=residual, dual_residual=0.02,
        fitness_deg=3.0, solver_status="ok", slack=0.0, arrived=False,
        members=tuple(members))


def entities(update) -> dict[str, dict]:
    return {e["id"]: e for e in decode_message(update)["entities"]}


def test_radio_links_range_and_line_of_sight():
    pos = {0: np.array([10.0, 0.0]), 1: np.array([18.0, 0.0]), 2: np.array([10.0, 5.0]),
           3: np.array([50.0, 0.0])}
    links = radio_links(pos, [TOWER], 0.0, 20.0)
    assert (0, 1, True) in links  # through the tower
    assert (0, 2, False) in links and (1, 2, False) in links
    assert all(3 not in (i, j) for i, j, _ in links)  # out of range of everyone
    # a tower that does not block radio blocks no link
    quiet = Obstacle(obstacle_id=0, center_m=[14.0, 0.0], size_m=[3.0, 3.0])
    assert (0, 1, False) in radio_links(pos, [quiet], 0.0, 20.0)


def test_a_moving_obstacle_is_a_box_where_it_is_at_the_time():
    o = Obstacle(obstacle_id=3, center_m=[1.0, 2.0], size_m=[3.0, 4.0], rotation_rad=np.pi / 2,
                 velocity_mps=[1.0, -0.5], name="crossing")
    e = decode_message(obstacle_entity(o, 2.0, stamp(0, 2.0)))
    cube = e["cubes"][0]
    assert cube["pose"]["position"]["x"] == pytest.approx(3.0)
    assert cube["pose"]["position"]["y"] == pytest.approx(1.0)
    assert cube["pose"]["orientation"]["z"] == pytest.approx(np.sin(np.pi / 4))
    assert (cube["size"]["x"], cube["size"]["y"]) == (3.0, 4.0)
    assert e["timestamp"] == "1970-01-01T00:00:02Z"
    blocker = decode_message(obstacle_entity(TOWER, 0.0, stamp(0, 0.0)))
    assert blocker["cubes"][0]["color"]["r"] > 0.8 > blocker["cubes"][0]["color"]["g"] + 0.5
    assert blocker["cubes"][0]["size"]["z"] > cube["size"]["z"]
    assert {"key": "blocks_radio", "value": "True"} in blocker["metadata"]


def test_scene_of_a_step_has_every_part():
    sc = load_scenario("tower")
    step = {0: tel(0, 5, (10.0, 0.0), group=0), 1: tel(1, 5, (18.0, 0.0), group=4),
            2: tel(2, 4, (10.0, 5.0), group=0)}
    view = StepView(step=5, t_s=1.0, telemetry=step, fresh=frozenset({0, 1}),
                    lost=frozenset(), obstacles=(TOWER,), assignments={})
    msg = decode_message(scene_update(view, sc, 10**18))
    assert [d["type"] for d in msg["deletions"]] == ["ALL"]
    ents = {e["id"]: e for e in msg["entities"]}
    assert {"obstacle/0", "vehicle/0", "vehicle/1", "vehicle/2", "radio_links",
            "targets"} <= set(ents)
    v0, v1, v2 = (ents[f"vehicle/{i}"] for i in range(3))
    assert v0["spheres"][0]["pose"]["position"]["x"] == 10.0
    assert v0["spheres"][0]["size"]["x"] == pytest.approx(2 * sc.vehicles.radius_m)
    c0, c1 = v0["spheres"][0]["color"], v1["spheres"][0]["color"]
    assert (c0["r"], c0["g"], c0["b"]) == pytest.approx(group_rgb(0))
    assert (c1["r"], c1["g"], c1["b"]) == pytest.approx(group_rgb(4))
    assert v2["spheres"][0]["color"]["a"] < 1.0  # its telemetry is of an older step
    plan = v0["lines"][0]["points"]
    assert len(plan) == 6 and plan[-1]["x"] == pytest.approx(12.5)
    # links: 0-2 and 1-2 open, 0-1 through the tower blocked
    lines = ents["radio_links"]["lines"]
    assert len(lines) == 2 and len(lines[0]["points"]) == 4 and len(lines[1]["points"]) == 2
    assert {"key": "blocked", "value": "1"} in ents["radio_links"]["metadata"]
    # without assignments: the goal and the scenario's slots
    assert len(ents["targets"]["cylinders"]) == 1 + sc.vehicles.count
    assert ents["targets"]["texts"][0]["text"] == "goal"
    assert msg["entities"][0]["timestamp"] == "2001-09-09T01:46:41Z"  # 1e18 ns + 1 s


def test_telemetry_record_is_plain_json_of_the_schema():
    rec = telemetry_record(tel(2, 7, (1.0, 2.0), vel=(3.0, 4.0), residual=float("nan")))
    assert rec["speed_mps"] == pytest.approx(5.0)
    assert rec["primal_residual"] is None  # not finite: null, not NaN
    json.dumps(rec, allow_nan=False)
    assert set(rec) <= set(TELEMETRY_SCHEMA["properties"])
    assert set(TELEMETRY_SCHEMA["required"]) <= set(rec)
    assert (rec["vehicle"], rec["step"], rec["update_ms"]) == (2, 7, 14.0)


def _topics(outs) -> list[str]:
    return [o.topic for o in outs]


def test_tracker_makes_one_scene_per_step_once_every_vehicle_reported():
    sc = load_scenario("tower", count=3)
    tr = SceneTracker(sc, time_base_ns=0)
    assert _topics(tr.on_message(tel(0, 0))) == [telemetry_topic(0)]
    assert _topics(tr.on_message(tel(1, 0))) == [telemetry_topic(1)]
    outs = tr.on_message(tel(2, 0))
    assert _topics(outs) == [telemetry_topic(2), SCENE_TOPIC]
    assert len(entities(outs[-1].message)) == 3 + 1 + 2  # vehicles, tower, links, targets
    # vehicle 2 falls silent: step 1 is shown LATE_STEPS steps later without it
    for k in range(1, 1 + LATE_STEPS):
        for i in (0, 1):
            assert SCENE_TOPIC not in _topics(tr.on_message(tel(i, k)))
    outs = tr.on_message(tel(0, 1 + LATE_STEPS))
    assert _topics(outs).count(SCENE_TOPIC) == 1 and tr.scenes == 2
    ents = entities(outs[-1].message)
    assert ents["vehicle/2"]["spheres"][0]["color"]["a"] < 1.0  # shown where it was last heard
    # a late message of a step already shown is plotted but changes no scene
    assert _topics(tr.on_message(tel(2, 1))) == [telemetry_topic(2)]
    assert _topics(tr.flush()).count(SCENE_TOPIC) == LATE_STEPS
    assert tr.scenes == 2 + LATE_STEPS


def _events(outs) -> list[str]:
    return [decode_message(o.message)["message"] for o in outs if o.topic == EVENTS_TOPIC]


def test_tracker_events_split_merge_assignment_and_liveliness():
    sc = load_scenario("tower", count=3)
    tr = SceneTracker(sc, time_base_ns=0)
    everyone = (0, 1, 2)

    def step(k, views):
        out = []
        for i in range(3):
            out += tr.on_message(tel(i, k, members=views[i]))
        return _events(out)

    assert step(0, [everyone] * 3) == []
    assert step(1, [everyone] * 3) == []
    assert step(2, [(0, 1), (0, 1), (2,)]) == ["split at step 2: 0,1 | 2"]
    a = wire.Assignment(sender=wire.GROUND_ID, t_s=0.5, receiver=2, epoch=1, group_id=2,
                        members=(2,), destination_m=np.array([30.0, -2.0]),
                        group_center_m=np.array([30.0, -2.0]), offsets_m={})
    assert tr.on_message(a) == []
    assert step(3, [(0, 1), (0, 1), (2,)]) == ["epoch 1 assigned: group 2 (2) to (30.0, -2.0)"]
    assert step(4, [(0, 1, 2), (0, 1), (2,)]) == []  # the views disagree: no change yet
    assert step(5, [everyone] * 3) == ["merge at step 5: 0,1,2"]
    assert tr.on_alive("1", True) == [] and tr.on_alive("65535", True) == []
    assert _events(tr.on_alive("1", False)) == ["vehicle 1 lost"]
    assert _events(tr.on_alive("65535", False)) == ["ground station lost"]
    assert _events(tr.on_alive("1", True)) == ["vehicle 1 back"]
    assert tr.on_alive("recorder", False) == []
    assert [o for o in tr.flush() if o.topic == SCENE_TOPIC] == []  # every step shown already


def test_tracker_feed_sample_checks_keys_and_signatures():
    sc = load_scenario("tower", count=1)
    key, other = SwarmKey(b"k" * 32), SwarmKey(b"o" * 32)
    tr = SceneTracker(sc, time_base_ns=0, key=key)
    m = tel(0, 0)
    good = wire.encode(m, seq=1, key=key)
    assert _topics(tr.feed_sample(wire.key_telemetry("tower", 0), good)) == [
        telemetry_topic(0), SCENE_TOPIC]
    assert tr.feed_sample(wire.key_telemetry("tower", 0), wire.encode(tel(0, 1), seq=2,
                                                                      key=other)) == []
    assert tr.feed_sample(wire.key_telemetry("tower", 3), wire.encode(tel(0, 1), seq=3,
                                                                      key=key)) == []
    assert tr.feed_sample(wire.key_telemetry("tower", 0), b"\x00garbage") == []
    assert tr.dropped == 3
    assert tr.feed_sample(wire.key_admm_x("tower", 0), b"not even decoded") == []
    assert tr.dropped == 3


def test_live_time_base_is_taken_at_the_first_message():
    tr = SceneTracker(load_scenario("tower", count=1), clock_ns=lambda: 5_000_000_000)
    tr.on_message(tel(0, 10))  # t = 2 s
    assert tr.time_base_ns == 3_000_000_000


def test_layout_file_is_the_generated_layout_of_the_telemetry_fields():
    assert (DOCS / "foxglove-layout.json").read_text(encoding="utf-8") == layout_json()
    layout = json.loads(layout_json())
    text = json.dumps(layout)
    assert '"panelType": "ThreeDee"' in text and SCENE_TOPIC in text and EVENTS_TOPIC in text
    for field, _ in PLOTS:
        assert field in TELEMETRY_SCHEMA["properties"]
        assert f"{telemetry_topic(0)}.{field}" in text
