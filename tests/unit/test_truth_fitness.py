"""The run's true fitness: each update's fitness term from the ground truth's positions, with
the neighbours and offsets the vehicle flew, not from its beliefs about where they are."""

from __future__ import annotations

import math

import numpy as np
import pytest

from onboard import wire
from onboard.planner.metrics import fitness_term_deg
from sim_bridge.launcher import Observer, truth_fitness_deg

pytestmark = pytest.mark.unit


def _tel(i: int, t_s: float, neighbours: tuple[int, ...], epoch: int, belief_deg: float
         ) -> wire.Telemetry:
    return wire.Telemetry(
        sender=i, t_s=t_s, step=round(t_s / 0.2), mode="flying", pos_m=np.zeros(2),
        vel_mps=np.zeros(2), plan_m=np.zeros((3, 2)), neighbours=neighbours, group_id=0,
        epoch=epoch, prediction_ms=1.0, coordination_ms=1.0, waiting_ms=0.0, update_ms=2.0,
        primal_residual=0.0, dual_residual=0.0, fitness_deg=belief_deg, solver_status="converged",
        slack=0.0, arrived=False)


def test_true_fitness_uses_the_ground_truth_at_each_update() -> None:
    ticks = np.array([0.0, 0.2, 0.4])
    # vehicle 1 is 1 m right of vehicle 0, then (t = 0.4) 1 m right and 1 m up
    pos = np.array([[[0.0, 0.0], [1.0, 0.0]],
                    [[0.0, 0.0], [1.0, 0.0]],
                    [[0.0, 0.0], [1.0, 1.0]]])
    want_01 = {1: np.array([-1.0, 0.0])}  # p0 - p1 desired: 1 right of 0
    want_10 = {0: np.array([1.0, 0.0])}
    offsets = {(0, 0): want_01, (1, 0): want_10, (0, 3): want_01}
    # the beliefs (telemetry fitness) are left aside: 99 deg each
    tel = [_tel(0, 0.2, (1,), 0, 99.0), _tel(1, 0.2, (0,), 0, 99.0), _tel(0, 0.4, (1,), 3, 99.0)]
    total, missing = truth_fitness_deg(tel, ticks, pos, offsets)
    assert missing == 0
    assert total == pytest.approx(45.0)  # in formation at 0.2 s; 45 deg off at 0.4 s
    assert total == pytest.approx(
        fitness_term_deg(pos[2][0], {1: pos[2][1]}, want_01))


def test_updates_without_known_offsets_or_off_the_ticks_are_counted_not_guessed() -> None:
    ticks = np.array([0.0, 0.2])
    pos = np.zeros((2, 2, 2))
    pos[:, 1] = (1.0, 0.0)
    offsets = {(0, 0): {1: np.array([-1.0, 0.0])}}
    tel = [_tel(0, 0.2, (1,), 5, 0.0),  # epoch 5: its assignment was not seen
           _tel(0, 0.3, (1,), 0, 0.0),  # not a tick of the ground truth
           _tel(0, 0.2, (1, 7), 0, 0.0)]  # a neighbour id beyond the swarm is left out
    total, missing = truth_fitness_deg(tel, ticks, pos, offsets)
    assert missing == 2 and total == 0.0 and math.isfinite(total)


def test_the_observer_keeps_each_vehicles_offsets_per_epoch() -> None:
    obs = Observer(2)
    a = wire.Assignment(wire.GROUND_ID, 1.0, 1, 4, 0, (0, 1), np.zeros(2), np.zeros(2),
                        {0: np.array([2.0, 0.0])})
    obs.on_assignment(a)
    obs.on_assignment(a)  # a re-send changes nothing
    assert list(obs.offsets) == [(1, 4)]
    np.testing.assert_array_equal(obs.offsets[(1, 4)][0], [2.0, 0.0])
