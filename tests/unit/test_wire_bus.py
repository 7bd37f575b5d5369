"""SwarmBus semantics on an in-process transport: waits, buffers, assignments, callbacks."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from onboard import wire
from onboard.recording import ReplayTransport
from onboard.transport import bus as bus_mod
from onboard.transport.bus import SwarmBus

pytestmark = pytest.mark.unit


def x(i: int, step: int, it: int) -> wire.AdmmX:
    return wire.AdmmX(i, 0.0, step, it, np.full((3, 2), float(i)))


def duals(i: int, step: int, it: int, receivers: tuple[int, ...] = (0, 9)) -> wire.AdmmDuals:
    """i's duals bundle of (step, it) with an entry for each of ``receivers``."""
    entries = tuple(
        wire.AdmmDual(i, j, 0.2 * step, step, it, np.full((2, 2), float(j)), np.zeros((2, 2)))
        for j in receivers
    )
    return wire.AdmmDuals(i, 0.2 * step, step, it, entries)


def state(i: int, step: int, t_s: float | None = None) -> wire.AgentState:
    """Vehicle ``i``'s state of ``step``, with its group report of the step before (if any)."""
    t = 0.2 * step if t_s is None else t_s
    report = (wire.GroupReport(i, t - 0.2, step - 1, (), (0,), (0, i), 0, 0) if step > 0
              else None)
    return wire.AgentState(i, t, np.array([float(step), 0.0]), np.zeros(2), "flying", step=step,
                           report=report)


def setup(self_id: int = 0) -> tuple[ReplayTransport, SwarmBus, dict[int, SwarmBus]]:
    t = ReplayTransport(samples=[])
    me = SwarmBus(t, "s", self_id)
    me.start()
    peers = {j: SwarmBus(t, "s", j, subscribe_admm=False) for j in (1, 2, 3)}
    return t, me, peers


def test_wait_admm_x_returns_what_came_and_who_missed_by_the_deadline() -> None:
    _, me, peers = setup()
    peers[1].publish(x(1, 5, 0))
    peers[2].publish(x(2, 5, 1))  # other iteration
    t0 = time.monotonic()
    got, missed = me.wait_admm_x(5, 0, {1, 2, 3}, 0.2)
    waited = time.monotonic() - t0
    assert set(got) == {1} and missed == {2, 3}
    assert 0.2 <= waited < 0.5
    assert np.array_equal(got[1].positions_m, np.full((3, 2), 1.0))


def test_wait_wakes_as_soon_as_the_last_peer_arrives() -> None:
    _, me, peers = setup()
    peers[1].publish(x(1, 7, 0))
    timer = threading.Timer(0.05, lambda: peers[2].publish(x(2, 7, 0)))
    timer.start()
    t0 = time.monotonic()
    got, missed = me.wait_admm_x(7, 0, {1, 2}, 5.0)
    assert set(got) == {1, 2} and not missed
    assert time.monotonic() - t0 < 1.0
    timer.join()


def test_a_wait_ends_when_a_peer_process_goes() -> None:
    """A peer whose liveliness token is withdrawn (its process died) is not waited for: every
    wait of the update would otherwise run to its timeout and stall a lockstep simulation."""
    t, me, _ = setup()
    gone = SwarmBus(t, "s", 3, subscribe_admm=False)
    gone.start()  # declares alive/3
    assert 3 in me.alive()
    peers = {j: SwarmBus(t, "s", j, subscribe_admm=False) for j in (1,)}
    peers[1].publish(x(1, 4, 0))
    timer = threading.Timer(0.05, gone.close)
    timer.start()
    t0 = time.monotonic()
    got, missed = me.wait_admm_x(4, 0, {1, 3}, 5.0)
    assert set(got) == {1} and missed == {3}
    assert time.monotonic() - t0 < 1.0
    timer.join()
    # later waits do not hold out for it either, until it is alive again
    t0 = time.monotonic()
    states, missed = me.wait_states(5, {3}, 5.0)
    assert not states and missed == {3} and time.monotonic() - t0 < 0.5
    # a peer that never had a token is still waited for (until its message or the deadline)
    t0 = time.monotonic()
    _got, missed = me.wait_admm_x(4, 0, {2}, 0.2)
    assert missed == {2} and time.monotonic() - t0 >= 0.2


def test_duals_bundles_of_every_vehicle_and_buffers_stay_bounded() -> None:
    _t, me, peers = setup()
    for step in range(50):
        for j, b in peers.items():
            b.publish(duals(j, step, 0, (0, 9) if j != 3 else (9,)))  # 3 has no dual for 0
            b.publish(x(j, step, 0))
    assert len(me._dual) <= bus_mod.KEEP_STEPS + 1
    assert len(me._x) <= bus_mod.KEEP_STEPS + 1
    got, missed = me.wait_admm_duals(49, 0, {1, 2, 3}, 0.0)
    assert set(got) == {1, 2, 3} and not missed  # 3's bundle came, even without an entry for 0
    assert all(isinstance(m, wire.AdmmDuals) and (m.step, m.iteration) == (49, 0)
               for m in got.values())
    mine = {j: m.for_receiver(0) for j, m in got.items()}
    assert mine[3] is None
    assert all(mine[j] is not None and mine[j].receiver == 0 and mine[j].sender == j
               for j in (1, 2))
    assert me.wait_admm_duals(10, 0, {1}, 0.0) == ({}, {1})  # pruned long ago: no stand-in
    # a hostile peer claiming far-future steps cannot grow the buffers without bound
    for k in range(200):
        peers[1].publish(x(1, 10_000 + 7 * k, k % 3))
    assert len(me._x) <= bus_mod.MAX_BUFFERED_ROUNDS


def test_wait_states_and_group_reports_by_step() -> None:
    _, me, peers = setup()
    peers[1].publish(wire.AgentState(1, 0.0, np.zeros(2), np.zeros(2), "flying", step=3))
    peers[2].publish(wire.AgentState(2, 0.0, np.zeros(2), np.zeros(2), "flying", step=2))
    got, missed = me.wait_states(3, {1, 2}, 0.05)
    assert set(got) == {1, 2} and missed == {2}  # 2's state of step 2 stands in for step 3's
    assert got[1].step == 3 and got[2].step == 2
    # a vehicle takes a group report from the sender's next state (its callbacks are for the
    # reports sent alone, which a vehicle does not subscribe to)
    reports: list[wire.GroupReport] = []
    me.on(wire.GroupReport, reports.append)
    r = wire.GroupReport(2, 0.0, 4, (), (0,), (0, 2), 0, 0)
    peers[2].publish(wire.AgentState(2, 0.2, np.zeros(2), np.zeros(2), "flying", step=5,
                                     report=r))
    got, missed = me.wait_group_reports(4, {2, 3}, 0.05)
    assert set(got) == {2} and missed == {3} and (got[2].step, got[2].members) == (4, (0, 2))
    assert me.latest_states()[2].report is got[2] and not reports
    peers[3].publish(wire.GroupReport(3, 0.0, 4, (), (0,), (0, 3), 0, 0))
    assert 3 not in me.latest_group_reports() and not reports


def _rounds(got: dict) -> dict[int, tuple[int, int]]:
    return {j: (m.step, m.iteration) for j, m in got.items()}


@pytest.mark.parametrize("kind", ["x", "duals"])
def test_a_missed_peer_is_given_its_newest_older_round_and_listed_in_missed(kind: str) -> None:
    """A peer whose message of the asked round did not come by the deadline is given, in
    ``got``, its newest message of an earlier round that the buffers still hold (standing in
    for a late or lost one), and is listed in ``missed`` all the same."""
    make, wait, cls = ((x, SwarmBus.wait_admm_x, wire.AdmmX) if kind == "x"
                       else (duals, SwarmBus.wait_admm_duals, wire.AdmmDuals))
    _, me, peers = setup()
    peers[1].publish(make(1, 5, 1))
    for step, it in ((4, 0), (4, 1), (5, 0)):  # 2's (5, 1) is late
        peers[2].publish(make(2, step, it))
    peers[3].publish(make(3, 6, 0))  # only a newer round: nothing stands in for (5, 1)
    t0 = time.monotonic()
    got, missed = wait(me, 5, 1, {1, 2, 3}, 0.1)
    assert time.monotonic() - t0 >= 0.1  # a stand-in does not end the wait early
    assert missed == {2, 3}
    assert _rounds(got) == {1: (5, 1), 2: (5, 0)}
    assert all(isinstance(m, cls) and m.sender == j for j, m in got.items())
    peers[2].publish(make(2, 5, 1))  # the late one comes: fresh, not missed
    got, missed = wait(me, 5, 1, {2}, 0.0)
    assert not missed and _rounds(got) == {2: (5, 1)}
    got, missed = wait(me, 7, 0, {1, 3}, 0.0)  # a round nobody sent yet
    assert missed == {1, 3} and _rounds(got) == {1: (5, 1), 3: (6, 0)}
    # only rounds still buffered (KEEP_STEPS behind the newest step seen) stand in
    peers[3].publish(make(3, 6 + bus_mod.KEEP_STEPS, 0))
    got, missed = wait(me, 7, 0, {1, 2, 3}, 0.0)
    assert missed == {1, 2, 3} and _rounds(got) == {3: (6, 0)}


def test_a_missed_peer_is_given_its_newest_older_state_and_report() -> None:
    _, me, peers = setup()
    peers[1].publish(state(1, 5))
    peers[2].publish(state(2, 3))
    peers[2].publish(state(2, 4))  # 2's state of step 5 is late
    t0 = time.monotonic()
    got, missed = me.wait_states(5, {1, 2, 3}, 0.1)
    assert time.monotonic() - t0 >= 0.1  # a stand-in does not end the wait early
    assert missed == {2, 3}  # 3 has sent nothing: not in got
    assert {j: m.step for j, m in got.items()} == {1: 5, 2: 4}
    got, missed = me.wait_states(4, {1, 2}, 0.0)  # a newer state is fresh for an older step
    assert not missed and {j: m.step for j, m in got.items()} == {1: 5, 2: 4}
    assert {j: m.report.step for j, m in got.items()} == {1: 4, 2: 3}  # the reports they carry
    got, missed = me.wait_group_reports(4, {2}, 0.0)
    assert missed == {2} and got[2].step == 3


def _telemetry(i: int, step: int) -> wire.Telemetry:
    return wire.Telemetry(i, 0.2 * step, step, "flying", np.zeros(2), np.zeros(2), np.zeros((3, 2)),
                          (), 0, 0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, "solved", 0.0, False)


def test_an_older_message_delivered_late_never_replaces_a_newer_one() -> None:
    """Delayed, reordered or duplicated in transit (a new seq: past the replay guard), an
    older message must not bring back the past, or a stand-in would depend on timing."""
    _, me, peers = setup()
    peers[2].publish(state(2, 4, t_s=0.8))
    peers[2].publish(state(2, 3))  # an older step
    peers[2].publish(state(2, 4, t_s=0.7))  # the same step, earlier
    assert me.latest_states()[2].step == 4 and me.latest_states()[2].t_s == 0.8
    peers[2].publish(state(2, 4, t_s=0.9))  # the same step, later: newer
    assert me.latest_states()[2].t_s == 0.9
    got, missed = me.wait_states(5, {2}, 0.0)
    assert missed == {2} and got[2].t_s == 0.9
    for step in (6, 5):
        r = wire.GroupReport(2, 0.2 * step, step, (), (0,), (0, 2), 0, 0)
        peers[2].publish(wire.AgentState(2, 0.2 * step + 0.2, np.zeros(2), np.zeros(2),
                                         "flying", step=step + 1, report=r))
        peers[2].publish(_telemetry(2, step))
    assert me.latest_group_reports()[2].step == 6
    assert me.latest_telemetry()[2].step == 6


def test_assignments_newest_epoch_only_and_wait() -> None:
    t = ReplayTransport(samples=[])
    me = SwarmBus(t, "s", 2)
    me.start()
    gs = SwarmBus(t, "s", wire.GROUND_ID, subscribe_admm=False)

    def assign(receiver: int, epoch: int) -> wire.Assignment:
        return wire.Assignment(
            wire.GROUND_ID, 0.0, receiver, epoch, 0, (2,), np.array([epoch, 0.0]), np.zeros(2), {}
        )

    assert me.wait_assignment(1, 0.01) is None
    gs.publish(assign(2, 2))
    gs.publish(assign(2, 1))  # older epoch: ignored
    gs.publish(assign(3, 9))  # for someone else: not even subscribed
    a = me.latest_assignment()
    assert a is not None and a.epoch == 2
    assert me.wait_assignment(3, 0.01) is None
    threading.Timer(0.05, lambda: gs.publish(assign(2, 3))).start()
    a = me.wait_assignment(3, 5.0)
    assert a is not None and a.epoch == 3 and a.destination_m[0] == 3.0


def test_callbacks_that_raise_are_contained_and_liveliness_is_tracked() -> None:
    _t, me, peers = setup()
    seen: list[int] = []

    def bad(msg: object) -> None:
        raise RuntimeError("consumer bug")

    me.on(wire.AgentState, bad)
    me.on(wire.AgentState, lambda m: seen.append(m.sender))
    changes: list[tuple[object, bool]] = []
    me.on_liveliness(lambda i, alive: changes.append((i, alive)))
    peers[1].start()
    peers[1].publish(wire.AgentState(1, 0.0, np.zeros(2), np.zeros(2), "flying"))
    assert seen == [1]
    assert me.alive() == {0, 1}
    peers[1].close()
    assert me.alive() == {0}
    assert changes == [(1, True), (1, False)]
    with pytest.raises(TypeError):
        me.on(int, bad)


def test_publish_refuses_invalid_messages_and_close_wakes_waiters() -> None:
    _, me, _ = setup()
    with pytest.raises(wire.EncodeError):
        me.publish(wire.AgentState(0, 0.0, np.array([np.nan, 0.0]), np.zeros(2), "x"))
    assert me.counters["sent"] == 0
    threading.Timer(0.05, me.close).start()
    t0 = time.monotonic()
    assert me.wait_admm_x(1, 0, {1}, 10.0) == ({}, {1})
    assert time.monotonic() - t0 < 2.0


def test_counters_flat() -> None:
    t, me, _ = setup()
    t.publish(wire.key_state("s", 1), b"junk")
    flat = me.counters_flat()
    assert flat["received"] == 1 and flat["malformed.msgpack"] == 1


def test_states_between_updates_reach_the_ground_tools_and_no_vehicle() -> None:
    """A state between control updates goes on ``agent/<i>/state/between``: the ground
    station's bus takes it, a vehicle's does not (it never used one, and they were a third of
    what it received); the state of an update reaches both."""
    t = ReplayTransport(samples=[])
    vehicle = SwarmBus(t, "s", 0)
    ground = SwarmBus(t, "s", wire.GROUND_ID, subscribe_admm=False)
    sender = SwarmBus(t, "s", 1, subscribe_admm=False)
    for b in (vehicle, ground, sender):
        b.start()
    sender.publish(state(1, 4))
    sender.publish(state(1, 4, t_s=0.9), between=True)
    assert vehicle.latest_states()[1].t_s == pytest.approx(0.8)  # the update's, not the later
    assert ground.latest_states()[1].t_s == pytest.approx(0.9)
    assert vehicle.counters["received"] == 1
    assert ground.counters["received"] == 2
    # the vehicle waits for step 5 as before: a later state between updates of step 4 is not it
    sender.publish(state(1, 5))
    got, missed = vehicle.wait_states(5, {1}, 1.0)
    assert missed == set() and got[1].step == 5
