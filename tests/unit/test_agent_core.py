"""AgentCore: whole control updates of three cores (real planner, real CasADi) connected in
memory, with a message of each kind going missing; the onboard driver runs the same update."""

from __future__ import annotations

import dataclasses
import logging
import threading
from collections.abc import Callable, Iterable, Mapping
from types import SimpleNamespace
from typing import TypeVar

import numpy as np
import pytest

from onboard import wire
from onboard.agent import OnboardAgent, WaitBudget
from onboard.core import AgentCore, UpdateTimings
from onboard.planner.dynamics import step as dyn_step
from onboard.protocols import AgentBus
from onboard.recording import ReplayTransport
from onboard.replay import Recording, VerifyCounts, verify
from onboard.scenario import ObstacleConfig, load_scenario
from onboard.transport.bus import SwarmBus
from onboard.transport.linkfilter import LinkFilter

pytestmark = pytest.mark.unit

M = TypeVar("M")
SC = load_scenario("tower", count=3)
N = SC.vehicles.count
FIRST_ITERATIONS = SC.planner.admm_iterations + SC.planner.init_iterations
#: the same with the last iteration's duals carried by the next state
SC_CARRY = dataclasses.replace(SC, planner=dataclasses.replace(SC.planner, duals_in_state=True))

#: drop(kind, sender, receiver, step, iteration) -> True if that message does not arrive
Drop = Callable[[str, int, int, int, int], bool]


def _world(sc=SC) -> wire.WorldMsg:
    return wire.WorldMsg(sender=wire.SIM_ID, t_s=0.0,
                         bottom_left_m=np.array(sc.world.bottom_left, dtype=float),
                         top_right_m=np.array(sc.world.top_right, dtype=float),
                         obstacles=sc.obstacles_at_start())


class Swarm:
    """Three cores updated in lockstep, phase by phase, over an in-memory bus that behaves as
    ``SwarmBus`` does: every message reaches every other core unless ``drop`` says it is
    lost, and a core is handed, per sender it expects, that sender's message of the round or,
    lost, the newest older one it got. The vehicles fly the first input of their plans
    (double integrator). ``alive(receiver, k)``, if given, is the live set a core is told at
    step ``k`` (else every vehicle)."""

    def __init__(self, sc=SC, drop: Drop | None = None,
                 alive: Callable[[int, int], Iterable[int]] | None = None) -> None:
        self.sc = sc
        self.drop: Drop = drop or (lambda *_: False)
        self.alive = alive or (lambda _i, _k: range(self.n))
        self.n = n = sc.vehicles.count
        self.cores = [AgentCore(i, sc) for i in range(n)]
        self.pos = sc.start_positions().copy()
        self.vel = np.zeros((n, 2))
        self.world: wire.WorldMsg | None = _world(sc)
        self.assignments: dict[int, wire.Assignment] = {}
        self.flown: list[tuple[np.ndarray, np.ndarray]] = []  # (pos, vel) at each update
        self.states: dict[int, list[wire.AgentState]] = {}
        self.xs: dict[tuple[int, int], dict[int, wire.AdmmX]] = {}
        self.duals: dict[tuple[int, int], dict[int, wire.AdmmDuals]] = {}
        # (kind, receiver) -> sender -> the newest message of that kind it got from the sender
        self.boxes: dict[tuple[str, int], dict[int, object]] = {}
        self.reports: dict[int, dict[int, wire.GroupReport]] = {}
        self.telemetry: dict[int, list[wire.Telemetry]] = {}

    def _deliver(self, kind: str, k: int, it: int, receiver: int, expect,
                 sent: Mapping[int, M]) -> dict[int, M]:
        box = self.boxes.setdefault((kind, receiver), {})
        for j, m in sent.items():
            if getattr(m, "recipients", ()) and receiver not in m.recipients:
                continue  # addressed to others: Zenoh never hands it to this vehicle
            if j != receiver and not self.drop(kind, j, receiver, k, it):
                box[j] = m
        return {j: box[j] for j in sorted(expect) if j in box}  # type: ignore[misc]

    def update(self, k: int) -> list[wire.Telemetry]:
        t_s = k * self.sc.planner.ts_s
        cores = self.cores
        self.flown.append((self.pos.copy(), self.vel.copy()))
        states = [c.begin_update(k, t_s, self.pos[i].copy(), self.vel[i].copy(),
                                 None if self.drop("assign", wire.GROUND_ID, i, k, 0)
                                 else self.assignments.get(i))
                  for i, c in enumerate(cores)]
        self.states[k] = states
        for i, c in enumerate(cores):
            world = None if self.drop("world", wire.SIM_ID, i, k, 0) else self.world
            c.states_arrived(self._deliver("state", k, 0, i, set(range(self.n)) - {i},
                                           dict(enumerate(states))), self.alive(i, k), world)
        for it in range(cores[0].iterations):
            outs = [c.predict() for c in cores]
            self.xs[(k, it)] = sent = {i: o.messages[0] for i, o in enumerate(outs)}
            outs = [c.x_arrived(self._deliver("x", k, it, i, outs[i].expect, sent))
                    for i, c in enumerate(cores)]
            self.duals[(k, it)] = sent = {i: o.messages[0] for i, o in enumerate(outs)
                                          if o.messages}  # none at the last iteration, carried
            for i, c in enumerate(cores):
                c.duals_arrived(self._deliver("dual", k, it, i, outs[i].expect, sent))
        # each report goes out alone (to the ground tools) and with its vehicle's next state
        self.reports[k] = {i: c.classify().messages[0] for i, c in enumerate(cores)}
        self.telemetry[k] = tel = [c.finish(UpdateTimings(), {}) for c in cores]
        u = np.array([c.plan.inputs_mps2[0] for c in cores])
        self.pos, self.vel = dyn_step(self.pos, self.vel, u, ts_s=self.sc.planner.ts_s)
        return tel

    def run(self, steps: int) -> Swarm:
        for k in range(steps):
            self.update(k)
        return self

    def run_from(self, first: int, end: int) -> Swarm:
        for k in range(first, end):
            self.update(k)
        return self


@pytest.fixture(scope="module")
def reference() -> Swarm:
    """Four updates with nothing lost."""
    return Swarm().run(4)


def _refs(k: int, it: int, senders) -> tuple[tuple[int, int, int], ...]:
    return tuple((j, k, it) for j in senders)


def _assert_plan_ok(sc, tel: wire.Telemetry, core: AgentCore | None = None) -> None:
    """The telemetry's plan is a finite solver answer from where the vehicle was; with the
    ``core`` (that has just sent ``tel``), its plan is that one and within the bounds."""
    assert tel.solver_status == "converged" and np.all(np.isfinite(tel.plan_m))
    np.testing.assert_array_equal(tel.plan_m[0], tel.pos_m)  # row 0: where it is
    if core is None:
        return
    plan = core.plan
    assert plan is not None and not plan.fallback
    np.testing.assert_array_equal(tel.plan_m, plan.positions_m)
    assert np.max(np.linalg.norm(plan.velocities_mps, axis=1)) <= sc.vehicles.max_speed_mps + 1e-6
    assert np.max(np.linalg.norm(plan.inputs_mps2, axis=1)) <= sc.vehicles.max_accel_mps2 + 1e-6


# ---------------------------------------------------------------- nothing lost


def test_three_cores_hear_each_other_and_agree(reference: Swarm) -> None:
    for k, tel in reference.telemetry.items():
        its = FIRST_ITERATIONS if k == 0 else SC.planner.admm_iterations
        for i, t in enumerate(tel):
            others = tuple(j for j in range(N) if j != i)
            _assert_plan_ok(SC, t, reference.cores[i] if k == max(reference.telemetry) else None)
            assert t.neighbours == others and t.members == (0, 1, 2) and t.epoch == 0
            rounds = tuple(_refs(k, it, others) for it in range(its))
            assert t.inputs == wire.UpdateInputs(
                alive=others, states=tuple((j, t.t_s) for j in others), xs=rounds,
                duals=rounds, reports=tuple((j, k - 1) for j in others if k > 0),
                world_t_s=0.0, epoch=0)
            state = reference.states[k][i]
            assert state.step == k and state.health == 0
            # the state carries the report of the update before, the first state none
            assert state.report == (reference.reports[k - 1][i] if k > 0 else None)
            report = reference.reports[k][i]
            assert report.visible == others and report.members == (0, 1, 2)
        # every core sent one AdmmDuals with an entry for each neighbour at every iteration,
        # and its x to all
        for it in range(its):
            for i, b in reference.duals[(k, it)].items():
                assert (b.step, b.iteration) == (k, it)
                assert [d.receiver for d in b.duals] == [j for j in range(N) if j != i]
            assert all(x.iteration == it and x.step == k for x in reference.xs[(k, it)].values())
    # the formation moves towards the goal
    first, last = reference.flown[0][0], reference.pos
    assert np.all(last[:, 0] > first[:, 0])


def test_the_core_is_deterministic(reference: Swarm) -> None:
    again = Swarm().run(4)
    for k in reference.telemetry:
        for a, b in zip(reference.telemetry[k], again.telemetry[k], strict=True):
            np.testing.assert_array_equal(a.plan_m, b.plan_m)
            assert a.inputs == b.inputs and a.fitness_deg == b.fitness_deg


def test_phases_out_of_turn_are_refused() -> None:
    core = AgentCore(0, SC)
    with pytest.raises(RuntimeError, match="no control update in progress"):
        _ = core.iterations
    with pytest.raises(RuntimeError, match=r"predict\(\) called while begin_update\(\) is due"):
        core.predict()
    core.begin_update(0, 0.0, SC.start_positions()[0], np.zeros(2), None)
    with pytest.raises(RuntimeError, match=r"classify\(\) called while states_arrived\(\)"):
        core.classify()


# ---------------------------------------------------------------- the last duals in the state


def _carried(sw: Swarm, k: int) -> dict[int, wire.AdmmDuals]:
    """Each core's AdmmDuals of the last iteration of step ``k`` (planner.duals_in_state):
    carried by its state of ``k + 1`` (of the last step flown, not sent yet: the core's)."""
    if k + 1 in sw.states:
        return {i: s.duals for i, s in enumerate(sw.states[k + 1])}
    return {i: c.last_duals for i, c in enumerate(sw.cores)}


def test_with_the_last_duals_in_the_next_state_the_flight_is_the_same(reference: Swarm) -> None:
    """``planner.duals_in_state``: the last iteration sends no bundle and waits for none; the
    next state carries it, the others take it before their warm start, and every plan is the
    one of the default exchange to the last digit."""
    carry = Swarm(SC_CARRY).run(4)
    assert all(s.duals is None for k in reference.states for s in reference.states[k])
    for k, tel in carry.telemetry.items():
        last = len(tel[0].inputs.xs) - 1
        assert not carry.duals[(k, last)]  # nothing sent
        bundles = _carried(carry, k)
        for i, t in enumerate(tel):
            others = tuple(j for j in range(N) if j != i)
            assert t.inputs.duals[last] == () and t.inputs.duals[:last] == tuple(
                _refs(k, it, others) for it in range(last))
            assert (bundles[i].sender, bundles[i].step, bundles[i].iteration) == (i, k, last)
            assert [d.receiver for d in bundles[i].duals] == list(others)
            assert carry.states[k][i].duals is None if k == 0 else carry.states[k][i].duals.step == k - 1
            ref = reference.duals[(k, last)][i]
            for j in others:
                np.testing.assert_array_equal(bundles[i].for_receiver(j).lam, ref.for_receiver(j).lam)
            np.testing.assert_array_equal(t.plan_m, reference.telemetry[k][i].plan_m)


def _duals_at_warm_start(drop: Drop | None = None) -> tuple[Swarm, dict[int, np.ndarray]]:
    """Steps 0-2 with the duals in the states; the lambda_{j->0} vehicle 0 holds for each
    neighbour j when step 2's warm start begins (before its time shift)."""
    sw = Swarm(SC_CARRY, drop=drop).run(2)
    core, seen = sw.cores[0], {}
    begin = core.planner.begin_step

    def spy(*args, **kwargs):
        seen.update({j: p.lam_ji.copy() for j, p in core.planner._peers.items()})
        return begin(*args, **kwargs)

    core.planner.begin_step = spy
    sw.update(2)
    return sw, seen


def _lam_for_0(bundle: wire.AdmmDuals) -> np.ndarray:
    lam = bundle.for_receiver(0).lam.copy()
    lam[0] = 0.0  # row 0 carries no multiplier
    return lam


def test_the_carried_duals_enter_the_warm_start_and_a_lost_state_takes_them_along() -> None:
    sw, seen = _duals_at_warm_start()
    last = SC.planner.admm_iterations - 1
    for j in (1, 2):
        carried = sw.states[2][j].duals
        assert (carried.sender, carried.step, carried.iteration) == (j, 1, last)
        np.testing.assert_array_equal(seen[j], _lam_for_0(carried))
    # a lost state takes its duals along: 0 keeps 2's of step 1's first iteration (the older
    # state standing in carries step 0's, which are not taken)
    sw, seen = _duals_at_warm_start(_lose("state", 2, 0, step=2))
    np.testing.assert_array_equal(seen[2], _lam_for_0(sw.duals[(1, 0)][2]))
    np.testing.assert_array_equal(seen[1], _lam_for_0(sw.states[2][1].duals))


def test_with_the_duals_in_the_state_an_older_stand_in_does_not_undo_them() -> None:
    """2's bundle of step 2, iteration 0, to 0 is lost. The newest one on the duals key, of
    step 1's first iteration, stands in; it is older than the duals of step 1's last iteration
    that came with 2's state of step 2, so 0 keeps those (time-shifted by the warm start)."""
    sw = Swarm(SC_CARRY, drop=_lose("dual", 2, 0, step=2, iteration=0)).run(3)
    ts = SC.planner.ts_s
    assert sw.telemetry[2][0].inputs.duals == (((1, 2, 0), (2, 1, 0)), ())
    assert sw.cores[0].dual_times[2] == (1 * ts, 1) and sw.cores[0].dual_times[1] == (2 * ts, 0)
    clean = Swarm(SC_CARRY).run(3)
    assert not np.array_equal(sw.xs[(2, 1)][0].positions_m, clean.xs[(2, 1)][0].positions_m)
    for i in (1, 2):
        np.testing.assert_array_equal(sw.xs[(2, 1)][i].positions_m, clean.xs[(2, 1)][i].positions_m)
    for i in range(N):
        _assert_plan_ok(SC, sw.telemetry[2][i], sw.cores[i])


# ---------------------------------------------------------------- one message lost


def _lose(kind: str, sender: int, receiver: int, step: int, iteration: int = 0) -> Drop:
    def drop(kd: str, s: int, r: int, k: int, it: int) -> bool:
        return (kd, s, r, k, it) == (kind, sender, receiver, step, iteration)

    return drop


def test_a_lost_state_is_replaced_by_the_older_one(reference: Swarm) -> None:
    sw = Swarm(drop=_lose("state", 2, 0, step=2)).run(4)
    t0 = sw.telemetry[2][0]
    ts = SC.planner.ts_s
    # vehicle 0 still hears 2, from its state of the step before; nothing else changes
    assert t0.inputs.states == ((1, 2 * ts), (2, 1 * ts)) and t0.inputs.alive == (1, 2)
    assert sw.reports[2][0].visible == (1, 2) and t0.neighbours == (1, 2)
    assert t0.inputs.xs[0] == _refs(2, 0, (1, 2))
    for i in range(N):
        _assert_plan_ok(SC, sw.telemetry[2][i])
    assert sw.telemetry[3][0].inputs.states == ((1, 3 * ts), (2, 3 * ts))


def test_a_neighbour_unheard_beyond_the_window_is_dropped_and_comes_back() -> None:
    keep = 1
    sc = dataclasses.replace(SC, planner=dataclasses.replace(SC.planner, keep_neighbour_steps=keep))

    def drop(_kind: str, s: int, r: int, k: int, _it: int) -> bool:  # 2 -> 0 silent at 1..3
        return (s, r) == (2, 0) and 1 <= k <= 3

    sw = Swarm(sc, drop=drop).run(5)
    heard = [sw.reports[k][0].visible for k in range(5)]
    # within the window (step 1: 2's step-0 messages stand in) 2 keeps its place ...
    assert heard[:2] == [(1, 2), (1, 2)] and sw.telemetry[1][0].neighbours == (1, 2)
    assert sw.telemetry[1][0].inputs.xs[0] == ((1, 1, 0), (2, 0, FIRST_ITERATIONS - 1))
    # ... beyond it, it is unheard, until its messages come again
    assert heard[2:] == [(1,), (1,), (1, 2)]
    assert sw.telemetry[2][0].neighbours == (1,) and sw.telemetry[4][0].neighbours == (1, 2)
    for k in range(5):
        for i in range(N):
            _assert_plan_ok(sc, sw.telemetry[k][i])


def test_a_vehicle_whose_states_are_lost_but_whose_plans_come_stays_heard_and_avoided() -> None:
    """2's states stop reaching 0 from step 1 on, its x keep coming: the first x of each
    update says where 2 is and what it plans, so 0 keeps hearing 2 beyond the states' window
    (2 stays among the vehicles it reports as heard and in its separation rows). Before, 2
    dropped out of every row after ``keep_neighbour_steps`` updates."""
    keep = 1
    sc = dataclasses.replace(SC, planner=dataclasses.replace(SC.planner, keep_neighbour_steps=keep))
    sw = Swarm(sc, drop=lambda kind, s, r, k, _it: kind == "state" and (s, r) == (2, 0) and k >= 1)
    sw.run(2 + keep + 2)
    ts = sc.planner.ts_s
    core = sw.cores[0]
    for k in range(2, 2 + keep + 2):
        tel = sw.telemetry[k][0]
        assert tel.inputs.states[1] == (2, 0.0), k  # 2's newest state: of step 0
        assert (2, k, 0) in tel.inputs.xs[0], k  # its first x of this update was taken
        assert sw.reports[k][0].visible == (1, 2), k  # and it is still heard
    assert core.heard_at[2] == pytest.approx((2 + keep + 1) * ts)
    np.testing.assert_allclose(core.last_positions[2], sw.flown[-1][0][2])
    assert 2 in core.planner._others  # in the separation rows, with its newest plan


def test_a_lost_x_is_replaced_by_the_older_one(reference: Swarm) -> None:
    sw = Swarm(drop=_lose("x", 2, 0, step=2, iteration=1)).run(3)
    t0 = sw.telemetry[2][0]
    # 2's x of iteration 0 stands in for its lost x of iteration 1
    assert t0.inputs.xs == (_refs(2, 0, (1, 2)), ((1, 2, 1), (2, 2, 0)))
    assert all(t.neighbours == tuple(j for j in range(N) if j != i)
               for i, t in enumerate(sw.telemetry[2]))  # the pairs stand
    ref_duals, duals = reference.duals[(2, 1)], sw.duals[(2, 1)]
    # everything before the loss, and all the others do at that iteration, agree
    for i in range(N):
        np.testing.assert_array_equal(sw.xs[(2, 1)][i].positions_m,
                                      reference.xs[(2, 1)][i].positions_m)
    for i, j in [(1, 0), (1, 2), (2, 0), (2, 1)]:
        np.testing.assert_array_equal(duals[i].for_receiver(j).z_m,
                                      ref_duals[i].for_receiver(j).z_m)
    # vehicle 0 still answers 2 (with 2's plan of iteration 0), so its duals differ
    assert not np.array_equal(duals[0].for_receiver(2).z_m, ref_duals[0].for_receiver(2).z_m)
    # the plan it flies is its prediction of that iteration, made before the loss
    np.testing.assert_array_equal(t0.plan_m, reference.telemetry[2][0].plan_m)
    for i in range(N):
        _assert_plan_ok(SC, sw.telemetry[2][i], sw.cores[i])


def test_a_lost_dual_is_replaced_by_the_older_one(reference: Swarm) -> None:
    sw = Swarm(drop=_lose("dual", 2, 0, step=2, iteration=0)).run(3)
    t0 = sw.telemetry[2][0]
    # 2's AdmmDuals of the step before stands in (time-shifted)
    assert t0.inputs.duals == (((1, 2, 0), (2, 1, 1)), _refs(2, 1, (1, 2)))
    # 0's next prediction uses that older dual; the others' do not change
    assert not np.array_equal(sw.xs[(2, 1)][0].positions_m, reference.xs[(2, 1)][0].positions_m)
    for i in (1, 2):
        np.testing.assert_array_equal(sw.xs[(2, 1)][i].positions_m,
                                      reference.xs[(2, 1)][i].positions_m)
    for i in range(N):
        _assert_plan_ok(SC, sw.telemetry[2][i], sw.cores[i])


def test_neighbours_that_disagree_still_exchange_one_message_each() -> None:
    """0 loses 2's x of the first iteration while 2 gets 0's: they may disagree about being
    neighbours; 2's AdmmDuals still comes to 0 (with or without an entry for it), so no wait
    hangs on a message that is never sent."""
    sw = Swarm(drop=lambda kind, s, r, k, it: kind == "x" and (s, r) == (2, 0) and it == 0
               and k == 0).run(1)
    t0, t2 = sw.telemetry[0][0], sw.telemetry[0][2]
    for it in range(FIRST_ITERATIONS):
        assert {j for j, *_ in t0.inputs.duals[it]} == set(t0.neighbours)
        assert {j for j, *_ in t2.inputs.duals[it]} == set(t2.neighbours)
        # every vehicle expected at an iteration sent its bundle of that iteration
        assert all(sw.duals[(0, it)][j].iteration == it for j in range(N))
    assert 2 not in t0.neighbours or (2, 0, 0) not in t0.inputs.xs[0]


def test_later_x_and_duals_go_to_every_vehicle_that_counts_the_sender_a_neighbour() -> None:
    """Five vehicles with at most two proposed neighbours each, 25 % of the states and of the
    first iteration's x lost at random (the Swarm delivers an addressed message to its
    recipients only, as Zenoh does): whenever a vehicle counts j as its neighbour, it is among
    the recipients of j's later x and duals of that step, so it gets them unless they are lost
    and no wait hangs on a message never sent; and without loss the messages are addressed
    (some vehicle is left out of some sender's recipients)."""
    sc = load_scenario("tower", count=5, overrides=["planner.max_neighbours=2"])
    rng = np.random.default_rng(3)
    lost = {(kind, s, r, k): bool(rng.random() < 0.25) for kind in ("state", "x")
            for s in range(5) for r in range(5) for k in range(4)}

    def drop(kind: str, s: int, r: int, k: int, it: int) -> bool:
        return it == 0 and lost.get((kind, s, r, k), False)

    for sw in (Swarm(sc, drop).run(4), Swarm(sc).run(2)):
        for k, tel in sw.telemetry.items():
            for t in tel:
                for j in t.neighbours:
                    for it in range(1 if k else FIRST_ITERATIONS):
                        to = sw.duals[(k, it)][j].recipients
                        assert not to or t.sender in to, (k, it, j, t.sender)
                    later = sw.xs.get((k, 1))
                    if later is not None:
                        assert not later[j].recipients or t.sender in later[j].recipients
                # a neighbour's bundle was used at every iteration unless it was lost
                assert {j for j, *_ in t.inputs.duals[0]} == set(t.neighbours)
    clean = Swarm(sc).run(2)
    assert any(b.recipients and len(b.recipients) < 4 for b in clean.duals[(1, 0)].values())
    assert all(m.recipients == () for m in clean.xs[(1, 0)].values())  # x of iteration 0: all


def test_lost_states_take_their_reports_along_the_older_one_stands_in_then_the_view_splits(
) -> None:
    """A group report travels in its vehicle's next state: when 2's states stop reaching 0
    (from step 2 on), 2's newest state that came (of step 1, with its report of step 0) stands
    in while it is recent enough; after that 2 is unheard and 0's view leaves it out once the
    hysteresis has passed. 1 keeps hearing 2 and its view stays whole."""
    h, keep = SC.planner.split_hysteresis, 1
    sc = dataclasses.replace(SC, planner=dataclasses.replace(SC.planner, keep_neighbour_steps=keep))

    def drop(kind: str, s: int, r: int, k: int, _it: int) -> bool:
        return kind == "state" and (s, r) == (2, 0) and k >= 2

    end = 2 + keep + h
    sw = Swarm(sc, drop=drop).run(end)
    for k in range(2, end):
        tel = sw.telemetry[k][0]
        stand_in = k < 2 + keep
        assert tel.inputs.reports == (((1, k - 1), (2, 0)) if stand_in else ((1, k - 1),)), k
        assert tel.inputs.states[1] == (2, sc.planner.ts_s), k  # 2's state of step 1
        # the view: whole while 2's report stands in, without 2 once the hysteresis passed
        assert tel.members == ((0, 1) if k >= 2 + keep + h - 1 else (0, 1, 2)), k
        assert sw.telemetry[k][1].members == (0, 1, 2)
        assert sw.telemetry[k][1].inputs.reports == ((0, k - 1), (2, k - 1))


def test_a_lost_world_plans_with_the_scenario_obstacles() -> None:
    # the world the simulator publishes has a block right ahead of the formation
    block = ObstacleConfig(center=(5.0, 0.0), size=(1.0, 6.0), name="block")
    sc = dataclasses.replace(SC, obstacles=(*SC.obstacles, block))
    with_world = Swarm(sc).run(1)
    none = Swarm(sc, drop=lambda kind, _s, r, _k, _it: kind == "world" and r == 0)
    none.world = _world(SC)  # the others hear of a world without the block
    none.run(1)
    t0 = none.telemetry[0][0]
    assert t0.inputs.world_t_s is None
    assert none.cores[0].health & wire.HEALTH_NO_WORLD
    assert none.cores[0].state_message(0, 0.1, np.zeros(2), np.zeros(2)).health \
        == wire.HEALTH_NO_WORLD
    # vehicle 0 planned with the block (the scenario's obstacles), the others without it
    def names(swarm: Swarm, i: int) -> set[str]:
        return {o.name for o in swarm.cores[i].planner.obstacles_in_use}

    assert "block" in names(none, 0) and "block" in names(with_world, 0)
    assert "block" not in names(none, 1) and "block" in names(with_world, 1)
    _assert_plan_ok(sc, t0, none.cores[0])


def _assignment(i: int, epoch: int, apply_step: int, shift_m: float) -> wire.Assignment:
    slots = SC.goal_positions() + np.array([0.0, shift_m])
    return wire.Assignment(
        sender=wire.GROUND_ID, t_s=0.0, receiver=i, epoch=epoch, group_id=0,
        members=tuple(range(N)), destination_m=slots[i],
        group_center_m=np.asarray(SC.goal.center, dtype=float) + np.array([0.0, shift_m]),
        offsets_m={j: slots[i] - slots[j] for j in range(N) if j != i}, apply_step=apply_step)


def test_a_lost_assignment_keeps_the_vehicle_on_its_epoch() -> None:
    sw = Swarm(drop=lambda kind, _s, r, k, _it: kind == "assign" and r == 2 and k < 3)
    sw.assignments = {i: _assignment(i, 1, apply_step=2, shift_m=4.0) for i in range(N)}
    sw.run(4)
    epochs = {k: [t.epoch for t in tel] for k, tel in sw.telemetry.items()}
    assert epochs[1] == [0, 0, 0]  # its step has not come
    assert epochs[2] == [1, 1, 0]  # vehicle 2 has not got it
    assert epochs[3] == [1, 1, 1]  # it came late: flown at once
    assert [t.inputs.epoch for t in sw.telemetry[2]] == [1, 1, 0]
    np.testing.assert_array_equal(sw.cores[0].planner.goal_m, sw.assignments[0].destination_m)


# ---------------------------------------------------------------- replay of a core


def _recording(sw: Swarm, me: int) -> Recording:
    """Everything the swarm sent (what a recorder that misses nothing holds), for ``me``."""
    rec = Recording(me)
    for msg in (sw.world, *sw.assignments.values()):
        rec.add(msg)
    for k in sw.telemetry:
        # the states carry the reports of the update before; the reports also go alone
        for msg in (*sw.states[k], *sw.reports[k].values(), *sw.telemetry[k]):
            rec.add(msg)
    for by_sender in (*sw.xs.values(), *sw.duals.values()):
        for msg in by_sender.values():
            rec.add(msg)
    return rec


def test_replay_matches_bit_for_bit_on_what_each_update_used(reference: Swarm) -> None:
    for me in range(N):
        counts = VerifyCounts()
        done, diff = verify(SC, _recording(reference, me), tol=0.0, counts=counts)
        assert diff is None and done == 3  # the last update is left out
        assert counts.unrecorded == 0 and counts.messages > 0
    # a message the radio lost at the receiver is in the recording, but not used: not fed
    lost = Swarm(drop=_lose("x", 2, 0, step=2, iteration=1)).run(4)
    assert verify(SC, _recording(lost, 0), tol=0.0) == (3, None)
    # an assignment flown from its step on, one vehicle getting it late
    late = Swarm(drop=lambda kind, _s, r, k, _it: kind == "assign" and r == 2 and k < 3)
    late.assignments = {i: _assignment(i, 1, apply_step=2, shift_m=4.0) for i in range(N)}
    late.run(5)
    assert all(verify(SC, _recording(late, me), tol=0.0) == (4, None) for me in range(N))


def test_replay_says_incomplete_when_the_recording_lacks_an_input(reference: Swarm) -> None:
    rec = _recording(reference, 1)
    del rec.xs[(2, 1)][0]  # the recorder missed vehicle 0's x of step 2, iteration 1
    done, diff = verify(SC, rec, tol=0.0)
    assert done == 2 and diff is not None and diff.incomplete
    assert str(diff) == ("step 2: the recording lacks admm/x iteration 1 of vehicle 0, which "
                         "the vehicle used")
    rec = _recording(reference, 1)
    del rec.telemetry[1]
    done, diff = verify(SC, rec, tol=0.0)
    assert done == 1 and diff.incomplete and "lacks the telemetry of vehicle 1" in str(diff)
    rec = _recording(reference, 1)
    rec.worlds.clear()
    done, diff = verify(SC, rec, tol=0.0)
    assert done == 0 and diff.incomplete and "world message of t = 0.0 s" in str(diff)


def test_replay_reports_a_mismatch_of_what_the_vehicle_sent(reference: Swarm) -> None:
    rec = _recording(reference, 1)
    x = rec.xs[(2, 0)][1]
    rec.xs[(2, 0)][1] = dataclasses.replace(x, positions_m=x.positions_m + np.array([0.01, 0.0]))
    done, diff = verify(SC, rec, tol=1e-6)
    assert done == 2 and diff is not None and not diff.incomplete
    assert str(diff).startswith("step 2: admm/x iteration 0: plan differs by 0.01 m")


# ---------------------------------------------------------------- the onboard driver


def _fly_over_buses(flown, link=None, budget_s: float | None = None) -> list[wire.Telemetry]:
    """Three OnboardAgents on SwarmBuses of one in-process transport (each with the link
    filter ``link(i)`` makes, if any), each update in its own thread, at the positions
    ``flown``; the telemetry the ground heard."""
    transport = ReplayTransport(samples=[])
    buses = [SwarmBus(transport, SC.swarm_id, i, link=link(i) if link else None)
             for i in range(N)]
    ground = SwarmBus(transport, SC.swarm_id, wire.GROUND_ID, subscribe_admm=False)
    sim = SwarmBus(transport, SC.swarm_id, wire.SIM_ID, subscribe_admm=False)
    got: list[wire.Telemetry] = []
    ground.on(wire.Telemetry, got.append)
    for b in (*buses, ground, sim):
        b.start()
    sim.publish(_world())
    assert all(isinstance(b, AgentBus) for b in buses)
    agents = [OnboardAgent(i, SC, autopilot=None, bus=buses[i], lockstep=True)  # type: ignore[arg-type]
              for i in range(N)]
    assert agents[0].budget == WaitBudget.for_planner(SC.planner, lockstep=True)
    for a in agents:
        a.budget.timeout_s = budget_s or a.budget.timeout_s
    for k, (pos, vel) in enumerate(flown):
        threads = [threading.Thread(target=a.control_update,
                                    args=(k, k * SC.planner.ts_s, pos[i].copy(), vel[i].copy()))
                   for i, a in enumerate(agents)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=60.0)
        assert not any(t.is_alive() for t in threads)
    for b in (*buses, ground, sim):
        b.close()
    return got


def test_over_a_lossy_radio_no_wait_runs_into_the_timeout(reference: Swarm) -> None:
    """30 % loss at every receiver (the link filter knows what it dropped): every wait ends
    once what can come has come, far below the (here 20 s) last-resort timeout, stand-ins
    are used, and the same losses give the same flight."""
    radio = dataclasses.replace(SC.radio, loss_probability=0.3)

    def link(i: int) -> LinkFilter:
        return LinkFilter(i, radio, seed=7, lockstep=True, iterations=SC.planner.admm_iterations)

    runs = [_fly_over_buses(reference.flown, link, budget_s=20.0) for _ in range(2)]
    for got in runs:
        assert len(got) == N * len(reference.flown)
        assert max(t.waiting_ms for t in got) < 5000.0
    stale = [r for t in runs[0] for rounds in t.inputs.xs for r in rounds if r[1] < t.step]
    assert stale  # older x stood in for lost ones
    a, b = (sorted(r, key=lambda t: (t.step, t.sender)) for r in runs)
    for ta, tb in zip(a, b, strict=True):
        assert ta.inputs == tb.inputs
        np.testing.assert_array_equal(ta.plan_m, tb.plan_m)


def test_the_onboard_driver_runs_the_same_updates_over_swarm_buses(reference: Swarm) -> None:
    """Three OnboardAgents on SwarmBuses of one in-process transport, each update in its own
    thread (the waits block until the peers' messages came): the telemetry is the lockstep
    reference's, bit for bit."""
    got = _fly_over_buses(reference.flown)
    assert len(got) == N * len(reference.flown)
    for tel in got:
        ref = reference.telemetry[tel.step][tel.sender]
        np.testing.assert_array_equal(tel.plan_m, ref.plan_m)
        assert tel.inputs == ref.inputs and tel.neighbours == ref.neighbours
        assert tel.update_ms >= tel.prediction_ms + tel.coordination_ms > 0.0
        assert tel.counters["sent"] > 0


def test_a_vehicle_its_autopilot_took_over_is_avoided_as_lost_and_left_out() -> None:
    """Vehicle 2's autopilot leaves offboard in flight (a failsafe): its state says so, and the
    others stop counting it in the formation and the group (it no longer flies its plans and
    would hold them where it stopped) while still keeping clear of it; when it takes setpoints
    again it is back. Replay reproduces the updates of a vehicle that saw it."""
    sw = Swarm()
    sw.run(2)
    sw.cores[2].control_changed(False)
    sw.update(2)
    assert sw.states[2][2].health & wire.HEALTH_NOT_IN_CONTROL
    sw.update(3)
    for me in (0, 1):
        core = sw.cores[me]
        assert 2 in core.out_of_control and 2 in core.lost_agents
        assert 2 not in sw.telemetry[3][me].neighbours
        assert 2 not in sw.reports[3][me].visible
        assert 2 in sw.telemetry[3][me].inputs.alive  # recorded as the driver said
        _assert_plan_ok(SC, sw.telemetry[3][me], core)
    sw.cores[2].control_changed(True)
    sw.run_from(4, 6)
    assert 2 not in sw.cores[0].out_of_control and 2 not in sw.cores[0].lost_agents
    assert 2 in sw.telemetry[5][0].neighbours
    assert verify(SC, _recording(sw, 0), tol=0.0) == (5, None)


def test_a_land_the_vehicle_handed_over_itself_is_not_a_loss_of_control() -> None:
    """Command ``land`` hands the vehicle to the autopilot's land mode, which also leaves
    offboard: that is the vehicle's own doing, so it does not tell the others it was taken
    over (they would drop it from the formation while it descends where it holds)."""
    core = AgentCore(0, SC)
    core.handed_to_land()
    core.control_changed(False)
    assert not core.health & wire.HEALTH_NOT_IN_CONTROL
    flying = AgentCore(1, SC)
    flying.control_changed(False)
    assert flying.health & wire.HEALTH_NOT_IN_CONTROL


class _StreamingAutopilot:
    """An autopilot whose LOCAL_POSITION_NED stream is always ready (its clock advances 20 ms a
    position); it records which thread answered each position with a setpoint."""

    lost = False
    in_control = True

    def __init__(self, pos_m: np.ndarray) -> None:
        self.counters = {"setpoint_gap_max_ms": 0, "setpoint_gaps_long": 0}
        self.pos_m = np.asarray(pos_m, dtype=float)
        self.t_ms = 1000
        self.answers: list[str] = []  # the name of the thread of each setpoint
        self.cv = threading.Condition()

    def connect(self, timeout_s: float):
        return SimpleNamespace(flavour="px4", system_id=1)

    def request_rates(self, position_hz: float = 50.0) -> None:
        pass

    def start_control(self, timeout_s: float) -> None:
        pass

    def next_position(self, timeout_s: float):
        self.t_ms += 20
        return SimpleNamespace(time_boot_ms=self.t_ms, time_s=self.t_ms / 1e3,
                               pos_m=self.pos_m.copy(), vel_mps=np.zeros(2))

    def send_velocity(self, vel_mps: np.ndarray, *, time_boot_ms: int) -> np.ndarray:
        assert np.all(np.isfinite(vel_mps))
        with self.cv:
            self.answers.append(threading.current_thread().name)
            self.cv.notify_all()
        return vel_mps

    def send_heartbeat_if_due(self) -> None:
        pass

    def hold(self) -> bool:
        return True

    def land(self) -> bool:
        return True


class _BusThatWaitsForTheStream(SwarmBus):
    """A bus whose wait for the states of a step ends only once the autopilot's stream has been
    answered from another thread during that wait (bounded): an update that would pause the
    setpoint stream waits out its bound instead."""

    def __init__(self, *args, autopilot: _StreamingAutopilot, stop: threading.Event,
                 updates: int, **kw) -> None:
        super().__init__(*args, **kw)
        self.autopilot, self.stop, self.updates = autopilot, stop, updates
        self.kept: list[bool] = []

    def wait_states(self, step, peers, timeout_s):
        ap = self.autopilot
        with ap.cv:
            before = len(ap.answers)
            self.kept.append(ap.cv.wait_for(
                lambda: "setpoint-keeper" in ap.answers[before:], timeout=5.0))
        if len(self.kept) >= self.updates:
            self.stop.set()
        return super().wait_states(step, peers, timeout_s)


def test_in_real_time_the_setpoint_stream_goes_on_while_an_update_runs() -> None:
    """In real time an update may take longer than the autopilot's offboard timeout (PX4 drops
    to a failsafe after 0.5 s without a setpoint): while it runs, the keeper thread answers the
    positions; between updates the loop does. In lockstep nothing answers during an update."""
    sc = load_scenario("tower", count=1)
    ap = _StreamingAutopilot(np.array(sc.start_positions()[0], dtype=float))
    stop = threading.Event()
    bus = _BusThatWaitsForTheStream(ReplayTransport(samples=[]), sc.swarm_id, 0,
                                    autopilot=ap, stop=stop, updates=3)
    agent = OnboardAgent(0, sc, autopilot=ap, bus=bus, lockstep=False, stop_event=stop)
    assert agent.run(connect_timeout_s=0.5) == 0
    assert bus.kept == [True, True, True]
    assert agent.keeper is not None and agent.keeper.sent >= 3
    assert "MainThread" in ap.answers  # between updates, the loop itself
    assert OnboardAgent(0, sc, autopilot=ap, bus=bus, lockstep=True).keeper is None


class _BusThatOverruns(SwarmBus):
    """A bus whose wait for the states of a step lasts until the setpoint keeper has answered
    ``polls`` positions (each 20 ms of autopilot time), so that every update runs past the start
    of the next control period; it records each wait's step and the telemetry published."""

    def __init__(self, *args, autopilot: _StreamingAutopilot, stop: threading.Event,
                 updates: int, polls: int, **kw) -> None:
        super().__init__(*args, **kw)
        self.autopilot, self.stop, self.updates, self.polls = autopilot, stop, updates, polls
        self.steps: list[int] = []
        self.telemetry: list[wire.Telemetry] = []

    def wait_states(self, step, peers, timeout_s):
        self.steps.append(step)
        ap = self.autopilot
        with ap.cv:
            before = len(ap.answers)
            ap.cv.wait_for(lambda: ap.answers[before:].count("setpoint-keeper") >= self.polls,
                           timeout=5.0)
        if len(self.steps) >= self.updates:
            self.stop.set()
        return super().wait_states(step, peers, 0.0)

    def publish(self, msg, **kw) -> None:
        if isinstance(msg, wire.Telemetry):
            self.telemetry.append(msg)
        super().publish(msg, **kw)


def _overrunning(autopilot_cls, *, updates: int, polls: int):
    """A one-vehicle ``tower`` agent in real time whose every update lasts ``polls`` positions
    answered by the keeper, stopping after ``updates`` updates: (autopilot, bus, agent)."""
    sc = load_scenario("tower", count=1)
    ap = autopilot_cls(np.array(sc.start_positions()[0], dtype=float))
    stop = threading.Event()
    bus = _BusThatOverruns(ReplayTransport(samples=[]), sc.swarm_id, 0,
                           autopilot=ap, stop=stop, updates=updates, polls=polls)
    return ap, bus, OnboardAgent(0, sc, autopilot=ap, bus=bus, lockstep=False, stop_event=stop)


def test_in_real_time_an_update_past_its_period_counts_the_skipped_steps(caplog) -> None:
    """An update that runs past the next period's start (a computer too slow for the mission in
    real time) makes the loop skip control steps: they are counted, warned about and reported in
    the telemetry."""
    _ap, bus, agent = _overrunning(_StreamingAutopilot, updates=6, polls=12)
    with caplog.at_level(logging.WARNING, logger="onboard.agent"):
        assert agent.run(connect_timeout_s=0.5) == 0
    steps = bus.steps
    assert len(steps) == 6 and steps == sorted(set(steps))
    skipped = steps[-1] - steps[0] + 1 - len(steps)
    assert skipped >= 5  # each update ran 240 ms or more of autopilot time: one skip at least
    assert agent.steps_skipped == skipped
    # the skips before an update are in its telemetry; the run stopped after the last update
    assert bus.telemetry[-1].counters["steps_skipped"] == agent.steps_skipped
    warned = [r.getMessage() for r in caplog.records if "control steps skipped" in r.getMessage()]
    assert warned and len(warned) < agent.steps_skipped  # at 1, 2, 4, ... skipped steps


class _StampingAutopilot(_StreamingAutopilot):
    """Also records the position stamp (``time_boot_ms``) each setpoint answers, with its
    thread."""

    def __init__(self, pos_m: np.ndarray) -> None:
        super().__init__(pos_m)
        self.stamps: list[tuple[str, int]] = []

    def send_velocity(self, vel_mps: np.ndarray, *, time_boot_ms: int) -> np.ndarray:
        self.stamps.append((threading.current_thread().name, int(time_boot_ms)))
        return super().send_velocity(vel_mps, time_boot_ms=time_boot_ms)


def test_in_real_time_the_answer_after_an_update_is_to_the_newest_position() -> None:
    """An update that ran while the keeper answered newer positions ends with a setpoint to the
    newest of them (with the new plan), not to the position the update began with: that one is
    as old as the update (on a loaded machine 200-400 ms, which once made one setpoint in ten
    answer a position over 100 ms old)."""
    ap, _bus, agent = _overrunning(_StampingAutopilot, updates=4, polls=3)
    assert agent.run(connect_timeout_s=0.5) == 0
    flying = [(who, ms) for who, ms in ap.stamps if ms > 0]
    after = [i for i in range(1, len(flying))
             if flying[i][0] == "MainThread" and flying[i - 1][0] == "setpoint-keeper"]
    assert len(after) >= 3  # the loop's first answer after each kept update
    for i in after:
        assert flying[i][1] == flying[i - 1][1]  # the keeper's newest position, answered again
    stamps = [ms for _, ms in flying]
    assert stamps == sorted(stamps)  # never a setpoint to a position older than one answered


class _BusWhosePeerGoesDuringTheWait(SwarmBus):
    """A bus on which vehicle 1's liveliness token is withdrawn while vehicle 0 waits for the
    states of its first update (a peer killed, or its link cut, after the step began)."""

    def __init__(self, *args, token, stop: threading.Event, **kw) -> None:
        super().__init__(*args, **kw)
        self.token, self.stop = token, stop
        self.peers_waited: list[set[int]] = []
        self.telemetry: list[wire.Telemetry] = []

    def wait_states(self, step, peers, timeout_s):
        self.peers_waited.append(set(peers))
        if self.token is not None:
            self.token.close()
            self.token = None
        return super().wait_states(step, peers, 0.0)

    def publish(self, msg, **kw) -> None:
        if isinstance(msg, wire.Telemetry):
            self.telemetry.append(msg)
            self.stop.set()
        super().publish(msg, **kw)


def test_a_peer_gone_during_the_wait_for_states_is_gone_for_the_update() -> None:
    """Vehicle 1 was alive when vehicle 0's update began and its token went during the wait for
    the states: the update treats it as gone (as if it had gone before the step), so where in
    the wait a loss is seen does not change a lockstep flight."""
    sc = load_scenario("tower", count=2)
    shared = ReplayTransport(samples=[])
    token = shared.declare_liveliness(wire.key_alive(sc.swarm_id, 1))
    ap = _StreamingAutopilot(np.array(sc.start_positions()[0], dtype=float))
    stop = threading.Event()
    bus = _BusWhosePeerGoesDuringTheWait(shared, sc.swarm_id, 0, token=token, stop=stop)
    agent = OnboardAgent(0, sc, autopilot=ap, bus=bus, lockstep=True, stop_event=stop)
    assert agent.run(connect_timeout_s=0.5) == 0
    assert bus.peers_waited[0] == {1}  # alive when the update began
    assert bus.telemetry and bus.telemetry[0].inputs.alive == ()  # gone for the update
