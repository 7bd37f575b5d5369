"""SwarmBus burst handling (planner.burst_receive): the transport's threads only queue states and
ADMM messages; a wait handles them in one burst once all it misses may be in. The waits must
end as they do without it: at once when the last message comes, at the deadline with what came."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from onboard import wire
from onboard.recording import ReplayTransport
from onboard.transport.bus import SwarmBus

pytestmark = pytest.mark.unit


def _x(i: int, step: int, it: int) -> wire.AdmmX:
    return wire.AdmmX(i, 0.0, step, it, np.full((3, 2), float(i)))


def _duals(i: int, step: int, it: int) -> wire.AdmmDuals:
    e = wire.AdmmDual(i, 0, 0.2 * step, step, it, np.zeros((2, 2)), np.zeros((2, 2)))
    return wire.AdmmDuals(i, 0.2 * step, step, it, (e,))


def _state(i: int, step: int) -> wire.AgentState:
    return wire.AgentState(i, 0.2 * step, np.array([float(step), 0.0]), np.zeros(2), "flying",
                           step=step)


def _setup() -> tuple[SwarmBus, dict[int, SwarmBus]]:
    t = ReplayTransport(samples=[])
    me = SwarmBus(t, "s", 0, burst=True)
    me.start()
    peers = {j: SwarmBus(t, "s", j, subscribe_admm=False) for j in (1, 2, 3, 4)}
    return me, peers


def _later(delay_s: float, *msgs: tuple[SwarmBus, object]) -> threading.Timer:
    timer = threading.Timer(delay_s, lambda: [b.publish(m) for b, m in msgs])
    timer.start()
    return timer


def test_messages_before_a_wait_are_queued_and_handled_by_it() -> None:
    me, peers = _setup()
    for j in (1, 2, 3):
        peers[j].publish(_state(j, 4))
    assert me.counters["received"] == 0  # queued: no wait in progress
    t0 = time.monotonic()
    got, missed = me.wait_states(4, {1, 2, 3}, 5.0)
    assert set(got) == {1, 2, 3} and not missed and time.monotonic() - t0 < 0.5
    assert me.counters["received"] == 3


def test_the_last_missing_message_ends_the_wait_at_once() -> None:
    me, peers = _setup()
    peers[1].publish(_x(1, 7, 0))
    timer = _later(0.05, (peers[2], _x(2, 7, 0)))
    t0 = time.monotonic()
    got, missed = me.wait_admm_x(7, 0, {1, 2}, 5.0)
    assert set(got) == {1, 2} and not missed and time.monotonic() - t0 < 1.0
    timer.join()


def test_a_drain_of_other_messages_lowers_what_the_next_one_waits_for() -> None:
    """Three missing; one of them comes with two messages of another kind (a drain of three),
    then the last two: the wait must not hold out for a third message that is not missing."""
    me, peers = _setup()
    first = _later(0.05, (peers[1], _x(1, 5, 0)), (peers[3], _duals(3, 5, 0)),
                   (peers[4], _duals(4, 5, 0)))
    last = _later(0.3, (peers[2], _x(2, 5, 0)), (peers[3], _x(3, 5, 0)))
    t0 = time.monotonic()
    got, missed = me.wait_admm_x(5, 0, {1, 2, 3}, 10.0)
    assert set(got) == {1, 2, 3} and not missed
    assert time.monotonic() - t0 < 2.0
    first.join()
    last.join()
    duals, _ = me.wait_admm_duals(5, 0, {3, 4}, 0.1)  # the other kind was handled on the way
    assert set(duals) == {3, 4}


def test_at_the_deadline_the_wait_takes_what_came() -> None:
    me, peers = _setup()
    peers[1].publish(_x(1, 3, 0))  # one of two: not enough for a drain
    t0 = time.monotonic()
    got, missed = me.wait_admm_x(3, 0, {1, 2}, 0.2)
    assert set(got) == {1} and missed == {2}
    assert 0.2 <= time.monotonic() - t0 < 1.0


def test_a_callers_predicate_sees_every_message_at_once() -> None:
    me, peers = _setup()
    seen: list[int] = []
    me.on(wire.AgentState, lambda m: seen.append(m.sender))
    timer = _later(0.05, (peers[2], _state(2, 1)))
    assert me.wait_for(lambda: 2 in seen, 5.0)
    timer.join()


def test_world_and_assignments_are_not_queued_and_close_drops_the_queue() -> None:
    me, peers = _setup()
    world = wire.WorldMsg(wire.SIM_ID, 1.0, np.zeros(2), np.ones(2), ())
    SwarmBus(me.transport, "s", wire.SIM_ID, subscribe_admm=False).publish(world)
    assert me.latest_world() is not None  # at once, no wait needed
    peers[1].publish(_state(1, 2))
    me.close()
    assert me.counters["received"] == 1  # the world; the queued state went with the bus
