"""Radio-aware addressing: in a simulation with the radio emulation on, a vehicle leaves out of
an ADMM message's key every vehicle whose link the emulation certainly cuts at that control
step (out of range, or behind a radio-blocking tower, on both vehicles' positions of the step).
Both ends of the link reach the same verdict, so the one left out counts the message as not
coming instead of waiting for it, and it receives nothing it would have dropped unread."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest

from onboard import wire
from onboard.recording import ReplayTransport
from onboard.transport.bus import SwarmBus
from onboard.transport.linkfilter import LinkFilter
from tests.unit.test_linkfilter import _clear_of_boundaries, oracle, tower_world

pytestmark = pytest.mark.unit

STEP = 3
T_S = 0.2 * STEP
# the tower of the `tower` scenario stands at (14, 0); vehicle 0 sits before it
POSITIONS = {
    0: (10.0, 0.0),
    1: (10.0, 5.0),  # in sight and in range of 0
    2: (18.0, 0.0),  # behind the tower from 0
    3: (-60.0, 0.0),  # beyond the radio's range of 0
}


class Keys:
    """The in-process transport, noting the key of every publish."""

    def __init__(self, inner: ReplayTransport) -> None:
        self.inner = inner
        self.keys: list[str] = []

    def publish(self, key: str, payload: bytes) -> None:
        self.keys.append(key)
        self.inner.publish(key, payload)

    def __getattr__(self, name: str):  # subscribe, liveliness, close: the inner transport's
        return getattr(self.inner, name)


def _state(i: int, step: int = STEP) -> wire.AgentState:
    return wire.AgentState(i, 0.2 * step, np.array(POSITIONS[i]), np.zeros(2), "flying",
                           step=step)


def _x(i: int, to: tuple[int, ...] = ()) -> wire.AdmmX:
    return wire.AdmmX(i, T_S, STEP, 0, np.tile(POSITIONS[i], (3, 1)), recipients=to)


def _duals(i: int, to: tuple[int, ...]) -> wire.AdmmDuals:
    entries = tuple(wire.AdmmDual(i, j, T_S, STEP, 1, np.zeros((3, 2)), np.zeros((3, 2)))
                    for j in to)
    return wire.AdmmDuals(i, T_S, STEP, 1, entries, recipients=to)


def _swarm(ids: tuple[int, ...], *, fleet_size: int | None = 4) -> tuple[Keys, dict[int, SwarmBus]]:
    """Vehicles ``ids`` on one in-process transport, the tower's world known, each having
    published its state of STEP (so each knows every position of the step)."""
    world, radio = tower_world()
    radio = dataclasses.replace(radio, loss_probability=0.0, latency_s=0.0)
    shared = ReplayTransport(samples=[])
    keys = Keys(shared)
    buses = {}
    for i in ids:
        link = LinkFilter(i, radio, seed=0, lockstep=True)
        buses[i] = SwarmBus(keys, "tower", i, link=link, seq_start=1000 * (i + 1),  # type: ignore[arg-type]
                            fleet_size=fleet_size)
        buses[i].start()
    shared.publish(wire.key_world("tower"), wire.encode(world, seq=1))
    for i in ids:
        buses[i].publish(_state(i))
    keys.keys.clear()
    return keys, buses


def test_an_x_to_every_vehicle_goes_to_those_the_radio_reaches() -> None:
    keys, buses = _swarm((0, 1, 2, 3))
    buses[0].publish(_x(0))
    assert keys.keys == ["swarm/tower/agent/0/admm/x/to/_1_"]
    # the message itself is unchanged: the one vehicle in reach stores it as sent
    got, missed = buses[1].wait_admm_x(STEP, 0, {0}, 1.0)
    assert not missed and got[0].recipients == ()


def test_addressed_duals_leave_out_the_cut_off_and_none_left_goes_to_the_sender() -> None:
    keys, buses = _swarm((0, 1, 2, 3))
    buses[0].publish(_duals(0, (1, 2, 3)))
    buses[0].publish(_duals(0, (2, 3)))
    assert keys.keys == ["swarm/tower/agent/0/admm/duals/to/_1_",
                         "swarm/tower/agent/0/admm/duals/to/_0_"]


def test_the_ones_left_out_count_the_message_as_not_coming() -> None:
    _keys, buses = _swarm((0, 1, 2, 3))
    before = {j: buses[j].counters_flat()["received"] for j in buses}
    buses[0].publish(_x(0))
    buses[0].publish(_duals(0, (1, 2, 3)))
    t0 = time.monotonic()
    for j in (2, 3):  # behind the tower, out of range: no wait runs into its deadline
        got, missed = buses[j].wait_admm_x(STEP, 0, {0}, 30.0)
        assert missed == {0} and got == {}
        got, missed = buses[j].wait_admm_duals(STEP, 1, {0}, 30.0)
        assert missed == {0} and got == {}
        assert buses[j].counters_flat()["received"] == before[j]  # nothing reached it
    assert time.monotonic() - t0 < 10.0  # four waits of 30 s each: ended by the verdict
    got, missed = buses[1].wait_admm_duals(STEP, 1, {0}, 1.0)
    assert not missed and set(got) == {0}
    assert buses[1].counters_flat()["received"] == before[1] + 2


def test_without_the_positions_of_the_step_everyone_is_addressed() -> None:
    keys, buses = _swarm((0, 1, 2, 3))
    later = dataclasses.replace(_x(0), step=STEP + 1, t_s=T_S + 0.2)  # no state of STEP + 1
    buses[0].publish(later)
    assert keys.keys == ["swarm/tower/agent/0/admm/x"]
    # and a receiver waits for what it cannot judge yet
    assert buses[3].wait_admm_x(STEP + 1, 0, {0}, 0.05)[1] == {0}


def test_without_a_fleet_size_nothing_is_narrowed() -> None:
    keys, buses = _swarm((0, 1, 2, 3), fleet_size=None)
    buses[0].publish(_x(0))
    buses[0].publish(_duals(0, (1, 2, 3)))
    assert keys.keys == ["swarm/tower/agent/0/admm/x", "swarm/tower/agent/0/admm/duals/to/_1_2_3_"]


def test_both_ends_of_a_link_find_it_cut_alike() -> None:
    """On random positions around the tower (and at the radio's range), the sender's and the
    receiver's verdicts agree with each other and with an independent geometry."""
    world, radio = tower_world()
    radio = dataclasses.replace(radio, loss_probability=0.0)
    blockers = [o for o in world.obstacles if o.blocks_radio]
    rng = np.random.default_rng(5)
    counts = {"range": 0, "blocked": 0, None: 0}
    a, b = LinkFilter(2, radio, seed=0), LinkFilter(7, radio, seed=0)
    for f in (a, b):
        f.update_world(world)
    for step in range(300):
        pa = rng.uniform([-8, -15], [40, 15])
        if step % 3 == 0:  # at the range's edge
            ang = rng.uniform(0, 2 * np.pi)
            pb = pa + radio.range_m * np.array([np.cos(ang), np.sin(ang)]) * (1 + 1e-12 * (step % 2))
        else:
            pb = rng.uniform([-8, -15], [40, 15])
        t_s = 0.2 * step
        a.record_own_state(step, pa, t_s)
        b.record_state(2, step, pa, t_s)
        b.record_own_state(step, pb, t_s)
        a.record_state(7, step, pb, t_s)
        out, into = a.cut(7, step, outbound=True), b.cut(2, step, outbound=False)
        assert out == into == b.cut(2, step, outbound=True) == a.cut(7, step, outbound=False)
        assert out == (b.judge(2, t_s, step) is not None) == (a.judge(7, t_s, step) is not None)
        verdict = a.judge(7, t_s, step)
        if step % 3 and _clear_of_boundaries(pa, pb, blockers, t_s):  # no edge case: the oracle
            assert verdict == oracle(pa, pb, blockers, radio.range_m, t_s)
        counts[verdict] += 1
    assert counts["range"] > 30 and counts["blocked"] > 5 and counts[None] > 30
    assert not a.cut(7, 999, outbound=True)  # nothing known of that step
