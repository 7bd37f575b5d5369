"""Addressed ADMM messages over real Zenoh sessions: delivered to their recipients only, and
not to a vehicle the emulated radio cuts off."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest

from onboard import wire
from onboard.auth import SwarmKey
from onboard.transport.bus import SwarmBus
from onboard.transport.linkfilter import LinkFilter
from onboard.transport.zenoh_transport import ZenohTransport, endpoint
from tests.unit.test_linkfilter import tower_world

pytestmark = pytest.mark.integration

BASE = 17940  # 17940..17943
RADIO_BASE = 17950  # 17950..17953
KEY = SwarmKey(bytes(range(32)))
IDS = (0, 1, 2, wire.GROUND_ID)


def _sessions(base: int) -> list[ZenohTransport]:
    """Four sessions on loopback ports base.., each connected to those opened before it."""
    ports = [base + i for i in range(len(IDS))]
    return [ZenohTransport.open(listen=[endpoint(p)], connect=[endpoint(q) for q in ports[:n]],
                                hear_own=False)
            for n, p in enumerate(ports)]


def _start(buses: list[SwarmBus], transports: list[ZenohTransport]) -> None:
    for b in buses:
        b.start()
    for t in transports:
        assert t.wait_for_peers(len(IDS) - 1, 10.0)


def test_an_addressed_x_and_bundle_reach_their_recipients_and_no_other_vehicle() -> None:
    """Vehicle 0 sends a broadcast x, then an x and a duals bundle addressed to vehicle 1.
    Vehicle 1 takes all three; vehicle 2 takes the broadcast and is never handed the others
    (Zenoh routes them by the recipients chunk of the key, so nothing of them reaches its
    process: its received counter stays at one); a ground tool takes all three."""
    transports = _sessions(BASE)
    buses = [SwarmBus(t, "addr", i, key=KEY, subscribe_telemetry=False)
             for t, i in zip(transports, IDS, strict=True)]
    try:
        _start(buses, transports)
        h = 21
        plan = np.zeros((h, 2))
        broadcast = wire.AdmmX(0, 0.2, step=1, iteration=0, positions_m=plan,
                               proposed_neighbours=(1,), group_id=0)
        to_one = wire.AdmmX(0, 0.2, step=1, iteration=1, positions_m=plan + 1.0,
                            proposed_neighbours=(1,), group_id=0, recipients=(1,))
        dual = wire.AdmmDual(0, 1, 0.2, 1, 0, z_m=plan, lam=plan)
        bundle = wire.AdmmDuals(0, 0.2, step=1, iteration=0, duals=(dual,), recipients=(1,))
        sender, one, two, ground = buses

        def counts(b: SwarmBus) -> tuple[int, int]:
            c = b.counters
            return c["received"], c["consumed"]

        # the sessions' routes settle within a few hundred ms: send the broadcast until the
        # three others have it, then the addressed two once
        for _ in range(100):  # (the replay guard takes each copy: a new seq every time)
            sender.publish(broadcast)
            if all(b.wait_for(lambda b=b: counts(b)[1] >= 1, 0.1) for b in (one, two, ground)):
                break
        assert all(counts(b)[1] >= 1 for b in (one, two, ground))
        before_two = counts(two)
        sender.publish(to_one)
        sender.publish(bundle)
        got, missed = one.wait_admm_x(1, 1, {0}, timeout_s=10.0)
        assert not missed and np.array_equal(got[0].positions_m, to_one.positions_m)
        duals, missed = one.wait_admm_duals(1, 0, {0}, timeout_s=10.0)
        assert not missed and duals[0].recipients == (1,) and duals[0].for_receiver(1)
        got, missed = ground.wait_admm_x(1, 1, {0}, timeout_s=10.0)
        assert not missed and got[0].recipients == (1,)
        duals, missed = ground.wait_admm_duals(1, 0, {0}, timeout_s=10.0)
        assert not missed and duals[0].for_receiver(1) is not None
        # a later x and bundle to every vehicle (the same priorities as the addressed two) reach
        # vehicle 2 after the addressed ones would have: it got nothing in between
        later = wire.AdmmX(0, 0.4, step=2, iteration=0, positions_m=plan,
                           proposed_neighbours=(1,), group_id=0)
        later_duals = wire.AdmmDuals(0, 0.4, step=2, iteration=0)  # to every vehicle
        sender.publish(later)
        sender.publish(later_duals)
        assert two.wait_for(lambda: counts(two)[1] >= before_two[1] + 2, 10.0)
        assert counts(two) == (before_two[0] + 2, before_two[1] + 2)
        assert two.drops("malformed") == {} and two.drops("rejected_auth") == {}
    finally:
        _close(buses, transports)


def test_a_vehicle_the_emulated_radio_cuts_off_is_handed_nothing_and_waits_for_nothing() -> None:
    """With the radio emulation on, vehicle 0's x to every vehicle and its duals reach vehicle
    1, in sight, and the ground tool, but no byte of them reaches vehicle 2, behind the tower
    at that step: vehicle 0 left it out of the key (``SwarmBus._key_of``). Vehicle 2 reaches
    the same verdict on the two positions and its waits for them end at once."""
    world, radio = tower_world()
    radio = dataclasses.replace(radio, loss_probability=0.0, latency_s=0.0)
    transports = _sessions(RADIO_BASE)
    links = [LinkFilter(i, radio, seed=0, lockstep=True) for i in IDS[:3]]
    for link in links:
        link.update_world(world)
    buses = [SwarmBus(t, "radio", i, key=KEY, subscribe_telemetry=False, link=link,
                      fleet_size=3 if link else None)
             for t, i, link in zip(transports, IDS, [*links, None], strict=True)]
    where = {0: (10.0, 0.0), 1: (10.0, 5.0), 2: (18.0, 0.0)}  # the tower stands at (14, 0)
    try:
        _start(buses, transports)
        # every vehicle's state of step 1, until each knows where the others were (the
        # sessions' routes settle; only states of step 1 are sent)
        def knows_all(i: int) -> bool:
            return all(buses[i].link.position_of(j) is not None for j in range(3) if j != i)

        for _ in range(100):
            for i, b in enumerate(buses[:3]):
                b.publish(wire.AgentState(i, 0.2, np.array(where[i]), np.zeros(2), "flying",
                                          step=1))
            if all(buses[i].wait_for(lambda i=i: knows_all(i), 0.1) for i in range(3)):
                break
        assert all(knows_all(i) for i in range(3))
        sender, one, two, ground = buses
        assert sender.link.cut(2, 1, outbound=True) and not sender.link.cut(1, 1, outbound=True)
        before_two = two.counters["received"]
        plan = np.tile(where[0], (21, 1))
        x = wire.AdmmX(0, 0.2, step=1, iteration=0, positions_m=plan, group_id=0)
        dual = wire.AdmmDual(0, 1, 0.2, 1, 1, z_m=plan, lam=plan)
        bundle = wire.AdmmDuals(0, 0.2, step=1, iteration=1, duals=(dual,), recipients=(1, 2))
        sender.publish(x)
        sender.publish(bundle)
        got, missed = one.wait_admm_x(1, 0, {0}, timeout_s=10.0)
        assert not missed and got[0].recipients == ()  # the message as sent, to every vehicle
        assert not one.wait_admm_duals(1, 1, {0}, timeout_s=10.0)[1]
        assert not ground.wait_admm_x(1, 0, {0}, timeout_s=10.0)[1]
        assert not ground.wait_admm_duals(1, 1, {0}, timeout_s=10.0)[1]
        t0 = time.monotonic()
        assert two.wait_admm_x(1, 0, {0}, timeout_s=20.0)[1] == {0}
        assert two.wait_admm_duals(1, 1, {0}, timeout_s=20.0)[1] == {0}
        assert time.monotonic() - t0 < 5.0
        # an x of a step whose states are not known goes to every vehicle: vehicle 2 takes it
        # after the two above would have come, and nothing in between
        sender.publish(dataclasses.replace(x, step=2, t_s=0.4))
        assert two.wait_for(lambda: two.counters["received"] >= before_two + 1, 10.0)
        assert two.counters["received"] == before_two + 1
        assert two.drops("malformed") == {} and two.drops("rejected_auth") == {}
    finally:
        _close(buses, transports)


def _close(buses: list[SwarmBus], transports: list[ZenohTransport]) -> None:
    for b in buses:
        b.close()
    for t in transports:
        t.close()
