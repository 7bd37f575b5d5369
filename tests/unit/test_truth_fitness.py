"""The run's true fitness: each update's fitness term from the ground truth's positions, with
the neighbours and offsets the vehicle flew, not from its beliefs about where they are."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from onboard import wire
from onboard.planner.metrics import fitness_term_deg
from sim_bridge.launcher import Observer, truth_fitness_deg
from sim_bridge.simulator import sample_at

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


def test_updates_without_known_offsets_or_outside_the_ground_truth_are_counted_not_guessed(
) -> None:
    ticks = np.array([0.0, 0.2])
    pos = np.zeros((2, 2, 2))
    pos[:, 1] = (1.0, 0.0)
    offsets = {(0, 0): {1: np.array([-1.0, 0.0])}}
    tel = [_tel(0, 0.2, (1,), 5, 0.0),  # epoch 5: its assignment was not seen
           _tel(0, 0.3, (1,), 0, 0.0),  # after the last tick of the ground truth
           _tel(0, 0.2, (1, 7), 0, 0.0)]  # a neighbour id beyond the swarm is left out
    total, missing = truth_fitness_deg(tel, ticks, pos, offsets)
    assert missing == 2 and total == 0.0 and math.isfinite(total)


def test_a_real_time_update_between_two_ticks_is_judged_on_the_positions_interpolated_there(
) -> None:
    # real time: an update is stamped with its position's time, which need not be a tick's.
    # Vehicle 1 goes from 1 m right of vehicle 0 (t = 0.2) to 1 m right and 1 m up (t = 0.4):
    # at 0.3 s, a quarter of the way between, it is 1 m right and 0.5 m up
    ticks = np.array([0.2, 0.4])
    pos = np.array([[[0.0, 0.0], [1.0, 0.0]],
                    [[0.0, 0.0], [1.0, 1.0]]])
    want = {1: np.array([-1.0, 0.0])}
    total, missing = truth_fitness_deg([_tel(0, 0.3, (1,), 0, 99.0)], ticks, pos, {(0, 0): want})
    assert missing == 0
    assert total == pytest.approx(fitness_term_deg(np.zeros(2), {1: np.array([1.0, 0.5])}, want))
    assert total == pytest.approx(math.degrees(math.atan2(0.5, 1.0)))


def test_sample_at_takes_a_ticks_row_or_interpolates_and_knows_nothing_outside() -> None:
    times = [0.0, 0.02, 0.04]
    values = np.array([[0.0, 10.0], [2.0, 10.0], [4.0, 0.0]])
    np.testing.assert_array_equal(sample_at(times, values, 0.02), [2.0, 10.0])
    np.testing.assert_array_equal(sample_at(times, values, 0.02 + 1e-7), [2.0, 10.0])  # a stamp
    np.testing.assert_allclose(sample_at(times, values, 0.03), [3.0, 5.0])
    np.testing.assert_array_equal(sample_at(times, values, 0.0), [0.0, 10.0])
    assert sample_at(times, values, -0.01) is None
    assert sample_at(times, values, 0.05) is None
    assert sample_at([], np.zeros((0, 2)), 0.0) is None


def _arrived(i: int, t_s: float, epoch: int = 0) -> wire.Telemetry:
    return dataclasses.replace(_tel(i, t_s, (), epoch, 0.0), arrived=True)


def test_an_arrival_counts_only_once_the_ground_truth_agrees_and_a_refuted_one_is_counted(
) -> None:
    verdicts: dict[float, bool | None] = {0.2: None, 0.4: False, 0.6: True}
    asked: list[float] = []

    def confirm(m: wire.Telemetry) -> bool | None:
        asked.append(m.t_s)
        return verdicts[m.t_s]

    obs = Observer(1, confirm=confirm)
    early = _arrived(0, 0.2)
    obs.on_telemetry(early)
    assert obs.arrived() == set()  # not known yet: not counted, asked again later
    verdicts[0.2] = False
    assert obs.arrived() == set() and obs.refuted == {0: 1}
    obs.arrived()
    assert asked == [0.2, 0.2]  # a verdict, once given, is kept
    obs.on_telemetry(_arrived(0, 0.4))
    assert obs.arrived() == set() and obs.refuted == {0: 2}
    obs.on_telemetry(_arrived(0, 0.6))
    assert obs.arrived() == {0}
    assert obs.arrival_time({0}) == pytest.approx(0.6)
    assert obs.arrived(until_s=0.5) == set()
    assert obs.refuted == {0: 2}
    # a telemetry that does not say arrived is never put to the ground truth
    obs.on_telemetry(_tel(0, 0.8, (), 0, 0.0))
    assert obs.arrived() == set() and 0.8 not in asked


def test_the_observer_keeps_every_destination_an_epoch_gave_a_vehicle() -> None:
    obs = Observer(2)

    def assign(dest: tuple[float, float]) -> wire.Assignment:
        return wire.Assignment(wire.GROUND_ID, 1.0, 1, 4, 0, (0, 1), np.array(dest), np.zeros(2),
                               {0: np.array([2.0, 0.0])})

    obs.on_assignment(assign((5.0, 1.0)))
    obs.on_assignment(assign((5.0, 1.0)))  # a re-send
    obs.on_assignment(assign((7.0, 1.0)))  # another of the same epoch (a forgery, or a restart)
    assert [d.tolist() for d in obs.destinations_of(1, 4)] == [[5.0, 1.0], [7.0, 1.0]]
    assert obs.destinations_of(0, 4) == [] and obs.destinations_of(1, 3) == []


def test_the_observer_keeps_each_vehicles_offsets_per_epoch() -> None:
    obs = Observer(2)
    a = wire.Assignment(wire.GROUND_ID, 1.0, 1, 4, 0, (0, 1), np.zeros(2), np.zeros(2),
                        {0: np.array([2.0, 0.0])})
    obs.on_assignment(a)
    obs.on_assignment(a)  # a re-send changes nothing
    assert list(obs.offsets) == [(1, 4)]
    np.testing.assert_array_equal(obs.offsets[(1, 4)][0], [2.0, 0.0])


def test_the_observer_keeps_one_telemetry_per_vehicle_and_step() -> None:
    """A copy of a step's telemetry (another sender on an open swarm: the bus drops exact
    repeats only) is counted and left out, so it cannot add to the run's sums."""
    obs = Observer(2)
    real = _tel(0, 0.2, (1,), 0, 10.0)
    obs.on_telemetry(real)
    obs.on_telemetry(dataclasses.replace(real, fitness_deg=1e6, arrived=True))
    obs.on_telemetry(_tel(1, 0.2, (0,), 0, 10.0))  # another vehicle's of the same step
    obs.on_telemetry(_tel(0, 0.4, (1,), 0, 10.0))
    assert [m.step for m in obs.telemetry[0]] == [1, 2] and obs.telemetry[0][0] is real
    assert obs.duplicates == {0: 1}
    assert math.fsum(m.fitness_deg for v in obs.telemetry.values() for m in v) == 30.0
    assert obs.arrived() == set()
