"""Six buses over real Zenoh with the link filter on, in the tower world, running the control
loop's exchange pattern concurrently: who hears whom is symmetric at every step (both ends
judge the same two step positions), and no wait runs into its deadline."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest

from onboard import wire
from onboard.scenario import load_scenario
from onboard.transport.bus import SwarmBus
from onboard.transport.linkfilter import LinkFilter
from onboard.transport.zenoh_transport import ZenohTransport, endpoint, mesh_endpoints

pytestmark = pytest.mark.integration

N = 6
STEPS = 30
BASE = 17660
TIMEOUT_S = 3.0


def test_tower_exchange_is_symmetric_and_never_waits_out() -> None:
    sc = load_scenario("tower")
    world = wire.WorldMsg(
        wire.SIM_ID,
        0.0,
        np.array(sc.world.bottom_left),
        np.array(sc.world.top_right),
        sc.obstacles_at_start(),
    )
    transports, buses = [], []
    for i in range(N):
        listen, connect = mesh_endpoints(BASE, N, i, include_services=False)
        t = ZenohTransport.open(listen=listen, connect=connect)
        transports.append(t)
        b = SwarmBus(t, "tower", i, link=LinkFilter(i, sc.radio, seed=1))
        b.start()
        buses.append(b)
    sim_t = ZenohTransport.open(connect=[endpoint(BASE + i) for i in range(N)])
    transports.append(sim_t)
    sim = SwarmBus(sim_t, "tower", wire.SIM_ID, subscribe_admm=False)
    sim.start()
    heard: dict[tuple[int, int], set[int]] = {}
    slow: list[tuple[int, int, str]] = []
    errors: list[BaseException] = []
    try:
        for b in buses:
            assert b.wait_alive(set(range(N)) | {wire.SIM_ID}, 10.0)
        sim.publish(world)  # sim -> all is never filtered
        for b in buses:
            assert b.wait_for(lambda b=b: b.latest_world() is not None, 5.0)
        start = sc.start_positions()

        def agent(i: int) -> None:
            b = buses[i]
            try:
                for k in range(STEPS):
                    p = start[i] + np.array([0.9 * k, 0.0])  # the formation flies past the tower
                    b.publish(wire.AgentState(i, 0.2 * k, p, np.zeros(2), "flying", step=k))
                    got, missed = b.wait_states(k, b.alive() - {i}, TIMEOUT_S)
                    # heard this step: got also holds older states standing in for the missed
                    heard[(i, k)] = set(got) - missed
                    for it in range(2):
                        b.publish(wire.AdmmX(i, 0.2 * k, k, it, np.tile(p, (5, 1))))
                        _, mx = b.wait_admm_x(k, it, heard[(i, k)], TIMEOUT_S)
                        z = np.zeros((5, 2))
                        entries = tuple(wire.AdmmDual(i, j, 0.2 * k, k, it, z, z)
                                        for j in sorted(heard[(i, k)]))
                        b.publish(wire.AdmmDuals(i, 0.2 * k, k, it, entries))
                        _, md = b.wait_admm_duals(k, it, heard[(i, k)], TIMEOUT_S)
                        if mx or md:
                            slow.append((i, k, f"x missed {mx}, dual missed {md}"))
            except BaseException as e:  # surfaced in the main thread
                errors.append(e)

        threads = [threading.Thread(target=agent, args=(i,)) for i in range(N)]
        for th in threads:
            th.start()
        for th in threads:
            th.join(timeout=120)
        assert not errors, errors
        assert not slow, slow[:5]
        asym = [(k, i, j) for (i, k), h in heard.items() for j in h if i not in heard[(j, k)]]
        assert not asym, asym[:5]
        blocked = sum(b.drops("dropped_link").get("blocked", 0) for b in buses)
        assert blocked > 0, "the tower never cut a link: the test flew the wrong way"
        assert all(not b.drops("dropped_link").get("unknown_position") for b in buses)
    finally:
        for b in [*buses, sim]:
            b.close()
        for t in transports:
            t.close()


def test_a_vehicle_session_does_not_hear_itself_and_makes_no_shared_memory(tmp_path) -> None:
    """``hear_own=False`` (what a vehicle opens): its subscribers take the other peer's samples
    and none of its own, and the other peer still hears it; neither session (default
    configuration) maps a shared-memory segment."""
    base = 17910
    own = ZenohTransport.open(listen=[endpoint(base)], hear_own=False)
    other = ZenohTransport.open(listen=[endpoint(base + 1)], connect=[endpoint(base)])
    got_own: list[str] = []
    got_other: list[str] = []
    done = threading.Event()
    try:
        own.subscribe("hear/**", lambda k, _p: got_own.append(k))

        def on_other(k: str, _p: bytes) -> None:
            got_other.append(k)
            if "own" in k:
                done.set()

        other.subscribe("hear/**", on_other)
        assert own.wait_for_peers(1, 10.0) and other.wait_for_peers(1, 10.0)
        # both routes are declared once each side hears the other's samples
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and not (got_own and done.is_set()):
            other.publish("hear/other", b"x")
            own.publish("hear/own", b"y")
            done.wait(0.05)
        assert done.is_set() and "hear/other" in got_own
        assert "hear/own" not in got_own  # its own samples never reach its subscribers
        maps = Path("/proc/self/maps")
        if maps.exists():
            assert ".zenoh" not in maps.read_text()
    finally:
        own.close()
        other.close()
