"""Group views: components, hysteresis, and the tower split and merge without flapping."""

import itertools

import numpy as np
import pytest

from onboard.planner import geometry
from onboard.planner.grouping import (
    GroupChange,
    GroupTracker,
    agreed_partition,
    candidate_group,
    change_kind,
    group_changes,
    mutual_components,
    normalise_partition,
    views_agree,
)
from onboard.planner.hsignature import ClassRelation, agent_class_key
from onboard.world import Obstacle

pytestmark = pytest.mark.unit


def test_candidate_group_needs_mutual_hearing_and_equal_keys():
    reports = {1: ("a", {0, 2}), 2: ("a", {1}), 3: ("b", {0}), 4: ("a", set())}
    # 0 hears 1, 3, 4; 4 does not hear 0 back; 3 has another key; 2 is reached through 1
    assert candidate_group(0, "a", reports, {1, 3, 4}) == (0, 1, 2)
    assert candidate_group(0, "b", reports, {1, 3, 4}) == (0, 3)


def test_hysteresis_split_and_merge():
    tr = GroupTracker(0, split_hysteresis=3, merge_hysteresis=2, initial_members=[0, 1, 2])
    together = {1: ("k", {0, 2}), 2: ("k", {0, 1})}
    apart = {1: ("x", {0, 2}), 2: ("x", {0, 1})}
    assert not tr.update("k", together, {1, 2}).changed
    views = [tr.update("k", apart, {1, 2}) for _ in range(3)]
    assert [v.changed for v in views] == [False, False, True]
    assert views[-1].members == (0,) and views[-1].group_id == 0
    views = [tr.update("k", together, {1, 2}) for _ in range(2)]
    assert [v.changed for v in views] == [False, True]
    assert views[-1].members == (0, 1, 2)


def test_no_flapping_under_short_key_noise():
    rng = np.random.default_rng(0)
    tr = GroupTracker(0, 3, 3, initial_members=[0, 1, 2, 3])
    changes = 0
    for _ in range(500):
        reports = {j: ("k" if rng.random() > 0.2 else "noise", {0, 1, 2, 3} - {j})
                   for j in (1, 2, 3)}
        # a flip never lasts more than two updates in a row here
        changes += tr.update("k", reports, {1, 2, 3}).changed
        for j in (1, 2, 3):
            reports[j] = ("k", reports[j][1])
        changes += tr.update("k", reports, {1, 2, 3}).changed
    assert changes == 0


def _fly_tower(seed: int, noise_m: float):
    """Six agents in two lanes fly past a radio-blocking tower with noisy straight plans."""
    tower = Obstacle(0, [14.0, 0.0], [3.0, 3.0], blocks_radio=True)
    goal = np.array([30.0, 0.0])
    axis = goal - np.array([0.0, 0.0])
    rng = np.random.default_rng(seed)
    lanes = np.array([2.4, 2.6, 2.4, -2.4, -2.6, -2.4])
    x0 = np.array([1.0, -1.0, -3.0, 1.0, -1.0, -3.0])
    trackers = [GroupTracker(i, 3, 3, initial_members=range(6)) for i in range(6)]
    history = []
    for k in range(120):
        t = 0.2 * k
        pos = np.c_[x0 + 1.6 * t, lanes]
        heard = {i: {j for j in range(6) if j != i
                     and np.linalg.norm(pos[i] - pos[j]) <= 20.0
                     and geometry.line_of_sight(pos[i], pos[j], [tower], t)} for i in range(6)}
        keys = []
        for i in range(6):
            plan = pos[i] + np.c_[np.linspace(0, 6.4, 21), np.zeros(21)]
            plan[1:] += rng.normal(scale=noise_m, size=(20, 2))
            keys.append(agent_class_key(plan, goal, [tower], axis_m=axis, t_s=t))
        rel = ClassRelation(goal, [tower], axis_m=axis, t_s=t)
        where = {i: pos[i] for i in range(6)}
        views = []
        for i, tr in enumerate(trackers):
            v = tr.update(keys[i], {j: (keys[j], heard[j]) for j in heard[i]}, heard[i],
                          positions=where, same=rel.same)
            views.append(v.members)
        history.append(tuple(views))
    return history


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_tower_split_then_merge_without_flapping(seed):
    history = _fly_tower(seed, noise_m=0.08)
    lanes = {i: ((0, 1, 2) if i < 3 else (3, 4, 5)) for i in range(6)}
    everyone = (0, 1, 2, 3, 4, 5)
    split_steps = set()
    for i in range(6):
        seq = []
        for k, views in enumerate(history):
            if not seq or seq[-1][1] != views[i]:
                seq.append((k, views[i]))
        # one split to its own lane, then the group only grows (the merge, as members clear
        # the tower one by one) until it is the whole formation again: never a flap
        assert seq[0][1] == everyone and seq[1][1] == lanes[i], seq
        assert seq[-1][1] == everyone, seq
        for (_, before), (_, after) in itertools.pairwise(seq[1:]):
            assert set(before) < set(after), seq
        split_steps.add(seq[1][0])
    # every agent splits at the same update, while the lanes still hear each other in front
    # of the tower (the front agents are then at x = 1 + 1.6 t < 12.5)
    assert len(split_steps) == 1
    assert 1.0 + 1.6 * 0.2 * split_steps.pop() < 12.5


# ---------------------------------------------------------------- partitions


def test_change_kind_counts_groups():
    assert change_kind([[0, 1, 2, 3]], [[0, 1], [2, 3]]) == "split"
    assert change_kind([[0, 1], [2, 3]], [[0, 1, 2, 3]]) == "merge"
    assert change_kind([[0, 1], [2, 3]], [[0, 2], [1, 3]]) == "regroup"
    assert change_kind([[0, 1]], [[0, 1]]) == "regroup"  # equal: the caller tests first


def test_normalise_partition_sorts_and_drops_empty_groups():
    assert normalise_partition([{3, 2}, (), [1, 0]]) == ((0, 1), (2, 3))


def test_mutual_components_and_agreement():
    assert mutual_components({0: (0, 1), 1: (0, 1), 2: (2,)}) == ((0, 1), (2,))
    # 0 claims 2 but 2 does not claim 0
    assert mutual_components({0: (0, 1, 2), 1: (0, 1), 2: (2, 3), 3: (2, 3)}) == ((0, 1), (2, 3))
    assert views_agree({0: (0, 1), 1: (0, 1), 2: (2,)})
    assert not views_agree({0: (0, 1, 2), 1: (0, 1), 2: (2,)})
    # a listed member without a view does not make the views disagree
    assert views_agree({0: (0, 1, 5), 1: (0, 1, 5)})


def test_agreed_partition():
    assert agreed_partition({0: (0, 1), 1: (1, 0), 2: (2,)}) == ((0, 1), (2,))
    assert agreed_partition({0: (0, 1, 2), 1: (0, 1), 2: (2,)}) is None
    assert agreed_partition({}) == ()
    # 5 has no view (gone): one group may still list it, two may not
    assert agreed_partition({0: (0, 5), 1: (1,)}) == ((0, 5), (1,))
    assert agreed_partition({0: (0, 5), 1: (1, 5)}) is None
    # closed: every listed member must have reported
    assert agreed_partition({0: (0, 5), 1: (1,)}, closed=True) is None
    assert agreed_partition({0: (0, 1), 1: (0, 1)}, closed=True) == ((0, 1),)


def test_group_changes_name_each_change():
    parts = [(0, 0.0, ((0, 1, 2, 3),)), (5, 1.0, ((0, 1, 2, 3),)), (10, 2.0, ((0, 1), (2, 3))),
             (15, 3.0, ((0, 2), (1, 3))), (20, 4.0, ((0, 1, 2, 3),))]
    assert group_changes(parts) == [
        GroupChange(10, 2.0, "split", ((0, 1), (2, 3))),
        GroupChange(15, 3.0, "regroup", ((0, 2), (1, 3))),
        GroupChange(20, 4.0, "merge", ((0, 1, 2, 3),)),
    ]
    assert group_changes([]) == [] and group_changes(parts[:1]) == []
