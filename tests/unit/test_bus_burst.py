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


def test_a_peer_gone_while_its_fellow_is_queued_ends_the_wait_at_once() -> None:
    """Two missing; the first one's state is queued (one of two: no drain), then the other
    peer's process goes. The count falls to one outside any drain: the queued state must be
    handled then, not at the deadline."""
    me, peers = _setup()
    timer = _later(0.05, (peers[1], _state(1, 4)))
    gone = threading.Timer(0.15, me._on_alive, args=(wire.key_alive("s", 2), False))
    gone.start()
    t0 = time.monotonic()
    got, missed = me.wait_states(4, {1, 2}, 10.0)
    assert set(got) == {1} and missed == {2}
    assert time.monotonic() - t0 < 2.0
    timer.join()
    gone.join()


def test_a_message_queued_as_a_drain_ends_is_handled_by_that_drain() -> None:
    """The race of a message queued after a drain's last batch but before the counts are taken
    again: it saw the old count (two) and started nothing. The drain's own recount must hand it
    on; the wait would otherwise sleep to its deadline."""
    me, peers = _setup()
    sneaked = threading.Event()
    real_set_need = me._set_need

    def set_need(token, need, *, done=False):  # the drain's recount: sneak one in first
        if token is None and not sneaked.is_set():
            sneaked.set()
            peers[2].publish(_x(2, 6, 0))  # queued, with the old count of two: no drain
            assert me._inbox, "the message should wait in the queue"
        return real_set_need(token, need, done=done)

    me._set_need = set_need  # type: ignore[method-assign]
    timer = _later(0.05, (peers[1], _x(1, 6, 0)), (peers[3], _duals(3, 6, 0)))
    t0 = time.monotonic()
    got, missed = me.wait_admm_x(6, 0, {1, 2}, 10.0)
    assert sneaked.is_set()
    assert set(got) == {1, 2} and not missed
    assert time.monotonic() - t0 < 2.0
    timer.join()
