"""Addressed ADMM messages over real Zenoh sessions: delivered to their recipients only."""

from __future__ import annotations

import numpy as np
import pytest

from onboard import wire
from onboard.auth import SwarmKey
from onboard.transport.bus import SwarmBus
from onboard.transport.zenoh_transport import ZenohTransport, endpoint

pytestmark = pytest.mark.integration

BASE = 17940  # 17940..17943


def test_an_addressed_x_and_bundle_reach_their_recipients_and_no_other_vehicle() -> None:
    """Vehicle 0 sends a broadcast x, then an x and a duals bundle addressed to vehicle 1.
    Vehicle 1 takes all three; vehicle 2 takes the broadcast and is never handed the others
    (Zenoh routes them by the recipients chunk of the key, so nothing of them reaches its
    process: its received counter stays at one); a ground tool takes all three."""
    key = SwarmKey(bytes(range(32)))
    ports = [BASE + i for i in range(4)]
    transports = [
        ZenohTransport.open(listen=[endpoint(p)], connect=[endpoint(q) for q in ports[:n]],
                            hear_own=False)
        for n, p in enumerate(ports)
    ]
    ids = (0, 1, 2, wire.GROUND_ID)
    buses = [SwarmBus(t, "addr", i, key=key, subscribe_telemetry=False)
             for t, i in zip(transports, ids, strict=True)]
    try:
        for b in buses:
            b.start()
        for t in transports:
            assert t.wait_for_peers(3, 10.0)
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
        for b in buses:
            b.close()
        for t in transports:
            t.close()
