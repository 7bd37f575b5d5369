"""``goto X Y --formation NAME``: the ground-station controller flies the named formation in
the new epoch of assignments (a line abreast across the way to the goal, a column along it, a
circle), keeps it for the epochs after, and refuses unknown names at the command line."""

from __future__ import annotations

import numpy as np
import pytest

from groundstation.allocator import FORMATIONS, named_formation, nominal_spacing_m
from groundstation.commands import CommandSpec, parse_command
from groundstation.controller import ControllerCore
from onboard import wire
from onboard.errors import ConfigError
from onboard.scenario import load_scenario
from tests.unit.test_allocator_controller import feed_step

pytestmark = pytest.mark.unit


def test_named_formations_keep_the_spacing_and_face_the_way_to_the_goal() -> None:
    sc = load_scenario("tower")
    spacing = nominal_spacing_m(sc)
    north = np.array([1.0, 0.0])
    line = named_formation(sc, "line", north).formation_offsets()
    assert np.allclose(line[:, 0], 0.0) and np.allclose(np.diff(line[:, 1]), spacing)
    column = named_formation(sc, "column", np.array([0.0, -3.0])).formation_offsets()
    assert np.allclose(column[:, 0], 0.0) and np.allclose(np.diff(column[:, 1]), -spacing)
    circle = named_formation(sc, "circle", north).formation_offsets()
    assert nominal_spacing_m(named_formation(sc, "circle", north)) == pytest.approx(spacing)
    for offsets in (line, column, circle):
        assert len(offsets) == sc.vehicles.count
        np.testing.assert_allclose(offsets.mean(axis=0), 0.0, atol=1e-9)
    assert named_formation(sc, "", north) is sc
    with pytest.raises(ValueError, match="expected one of circle, line, column"):
        named_formation(sc, "wedge", north)


def _goto(core: ControllerCore, pos: dict, goal: np.ndarray, formation: str,
          seq: int, k0: int, epoch: int = 0) -> tuple[list[wire.Assignment], int]:
    assert core.on_command(wire.Command(sender=wire.GROUND_ID, t_s=1.0, cmd_seq=seq, kind="goto",
                                        goal_m=goal, formation=formation, apply_step=k0 + 2))
    k, out = k0, []
    while not out and k < k0 + 20:
        feed_step(core, k, [range(6)], pos, epoch=epoch)
        out = core.process()
        k += 1
    return out, k


def test_goto_with_a_formation_is_the_next_epoch_in_that_formation() -> None:
    sc = load_scenario("tower")
    core = ControllerCore(sc, views_from="group")
    pos = {i: p for i, p in enumerate(sc.start_positions())}
    feed_step(core, 0, [range(6)], pos)
    assert core.process() == []
    goal = np.array([0.0, 30.0])  # due east of the swarm: a line abreast runs north-south
    out, k = _goto(core, pos, goal, "line", 300, 1)
    assert out and core.epoch == 1
    slots = np.array([a.destination_m for a in sorted(out, key=lambda a: a.receiver)])
    np.testing.assert_allclose(slots[:, 1], goal[1], atol=1e-9)  # every slot on the line
    line = named_formation(sc, "line", goal - sc.start_positions().mean(0)).formation_offsets()
    np.testing.assert_allclose(np.sort(slots[:, 0]) - goal[0], np.sort(line[:, 0]), atol=1e-9)
    a0 = next(a for a in out if a.receiver == 0)
    for j, off in a0.offsets_m.items():  # the formation the vehicles keep is that line too
        np.testing.assert_allclose(off, slots[0] - slots[j], atol=1e-9)
    # a goto without a formation flies the scenario's own again
    back, _ = _goto(core, pos, goal, "", 301, k, epoch=1)
    slots = np.array([a.destination_m for a in sorted(back, key=lambda a: a.receiver)])
    assert np.ptp(slots[:, 1]) > 1.0


def test_an_unknown_formation_is_refused_at_the_command_line_and_ignored_by_the_controller() -> None:
    assert parse_command("goto 40 10 column").formation == "column"
    assert set(FORMATIONS) == {"circle", "line", "column"}
    with pytest.raises(ConfigError, match="formation 'wedge'"):
        parse_command("goto 40 10 wedge")
    with pytest.raises(ConfigError, match="formation 'line'"):
        CommandSpec("hold", None, "line")
    sc = load_scenario("tower")
    core = ControllerCore(sc, views_from="group")
    pos = {i: p for i, p in enumerate(sc.start_positions())}
    feed_step(core, 0, [range(6)], pos)
    core.process()
    out, _ = _goto(core, pos, np.array([20.0, 0.0]), "wedge", 300, 1)  # from another tool
    centre = np.mean([a.destination_m for a in out], axis=0)
    np.testing.assert_allclose(centre, [20.0, 0.0], atol=1e-6)
