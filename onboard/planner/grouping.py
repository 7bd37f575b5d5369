"""Group views: connected components of "hear each other and share a class", with hysteresis.

Each agent runs a :class:`GroupTracker`. Its inputs per control period are its own class key,
the GroupReports it heard (each heard agent's class key and the set of agents *it* hears) and
the set of agents it hears itself. Two agents are linked when both hear each other (judged from
the visible sets) and their keys are equal; the candidate group is the connected component
containing this agent. A candidate that differs from the current view is adopted only after
the same candidate has been seen on ``split_hysteresis`` (it lost members) or
``merge_hysteresis`` (it only gained members) consecutive updates; a candidate that both loses
and gains uses the larger of the two. So a group never flaps on a key that changes for a
period or two. The group id is the smallest member id: deterministic and the same in every
member's view once the views agree.
"""

from __future__ import annotations

from collections.abc import Callable, Hashable, Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

#: same(key_a, pos_a, key_b, pos_b) -> bool, e.g. hsignature.ClassRelation.same
SameClass = Callable[[Hashable, np.ndarray, Hashable, np.ndarray], bool]


@dataclass(frozen=True)
class GroupView:
    members: tuple[int, ...]  # sorted, includes the agent itself
    group_id: int  # smallest member id
    changed: bool  # True on the update that adopted a new view


def candidate_group(self_id: int, my_key: Hashable,
                    reports: Mapping[int, tuple[Hashable, Iterable[int]]],
                    heard: Iterable[int], *, positions: Mapping[int, np.ndarray] | None = None,
                    same: SameClass | None = None) -> tuple[int, ...]:
    """The connected component containing ``self_id`` (sorted).

    Without ``same``, "share a class" is key equality. With ``same`` (and ``positions`` of this
    agent and of every reporter), it is ``same(key_a, pos_a, key_b, pos_b)``; a pair with a
    missing position is not linked.
    """
    keys: dict[int, Hashable] = {self_id: my_key}
    vis: dict[int, set[int]] = {self_id: {int(j) for j in heard}}
    for j, (key, visible) in reports.items():
        if int(j) == self_id:
            continue
        keys[int(j)] = key
        vis[int(j)] = {int(v) for v in visible}
    seen = {self_id}
    stack = [self_id]
    while stack:
        a = stack.pop()
        for b in vis.get(a, ()):
            if b in seen or b not in keys:
                continue
            if a not in vis.get(b, ()):
                continue
            if same is None:
                linked = keys[a] == keys[b]
            else:
                pa = None if positions is None else positions.get(a)
                pb = None if positions is None else positions.get(b)
                linked = pa is not None and pb is not None and same(keys[a], pa, keys[b], pb)
            if linked:
                seen.add(b)
                stack.append(b)
    return tuple(sorted(seen))


class GroupTracker:
    """One agent's group view with split/merge hysteresis (in control periods)."""

    def __init__(self, self_id: int, split_hysteresis: int, merge_hysteresis: int,
                 initial_members: Iterable[int] | None = None) -> None:
        if split_hysteresis < 1 or merge_hysteresis < 1:
            raise ValueError("split_hysteresis and merge_hysteresis must be >= 1")
        self.self_id = int(self_id)
        self.split_h = int(split_hysteresis)
        self.merge_h = int(merge_hysteresis)
        self._members: tuple[int, ...] | None = None
        if initial_members is not None:
            self._members = tuple(sorted({int(m) for m in initial_members} | {self.self_id}))
        self._pending: tuple[int, ...] | None = None
        self._count = 0

    @property
    def view(self) -> GroupView | None:
        if self._members is None:
            return None
        return GroupView(self._members, self._members[0], False)

    def update(self, my_key: Hashable, reports: Mapping[int, tuple[Hashable, Iterable[int]]],
               heard: Iterable[int], *, positions: Mapping[int, np.ndarray] | None = None,
               same: SameClass | None = None) -> GroupView:
        """One control period.

        ``reports``: heard agent j -> (its class key, its visible set) from its GroupReport;
        ``heard``: the agents this one hears. Optional ``positions`` (agent -> (2,) [m],
        including this agent) and ``same`` (e.g. ``ClassRelation(...).same``) replace key
        equality by the pairwise class test; see :func:`candidate_group`.
        """
        cand = candidate_group(self.self_id, my_key, reports, heard, positions=positions,
                               same=same)
        if self._members is None:  # the first view is adopted at once
            self._members = cand
            self._pending, self._count = None, 0
            return GroupView(cand, cand[0], True)
        if cand == self._members:
            self._pending, self._count = None, 0
            return GroupView(self._members, self._members[0], False)
        if cand == self._pending:
            self._count += 1
        else:
            self._pending, self._count = cand, 1
        cur, new = set(self._members), set(cand)
        if new < cur:
            need = self.split_h
        elif new > cur:
            need = self.merge_h
        else:
            need = max(self.split_h, self.merge_h)
        if self._count >= need:
            self._members = cand
            self._pending, self._count = None, 0
            return GroupView(cand, cand[0], True)
        return GroupView(self._members, self._members[0], False)


# ---------------------------------------------------------------- partitions of the swarm
#
# What the ground station, the launcher's observer, the report and the harness make of everyone's
# views: whether they agree, the partition they form, and how one partition became the next.

Partition = tuple[tuple[int, ...], ...]  # sorted groups, each sorted


def normalise_partition(groups: Iterable[Iterable[int]]) -> Partition:
    """``groups`` as a :data:`Partition`: each group sorted, the groups sorted; empty ones dropped."""
    return tuple(sorted(tuple(sorted(int(i) for i in g)) for g in groups if g))


def mutual_components(views: Mapping[int, Iterable[int]]) -> Partition:
    """Groups from possibly disagreeing views: components of "i lists j and j lists i".

    Only vehicles that have a view take part; a member listed by nobody else stays alone.
    """
    sets = {i: set(v) | {i} for i, v in views.items()}
    parent = {i: i for i in sets}

    def find(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for i, vi in sets.items():
        for j in vi:
            if j != i and j in sets and i in sets[j]:
                ra, rb = find(i), find(j)
                if ra != rb:
                    parent[max(ra, rb)] = min(ra, rb)
    comps: dict[int, list[int]] = {}
    for i in sets:
        comps.setdefault(find(i), []).append(i)
    return normalise_partition(comps.values())


def views_agree(views: Mapping[int, Iterable[int]]) -> bool:
    """True if the views form a partition: every vehicle's view is exactly its group's.

    A vehicle counts as a member of its own view; a listed member without a view of its own
    (not reported, or gone) does not make the views disagree.
    """
    sets = {i: frozenset(v) | {i} for i, v in views.items()}
    for vi in sets.values():
        for j in vi:
            if sets.get(j, vi) != vi:
                return False
    return True


def agreed_partition(views: Mapping[int, Iterable[int]], *,
                     closed: bool = False) -> Partition | None:
    """The partition the views form, or None while they disagree.

    The views (each including its vehicle) form a partition when no vehicle is in two different
    views: then they agree (:func:`views_agree`), and a listed member without a view of its own
    (not reported, or gone) is in one group only. With ``closed``, also None while some listed
    member has no view of its own.
    """
    groups = {frozenset(int(j) for j in v) | {i} for i, v in views.items()}
    members = [j for g in groups for j in g]
    if len(members) != len(set(members)):
        return None
    if closed and not set(members) <= set(views):
        return None
    return normalise_partition(groups)


def change_kind(before: Sequence[Sequence[int]], after: Sequence[Sequence[int]]) -> str:
    """How the partition ``before`` became ``after``: "split" if ``after`` has more groups,
    "merge" if fewer, "regroup" otherwise (same number of groups; also when nothing changed,
    which callers that care test first)."""
    if len(after) > len(before):
        return "split"
    if len(after) < len(before):
        return "merge"
    return "regroup"


@dataclass(frozen=True)
class GroupChange:
    """The partition changed at control step ``step`` (time ``t_s``) [s] into ``groups``."""

    step: int
    t_s: float
    kind: str  # "split" | "merge" | "regroup"
    groups: Partition


def group_changes(partitions: Iterable[tuple[int, float, Partition]]) -> list[GroupChange]:
    """The changes along a sequence of (step, t_s, partition): one per partition that differs
    from the one before it (the first one is the start, not a change)."""
    out: list[GroupChange] = []
    prev: Partition | None = None
    for step, t_s, groups in partitions:
        if prev is not None and groups != prev:
            out.append(GroupChange(int(step), float(t_s), change_kind(prev, groups), groups))
        prev = groups
    return out
