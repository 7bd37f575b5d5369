"""The monitor's model and text renderings (no terminal, no network)."""

from __future__ import annotations

import re
import time

import numpy as np
import pytest
from rich.console import Console

from groundstation.monitor import (
    MonitorModel,
    _drops,
    ascii_map,
    hclass_text,
    render,
    snapshot_lines,
    wait_for_data,
)
from onboard import wire
from onboard.scenario import load_scenario

pytestmark = pytest.mark.unit


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def feed(model: MonitorModel, sc, groups, t_s: float, step: int, shift=(30.0, 0.0)) -> None:
    pos = sc.start_positions() + np.asarray(shift)
    group_of = {i: tuple(sorted(g)) for g in groups for i in g}
    for i in sorted(group_of):
        m = group_of[i]
        model.on_state(wire.AgentState(sender=i, t_s=t_s, pos_m=pos[i], vel_mps=np.array([1.0, 0.0]),
                                       mode="flying", step=step))
        model.on_group_report(wire.GroupReport(
            sender=i, t_s=t_s, step=step, hclass=((3, 1 if pos[i][1] > 0 else -1),), visible=m,
            members=m, group_id=min(m), epoch=1))
        model.on_telemetry(wire.Telemetry(
            sender=i, t_s=t_s, step=step, mode="flying", pos_m=pos[i], vel_mps=np.array([1.0, 0.0]),
            plan_m=np.tile(pos[i], (3, 1)), neighbours=tuple(j for j in m if j != i)[:4],
            group_id=min(m), epoch=1, prediction_ms=12.5, coordination_ms=0.2, waiting_ms=1.0,
            update_ms=15.0, primal_residual=0.0, dual_residual=0.0, fitness_deg=0.0,
            solver_status="converged", slack=0.0, arrived=False,
            counters={"received": 40, "consumed": 37}, members=m))


@pytest.fixture
def paper():
    return load_scenario("paper")


def test_snapshot_has_a_parsable_line_per_vehicle(paper) -> None:
    clock = Clock()
    model = MonitorModel(paper, clock=clock)
    left = [i for i, p in enumerate(paper.start_positions()) if p[1] > 1e-9]
    right = [i for i in range(12) if i not in left]
    feed(model, paper, [left, right], 3.0, 15)
    clock.t += 0.5
    lines = snapshot_lines(model)
    rows = [line for line in lines if not line.startswith("#")]
    assert len(rows) == 12
    for line in rows:
        m = re.match(r"^(\d+) group=(\d+) members=([\d,]+) mode=flying pos=\((-?[\d.]+),(-?[\d.]+)\) "
                     r"speed=1\.00 nb=([\d,]+) solve_ms=12\.5 drops=3 seen=0\.5s epoch=1 alive=yes$", line)
        assert m, line
        i = int(m.group(1))
        expect = left if i in left else right
        assert int(m.group(2)) == min(expect)
        assert m.group(3) == ",".join(map(str, expect))
        assert np.allclose([float(m.group(4)), float(m.group(5))],
                           paper.start_positions()[i] + [30.0, 0.0], atol=0.006)
    assert "# group 0: " in "\n".join(lines)
    assert any("class tower:-1" in line for line in lines)
    assert any("class tower:+1" in line for line in lines)


def test_events_for_split_merge_loss_and_assignment(paper) -> None:
    model = MonitorModel(paper, clock=Clock())
    for i in range(12):
        model.on_alive(i, True)
    model.on_alive("gs", True)  # not a vehicle: ignored
    whole = [list(range(12))]
    feed(model, paper, whole, 1.0, 5)
    left = [i for i, p in enumerate(paper.start_positions()) if p[1] > 1e-9]
    right = [i for i in range(12) if i not in left]
    feed(model, paper, [left, right], 2.0, 10)
    model.on_alive(4, False)
    model.on_assignment(wire.Assignment(sender=wire.GROUND_ID, t_s=2.1, receiver=0, epoch=2,
                                        group_id=0, members=tuple(range(12)),
                                        destination_m=np.zeros(2), group_center_m=np.zeros(2),
                                        offsets_m={}))
    feed(model, paper, whole, 3.0, 15)
    model.on_alive(4, True)
    texts = [text for _t, text in model.recent_events(10)]
    assert texts[0].startswith("split: ")
    assert texts[1:] == ["vehicle 4 lost", "epoch 2 assigned", texts[3], "vehicle 4 back"]
    assert texts[3].startswith("merge: 0,1,2,3,4,5,6,7,8,9,10,11")
    assert model.epoch() == 2


def test_partial_first_reports_are_not_a_split(paper) -> None:
    model = MonitorModel(paper, clock=Clock())
    feed(model, paper, [list(range(12))], 1.0, 5)  # one by one: views cover others first
    assert model.recent_events() == []


def test_dashboard_fits_80_by_24_with_twelve_vehicles(paper) -> None:
    model = MonitorModel(paper, clock=Clock())
    groups = [[i for i in range(12) if i % 4 == g] for g in range(4)]
    for k in range(6):
        feed(model, paper, groups if k % 2 else [list(range(12))], float(k), 5 * k)
    console = Console(width=80, height=24, force_terminal=True, color_system=None)
    with console.capture() as cap:
        console.print(render(model))
    lines = cap.get().rstrip("\n").splitlines()
    assert len(lines) <= 24
    assert all(len(line) <= 80 for line in lines)
    assert sum(1 for line in lines if re.match(r"^\s*\d+\s+\d+\s+flying\s", line)) == 12


def test_ascii_map_marks_obstacles_goal_and_vehicles(paper) -> None:
    model = MonitorModel(paper, clock=Clock())
    feed(model, paper, [list(range(12))], 1.0, 5, shift=(0.0, 0.0))
    grid = ascii_map(model, width=40, height=11)
    assert len(grid) == 11 and all(len(r) == 40 for r in grid)
    text = "\n".join(grid)
    assert "X" in text and "#" in text and "G" in text
    # the goal (60, 0) sits in the middle row, 7/8 of the way across
    assert grid[5][round((60 + 10) / 80 * 39)] == "G"
    assert any(ch.isdigit() for ch in text)


def test_small_helpers() -> None:
    assert hclass_text(()) == "0"
    assert hclass_text(((2, 0),)) == "0"
    sc = load_scenario("paper")
    assert hclass_text(((3, 1), (2, -2)), sc.obstacles_at_start()) == "tower:+1 crossing:-2"
    assert _drops({"dropped_link.range": 2, "malformed.schema": 1, "sent": 9}) == 3
    assert _drops({"received": 10, "consumed": 7}) == 3
    assert _drops({}) == 0


def test_the_snapshot_waits_for_every_vehicle_alive(paper) -> None:
    """``monitor --once`` found the swarm from the first liveliness tokens (two, on a loaded
    machine); a vehicle whose token came later is waited for too, within the bound."""
    model = MonitorModel(paper, scenario_known=True, clock=Clock())
    feed(model, paper, [(0, 1)], t_s=1.0, step=5)
    for i in (0, 1, 2):
        model.on_alive(i, True)
    t0 = time.monotonic()
    assert wait_for_data(model, expected=2, timeout_s=0.2)  # to the bound: 2 has no data
    assert time.monotonic() - t0 >= 0.2
    assert [r.vehicle_id for r in model.rows() if r.pos_m is not None] == [0, 1]
    feed(model, paper, [(0, 1, 2)], t_s=1.2, step=6)
    t0 = time.monotonic()
    assert wait_for_data(model, expected=2, timeout_s=60.0)
    assert time.monotonic() - t0 < 30.0  # at once, not at the bound
    assert [r.vehicle_id for r in model.rows() if r.pos_m is not None] == [0, 1, 2]


def test_the_snapshot_waits_for_its_own_view_of_who_is_alive(paper) -> None:
    """Discovery found three vehicles of six (the first tokens on a loaded machine) and those
    three have data: the snapshot still waits until the model has heard the liveliness tokens
    itself, and then for the vehicles those name."""
    model = MonitorModel(paper, scenario_known=True, clock=Clock())
    feed(model, paper, [(3, 4, 5)], t_s=1.0, step=5)
    t0 = time.monotonic()
    assert wait_for_data(model, expected=3, vehicles=(3, 4, 5), timeout_s=0.2)  # to the bound
    assert time.monotonic() - t0 >= 0.2
    for i in range(6):
        model.on_alive(i, True)
    t0 = time.monotonic()
    assert wait_for_data(model, expected=3, vehicles=(3, 4, 5), timeout_s=0.2)  # 0-2: no data
    assert time.monotonic() - t0 >= 0.2
    feed(model, paper, [(0, 1, 2, 3, 4, 5)], t_s=1.2, step=6)
    t0 = time.monotonic()
    assert wait_for_data(model, expected=3, vehicles=(3, 4, 5), timeout_s=60.0)
    assert time.monotonic() - t0 < 30.0  # at once, not at the bound


def test_the_snapshot_waits_for_a_vehicle_heard_before_its_token(paper) -> None:
    """Discovery and the model's liveliness name vehicles 1 and 2 only, but vehicle 0's report
    has come (its state not yet): the snapshot waits for its position too, within the bound, and
    once everything is in, only for the settling time."""
    model = MonitorModel(paper, scenario_known=True, clock=Clock())
    feed(model, paper, [(1, 2)], t_s=1.0, step=5)
    for i in (1, 2):
        model.on_alive(i, True)
    model.on_group_report(wire.GroupReport(sender=0, t_s=1.0, step=5, hclass=(), visible=(0,),
                                           members=(0,), group_id=0, epoch=1))
    t0 = time.monotonic()
    assert wait_for_data(model, expected=2, vehicles=(1, 2), timeout_s=0.3, settle_s=0.05)
    assert time.monotonic() - t0 >= 0.3  # to the bound: 0 has no position
    feed(model, paper, [(0, 1, 2)], t_s=1.2, step=6)
    t0 = time.monotonic()
    assert wait_for_data(model, expected=2, vehicles=(1, 2), timeout_s=60.0, settle_s=0.2)
    assert 0.2 <= time.monotonic() - t0 < 30.0  # settled, not at the bound
    assert [r.vehicle_id for r in model.rows() if r.pos_m is not None] == [0, 1, 2]
