"""Fitness, neighbour sets and control effort."""

import numpy as np
import pytest

from onboard.planner.metrics import (
    control_effort,
    fitness_deg,
    min_pairwise_distance,
    neighbour_set,
)

pytestmark = pytest.mark.unit


def test_fitness_zero_in_formation_and_angles_otherwise():
    pos = {0: np.array([0.0, 0.0]), 1: np.array([1.0, 0.0]), 2: np.array([0.0, 1.0])}
    offs = {(0, 1): np.array([-2.0, 0.0]), (1, 0): np.array([2.0, 0.0]),
            (0, 2): np.array([0.0, -1.0]), (2, 0): np.array([0.0, 1.0])}
    nbrs = {0: (1, 2), 1: (0,), 2: (0,)}
    assert fitness_deg(pos, nbrs, offs) == pytest.approx(0.0, abs=1e-9)
    pos[2] = np.array([1.0, 1.0])  # 45 deg off as seen from 0, and from 2
    assert fitness_deg(pos, nbrs, offs) == pytest.approx(90.0)


def test_neighbour_set_symmetric_group_and_hearing():
    rng = np.random.default_rng(0)
    pos = {i: rng.uniform(-5, 5, 2) for i in range(10)}
    heard = {i: {j for j in range(10) if j != i and j != (i + 3) % 10} for i in range(10)}
    group = {i: i % 2 for i in range(10)}
    nb = neighbour_set(pos, heard, group, k=2)
    for i, js in nb.items():
        for j in js:
            assert i in nb[j]
            assert group[i] == group[j]
            assert j in heard[i] and i in heard[j]
    assert all(len(js) >= 1 for js in nb.values())


def test_effort_and_min_distance():
    assert control_effort(np.array([[1.0, 0.0], [0.0, 2.0]]), 0.5) == pytest.approx(2.5)
    assert min_pairwise_distance(np.array([[0, 0], [3, 4], [0, 1.5]])) == pytest.approx(1.5)
    assert min_pairwise_distance(np.zeros((1, 2))) == float("inf")
