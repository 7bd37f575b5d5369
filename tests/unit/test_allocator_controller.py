"""The controller's decision logic (ControllerCore) driven by synthetic reports, no I/O."""

from __future__ import annotations

import numpy as np
import pytest

from groundstation.allocator import allocate
from groundstation.controller import ControllerCore
from onboard import wire
from onboard.scenario import load_scenario

pytestmark = pytest.mark.unit


def state(i: int, step: int, pos) -> wire.AgentState:
    return wire.AgentState(sender=i, t_s=step * 0.2, pos_m=np.asarray(pos, float),
                           vel_mps=np.zeros(2), mode="flying", step=step)


def report(i: int, step: int, members, epoch: int = 0) -> wire.GroupReport:
    members = tuple(sorted(members))
    return wire.GroupReport(sender=i, t_s=step * 0.2, step=step, hclass=(), visible=members,
                            members=members, group_id=min(members), epoch=epoch)


def feed_step(core: ControllerCore, step: int, partition, positions, epoch=0, skip=()):
    group_of = {i: g for g in partition for i in g}
    for i in sorted(group_of):
        if i in skip:
            continue
        core.on_state(state(i, step, positions[i]))
        core.on_group_report(report(i, step, group_of[i], epoch if isinstance(epoch, int) else epoch[i]))


@pytest.fixture
def tower():
    return load_scenario("tower")


def _positions(sc, shift_x: float):
    return {i: p for i, p in enumerate(sc.start_positions() + np.array([shift_x, 0.0]))}


def test_no_assignment_while_the_swarm_stays_whole(tower) -> None:
    core = ControllerCore(tower, views_from="group")
    pos = _positions(tower, 0.0)
    for k in range(5):
        feed_step(core, k, [range(6)], pos)
        assert core.process() == []
    assert core.epoch == 0 and core.stats.steps_complete == 5


def test_split_bumps_epoch_once_and_answers_every_vehicle(tower) -> None:
    core = ControllerCore(tower, views_from="group")
    pos = _positions(tower, 8.0)
    left = [i for i, p in pos.items() if p[1] > 0]
    right = [i for i, p in pos.items() if p[1] <= 0]
    feed_step(core, 0, [range(6)], pos)
    assert core.process() == []
    feed_step(core, 1, [left, right], pos)
    out = core.process()
    assert core.epoch == 1
    assert sorted(a.receiver for a in out) == list(range(6))
    assert all(a.epoch == 1 and a.sender == wire.GROUND_ID for a in out)
    for a in out:
        assert a.members == tuple(sorted(left if a.receiver in left else right))
        assert a.group_id == min(a.members)
        assert set(a.offsets_m) == set(a.members) - {a.receiver}
    # the same partition again does not bump
    feed_step(core, 2, [left, right], pos, epoch=1)
    assert core.process() == []
    assert [e.kind for e in core.events] == ["split"]


def test_incomplete_step_waits_for_every_live_vehicle(tower) -> None:
    core = ControllerCore(tower, views_from="group")
    pos = _positions(tower, 8.0)
    feed_step(core, 0, [range(6)], pos)
    core.process()
    feed_step(core, 1, [[0, 1, 2], [3, 4, 5]], pos, skip=(4,))
    assert core.process() == []  # 4 has not reported step 1 yet
    core.on_state(state(4, 1, pos[4]))
    core.on_group_report(report(4, 1, [3, 4, 5]))
    assert len(core.process()) == 6


def test_allocation_uses_the_positions_of_that_step(tower) -> None:
    """Deterministic: later states do not change the answer to a step."""
    outs = []
    for late_shift in (0.0, 3.0):
        core = ControllerCore(tower, views_from="group")
        pos = _positions(tower, 8.0)
        feed_step(core, 0, [range(6)], pos)
        core.process()
        feed_step(core, 1, [[0, 1, 2], [3, 4, 5]], pos)
        for i in range(6):  # states between control updates (same step number) come later
            core.on_state(state(i, 1, pos[i] + late_shift))
        outs.append(core.process())
    for a, b in zip(*outs, strict=True):
        assert np.array_equal(a.destination_m, b.destination_m)


def test_resend_until_acknowledged(tower) -> None:
    core = ControllerCore(tower, views_from="group", resend_s=0.5)
    pos = _positions(tower, 8.0)
    feed_step(core, 0, [range(6)], pos)
    core.process()
    feed_step(core, 1, [[0, 1, 2], [3, 4, 5]], pos)
    out = core.process()
    core.sent(out, now_s=10.0)
    assert core.due_resends(10.2) == []
    assert sorted(a.receiver for a in core.due_resends(10.5)) == list(range(6))
    # vehicles 0..3 apply it
    feed_step(core, 2, [[0, 1, 2], [3, 4, 5]], pos, epoch={0: 1, 1: 1, 2: 1, 3: 1, 4: 0, 5: 0})
    assert core.process() == []
    assert sorted(a.receiver for a in core.due_resends(11.0)) == [4, 5]
    assert core.due_resends(11.1) == []


def test_merge_restores_full_formation_at_goal(tower) -> None:
    core = ControllerCore(tower, views_from="group")
    pos = _positions(tower, 8.0)
    feed_step(core, 0, [[0, 1, 2], [3, 4, 5]], pos)
    split = core.process()
    assert core.epoch == 1 and len(split) == 6
    pos2 = _positions(tower, 22.0)
    feed_step(core, 5, [range(6)], pos2, epoch=1)
    merged = core.process()
    assert core.epoch == 2
    dest = np.array([a.destination_m for a in sorted(merged, key=lambda a: a.receiver)])
    assert np.allclose(dest, tower.goal_positions())
    assert [e.kind for e in core.events] == ["split", "merge"]


def test_lost_vehicle_leads_to_new_formation_once_views_drop_it(tower) -> None:
    core = ControllerCore(tower, views_from="group")
    pos = _positions(tower, 4.0)
    core.set_alive(range(6))
    feed_step(core, 0, [range(6)], pos)
    core.process()
    core.set_alive([0, 1, 2, 3, 4], t_s=0.2)
    assert [e.kind for e in core.events] == ["lost"]
    # the others still list 5 until their hysteresis drops it: nothing to do
    feed_step(core, 1, [range(6)], pos, skip=(5,))
    assert core.process() == []
    feed_step(core, 2, [range(5)], pos, skip=(5,))
    out = core.process()
    assert core.epoch == 1 and sorted(a.receiver for a in out) == [0, 1, 2, 3, 4]
    assert all(a.members == (0, 1, 2, 3, 4) for a in out)


def test_restart_adopts_a_consistent_picture(tower) -> None:
    core = ControllerCore(tower, views_from="group")
    pos = _positions(tower, 10.0)
    feed_step(core, 40, [[0, 1, 2], [3, 4, 5]], pos, epoch=3)
    assert core.process() == []
    assert core.epoch == 3 and core.partition == ((0, 1, 2), (3, 4, 5))
    # and goes on: the next change is epoch 4
    feed_step(core, 41, [range(6)], pos, epoch=3)
    out = core.process()
    assert core.epoch == 4 and len(out) == 6


def test_restart_in_transition_issues_next_epoch(tower) -> None:
    core = ControllerCore(tower, views_from="group")
    pos = _positions(tower, 10.0)
    feed_step(core, 40, [[0, 1, 2], [3, 4, 5]], pos, epoch={0: 3, 1: 3, 2: 3, 3: 2, 4: 2, 5: 2})
    out = core.process()
    assert core.epoch == 4 and len(out) == 6


def _telemetry(i: int, step: int, pos, members, mission, epoch: int) -> wire.Telemetry:
    return wire.Telemetry(
        sender=i, t_s=step * 0.2, step=step, mode="flying", pos_m=np.asarray(pos, float),
        vel_mps=np.zeros(2), plan_m=np.tile(np.asarray(pos, float), (3, 1)), neighbours=(),
        group_id=min(members), epoch=epoch, prediction_ms=1.0, coordination_ms=0.1,
        waiting_ms=0.5, update_ms=2.0, primal_residual=0.0, dual_residual=0.0, fitness_deg=0.0,
        solver_status="converged", slack=0.0, arrived=False, members=tuple(sorted(members)),
        mission_members=tuple(sorted(mission)))


def test_restart_during_a_merge_answers_it_from_the_assignments_flown(tower) -> None:
    """Restarted after the vehicles' views merged but before a controller answered: they still
    fly the split epoch's assignments (the members their telemetry says they fly with), so the
    rebuilt partition is the split, and the merged views are answered with the next epoch."""
    core = ControllerCore(tower, views_from="telemetry")
    pos = _positions(tower, 20.0)
    split = [(0, 1, 2, 3), (4, 5)]
    for i in range(6):
        core.on_state(state(i, 60, pos[i]))
        core.on_telemetry(_telemetry(i, 60, pos[i], range(6), next(g for g in split if i in g),
                                     epoch=1))
    out = core.process()
    assert core.epoch == 2 and len(out) == 6
    assert {a.members for a in out} == {tuple(range(6))}
    # had the views matched the assignments, the restarted controller would stay quiet
    quiet = ControllerCore(tower, views_from="telemetry")
    for i in range(6):
        g = next(g for g in split if i in g)
        quiet.on_state(state(i, 60, pos[i]))
        quiet.on_telemetry(_telemetry(i, 60, pos[i], g, g, epoch=1))
    assert quiet.process() == [] and quiet.epoch == 1
    assert quiet.partition == tuple(split)


def test_startup_waits_for_every_vehicle_even_before_liveliness_arrives(tower) -> None:
    """Tokens may arrive after the first reports: one vehicle's view is not a partition."""
    core = ControllerCore(tower, views_from="group")
    core.set_alive(set())  # liveliness known, nothing heard yet
    pos = _positions(tower, 8.0)
    feed_step(core, 0, [[0, 4, 5], [1, 2, 3]], pos, skip=(0, 2, 3, 4, 5))
    assert core.process() == [] and core.epoch == 0
    feed_step(core, 0, [[0, 4, 5], [1, 2, 3]], pos, skip=(1,))
    out = core.process()
    assert core.epoch == 1 and sorted(a.receiver for a in out) == list(range(6))


def test_a_vehicle_that_never_reports_stops_blocking_after_stale_s(tower) -> None:
    core = ControllerCore(tower, views_from="group", stale_s=3.0)
    pos = _positions(tower, 8.0)
    for k in range(3):
        core.set_time(float(k))
        feed_step(core, k, [[0, 1, 2, 3, 4]], pos, skip=(5,))
        assert core.process() == []
    core.set_time(4.0)
    feed_step(core, 4, [[0, 1, 2, 3, 4]], pos, skip=(5,))
    out = core.process()  # 5 never came up: the five get a formation of their own
    assert core.epoch == 1 and sorted(a.receiver for a in out) == [0, 1, 2, 3, 4]


def test_vehicles_that_skip_steps_are_not_dropped(tower) -> None:
    """Late vehicles skip steps (step numbers jump): that is not being lost."""
    core = ControllerCore(tower, views_from="group", sync_steps=5)
    pos = _positions(tower, 8.0)
    feed_step(core, 0, [range(6)], pos)
    core.process()
    # 5 runs ahead at step 30, the others report step 12: no step is complete
    feed_step(core, 30, [range(6)], pos, skip=(0, 1, 2, 3, 4))
    feed_step(core, 12, [[0, 1, 2], [3, 4, 5]], pos, skip=(5,))
    out = core.process()  # latest views of everyone, after sync_steps without a complete step
    assert core.epoch == 1
    assert sorted(a.receiver for a in out) == list(range(6))
    assert core.partition == ((0, 1, 2), (3, 4, 5))


def test_one_sided_view_is_answered_so_the_vehicle_stops_waiting(tower) -> None:
    """4 confirmed leaving 5 while 5 still lists 4: mutual components split them; 5 later
    confirms a merge with 4 that 4 does not share: 5 gets an answer (same groups, new epoch)."""
    core = ControllerCore(tower, views_from="group")
    pos = _positions(tower, 8.0)
    feed_step(core, 0, [[0, 1, 2, 3], [4, 5]], pos)
    core.process()
    assert core.partition == ((0, 1, 2, 3), (4, 5)) and core.epoch == 1
    for i, m in [(0, (0, 1, 2, 3)), (1, (0, 1, 2, 3)), (2, (0, 1, 2, 3)), (3, (0, 1, 2, 3)),
                 (4, (4,)), (5, (4, 5))]:
        core.on_state(state(i, 1, pos[i]))
        core.on_group_report(report(i, 1, m, epoch=1))
    out = core.process()
    assert core.epoch == 2 and core.partition == ((0, 1, 2, 3), (4,), (5,))
    assert {a.receiver: a.members for a in out}[5] == (5,)
    for i, m in [(0, (0, 1, 2, 3)), (1, (0, 1, 2, 3)), (2, (0, 1, 2, 3)), (3, (0, 1, 2, 3)),
                 (4, (4,)), (5, (4, 5))]:
        core.on_state(state(i, 2, pos[i]))
        core.on_group_report(report(i, 2, m, epoch=2))
    out = core.process()
    assert core.epoch == 3 and core.partition == ((0, 1, 2, 3), (4,), (5,))
    assert core.events[-1].kind == "confirm"
    # views that predate the current epoch do not trigger anything
    for i, m in [(0, (0, 1, 2, 3)), (1, (0, 1, 2, 3)), (2, (0, 1, 2, 3)), (3, (0, 1, 2, 3)),
                 (4, (4,)), (5, (4, 5))]:
        core.on_state(state(i, 3, pos[i]))
        core.on_group_report(report(i, 3, m, epoch=2))
    assert core.process() == [] and core.epoch == 3


def test_a_restarted_vehicle_gets_its_current_assignment_again(tower) -> None:
    core = ControllerCore(tower, views_from="group", resend_s=0.5)
    pos = _positions(tower, 8.0)
    feed_step(core, 0, [[0, 1, 2], [3, 4, 5]], pos)
    out = core.process()
    core.sent(out, now_s=1.0)
    feed_step(core, 1, [[0, 1, 2], [3, 4, 5]], pos, epoch=1)
    assert core.process() == [] and not core.pending
    # vehicle 4's process restarts: it flies epoch 0 again
    feed_step(core, 2, [[0, 1, 2], [3, 4, 5]], pos, epoch={0: 1, 1: 1, 2: 1, 3: 1, 4: 0, 5: 1})
    assert core.process() == []  # its old view is no reason for a new epoch
    again = core.due_resends(1.1)
    assert [(a.receiver, a.epoch) for a in again] == [(4, 1)]
    assert again[0] is next(a for a in out if a.receiver == 4)


def test_a_confirmation_keeps_every_vehicle_in_its_slot(tower) -> None:
    """The same partition issued again (a confirmation for a one-sided view) keeps each
    vehicle's slot, even where the vehicles now stand so that matching from their positions
    would make two of them trade places (and cross each other's paths); a new partition is
    matched from the positions again."""
    core = ControllerCore(tower, views_from="group")
    pos = _positions(tower, 8.0)
    views = [(0, (0, 1, 2, 3)), (1, (0, 1, 2, 3)), (2, (0, 1, 2, 3)), (3, (0, 1, 2, 3)),
             (4, (4,)), (5, (4, 5))]
    feed_step(core, 0, [[0, 1, 2, 3], [4, 5]], pos)
    core.process()
    for i, m in views:
        core.on_state(state(i, 1, pos[i]))
        core.on_group_report(report(i, 1, m, epoch=1))
    before = {a.receiver: a.destination_m for a in core.process()}
    assert core.epoch == 2 and core.partition == ((0, 1, 2, 3), (4,), (5,))
    # the vehicles at their slots, then 0 and 1 at each other's (the slots are where those
    # positions put them: the groups' centres follow from where their members are)
    settled = allocate(core.partition, before, core.goal_scenario)
    moved = dict(before)
    moved[0], moved[1] = before[1], before[0]
    fresh = allocate(core.partition, moved, core.goal_scenario)
    # matched from the positions, 0 and 1 would trade slots
    assert np.allclose(fresh[0].destination_m, settled[1].destination_m)
    assert not np.allclose(settled[0].destination_m, settled[1].destination_m)
    for i, m in views:
        core.on_state(state(i, 2, moved[i]))
        core.on_group_report(report(i, 2, m, epoch=2))
    after = {a.receiver: a for a in core.process()}
    assert core.epoch == 3 and core.events[-1].kind == "confirm"
    for i in range(6):
        assert np.allclose(after[i].destination_m, settled[i].destination_m), i
        for j, off in after[i].offsets_m.items():
            assert np.allclose(off, settled[i].destination_m - settled[j].destination_m)
    # a change of partition is matched from where the vehicles are
    feed_step(core, 3, [range(6)], moved, epoch=3)
    merged = {a.receiver: a for a in core.process()}
    assert core.epoch == 4 and core.partition == ((0, 1, 2, 3, 4, 5),)
    whole = allocate(core.partition, moved, core.goal_scenario)
    assert all(np.allclose(merged[i].destination_m, whole[i].destination_m) for i in range(6))


@pytest.mark.parametrize("swarm_clock", [True, False])
def test_a_controller_restarted_late_on_the_swarm_clock_waits_for_every_view(
        tower, swarm_clock: bool) -> None:
    """A ground station restarted at 11 s of a lockstep flight, whose vehicles' telemetry comes
    one by one: on the swarm's clock the first view is dated by its own time, so every vehicle
    is still live and the picture is rebuilt from all six views (not from the first alone, as
    when the first view was dated 0 and the five others 11 s stale)."""
    from groundstation.controller import Controller
    from onboard.recording import ReplayTransport
    from onboard.transport.bus import SwarmBus

    wall = [1000.0]  # the wall clock stands still: the views come faster than stale_s
    bus = SwarmBus(ReplayTransport(samples=[]), tower.swarm_id, wire.GROUND_ID)
    ctl = Controller(tower, bus, clock=lambda: wall[0], swarm_clock=swarm_clock, inline=True)
    pos = _positions(tower, 20.0)
    split = [(0, 1, 2, 3), (4, 5)]
    for i in range(6):
        g = next(g for g in split if i in g)
        ctl._on_telemetry(_telemetry(i, 55, pos[i], g, g, epoch=1))
        if i == 0:
            assert not ctl.core.rebuilt  # one view of six: nothing decided yet
    assert ctl.core.rebuilt and ctl.epoch == 1 and ctl.partition == tuple(split)
    assert ctl.core.now_s == (pytest.approx(11.0) if swarm_clock else wall[0])
