"""The ground-station controller on a real SwarmBus over Zenoh loopback, fed by a fake swarm
(``gs_fake_swarm.FakeSwarm``: real messages, real liveliness tokens)."""

from __future__ import annotations

import numpy as np
import pytest

from onboard.scenario import load_scenario
from tests.integration.gs_fake_swarm import FakeSwarm, GroundStation, wait_until

pytestmark = [pytest.mark.integration, pytest.mark.timeout(90)]

PORT_SWARM = 17810
PORT_GS = 17811
PORT_GS2 = 17812


@pytest.fixture
def tower():
    return load_scenario("tower")


def test_controller_epoch_bump_resend_and_restart(tower) -> None:
    n = tower.vehicles.count
    swarm = FakeSwarm(tower, PORT_SWARM)
    gs = GroundStation(tower, PORT_GS, PORT_SWARM, resend_s=0.2)
    gs2 = None
    try:
        assert gs.bus.wait_alive(set(range(n)), 10.0), "ground station never saw the swarm"
        assert gs.t.wait_for_peers(1, 10.0)
        swarm.wait_ground()
        whole = [list(range(n))]
        pos = {i: p for i, p in enumerate(tower.start_positions() + np.array([8.0, 0.0]))}
        left = [i for i in range(n) if pos[i][1] > 0]
        right = [i for i in range(n) if pos[i][1] <= 0]

        # step 0: the swarm as it started; the controller decides and sends nothing
        swarm.step(0, whole, pos, 0)
        wait_until(lambda: gs.ctl.core.stats.steps_complete >= 1, what="step 0 complete")
        assert gs.ctl.published == [] and gs.ctl.epoch == 0

        # step 1: the vehicles confirmed a split -> epoch 1 to every vehicle
        swarm.step(1, [left, right], pos, 0)
        wait_until(lambda: all(swarm.count(i, 1) >= 1 for i in range(n)), what="epoch 1")
        for i in range(n):
            a = swarm.latest(i)
            assert a.epoch == 1 and a.members == tuple(left if i in left else right)
        assert gs.ctl.epoch == 1

        # step 2: 0..3 applied it, 4 and 5 not: only 4 and 5 keep getting it
        epochs = {i: (1 if i < 4 else 0) for i in range(n)}
        swarm.step(2, [left, right], pos, epochs)
        wait_until(lambda: set(gs.ctl.core.pending) == {4, 5}, what="acks of 0..3")
        before = {i: swarm.count(i, 1) for i in range(n)}
        wait_until(lambda: swarm.count(4, 1) >= before[4] + 2 and swarm.count(5, 1) >= before[5] + 2,
                   what="re-sends to 4 and 5")
        assert all(swarm.count(i, 1) == before[i] for i in range(4))
        swarm.step(3, [left, right], pos, 1)
        wait_until(lambda: not gs.ctl.core.pending, what="all acknowledged")

        # restart: a new controller rebuilds epoch 1 from the reports and stays quiet ...
        gs.close()
        swarm.wait_ground(alive=False)
        gs2 = GroundStation(tower, PORT_GS2, PORT_SWARM, resend_s=0.2)
        assert gs2.bus.wait_alive(set(range(n)), 10.0)
        assert gs2.t.wait_for_peers(1, 10.0)
        swarm.wait_ground()
        seen = sum(len(v) for v in swarm.got.values())
        swarm.step(4, [left, right], pos, 1)
        wait_until(lambda: gs2.ctl.core.stats.steps_complete >= 1, what="rebuild")
        assert gs2.ctl.epoch == 1 and gs2.ctl.partition == tuple(sorted([tuple(left), tuple(right)]))
        assert gs2.ctl.published == []
        # ... and answers the next change with epoch 2, never resetting the vehicles to epoch 1
        pos2 = {i: p for i, p in enumerate(tower.start_positions() + np.array([22.0, 0.0]))}
        swarm.step(5, whole, pos2, 1)
        wait_until(lambda: all(swarm.count(i, 2) >= 1 for i in range(n)), what="epoch 2")
        assert sum(len(v) for v in swarm.got.values()) - seen == sum(swarm.count(i, 2) for i in range(n))
        dest = np.array([swarm.latest(i).destination_m for i in range(n)])
        assert np.allclose(dest, tower.goal_positions())
    finally:
        if gs2 is not None:
            gs2.close()
        gs.close()
        swarm.close()
