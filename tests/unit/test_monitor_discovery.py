"""The monitor finds the swarm: liveliness tokens of every swarm, the choice among them and the
scenario a discovered swarm is drawn with."""

from __future__ import annotations

import logging
import threading

import pytest

from groundstation.monitor import (
    MonitorModel,
    NothingHeard,
    SwarmSeen,
    ascii_map,
    choose_swarm,
    discover_swarms,
    scenario_for_swarm,
    snapshot_lines,
)
from onboard import wire
from onboard.errors import ConfigError
from onboard.recording import ReplayTransport

pytestmark = pytest.mark.unit


def test_discovery_sees_every_swarm_and_its_vehicles() -> None:
    t = ReplayTransport(samples=[])
    tokens = [t.declare_liveliness(wire.key_alive("tower", i)) for i in range(6)]
    tokens += [t.declare_liveliness(wire.key_alive("tower", "recorder")),
               t.declare_liveliness(wire.key_alive("tower", wire.GROUND_ID)),
               t.declare_liveliness(wire.key_alive("lab-2", 0)),
               t.declare_liveliness(wire.key_alive("lab-2", 3)),
               t.declare_liveliness(wire.key_alive("idle", "recorder"))]  # no vehicle: left out
    tokens[1].close()  # vehicle 1 went
    seen = discover_swarms(t, timeout_s=2.0, settle_s=0.0)
    assert seen == [SwarmSeen("lab-2", (0, 3), ()),
                    SwarmSeen("tower", (0, 2, 3, 4, 5), (str(wire.GROUND_ID), "recorder"))]
    only = discover_swarms(t, timeout_s=2.0, settle_s=0.0, swarm_id="lab-2")
    assert [s.swarm_id for s in only] == ["lab-2"]


def test_discovery_waits_for_a_peer_that_connects_late() -> None:
    """The tower's tokens come at once; the lab's peer connects only later (a loaded machine):
    with the connect endpoints known, discovery waits for it (bounded), and finds both."""
    t = ReplayTransport(samples=[])
    tokens = [t.declare_liveliness(wire.key_alive("tower", i)) for i in range(3)]
    connected = [1]
    late = threading.Event()

    def connect_lab() -> None:
        late.wait(0.6)  # well past the settle period
        tokens.append(t.declare_liveliness(wire.key_alive("lab-2", 0)))
        connected[0] = 2

    th = threading.Thread(target=connect_lab)
    th.start()
    try:
        seen = discover_swarms(t, timeout_s=5.0, settle_s=0.1, peers=lambda: connected[0],
                               expect_peers=2, peer_wait_s=3.0)
    finally:
        th.join()
    assert [s.swarm_id for s in seen] == ["lab-2", "tower"]
    # without the peers to wait for, the settle period alone ends it before the lab is heard
    t2 = ReplayTransport(samples=[])
    kept = [t2.declare_liveliness(wire.key_alive("tower", 0))]
    alone = discover_swarms(t2, timeout_s=5.0, settle_s=0.1, peers=lambda: 1, expect_peers=2,
                            peer_wait_s=0.3)
    assert [s.swarm_id for s in alone] == ["tower"] and kept


def test_discovery_is_bounded_when_nothing_is_heard() -> None:
    assert discover_swarms(ReplayTransport(samples=[]), timeout_s=0.2) == []


def test_choose_swarm_takes_the_only_one_and_refuses_to_guess() -> None:
    tower, lab = SwarmSeen("tower", (0, 1, 2)), SwarmSeen("lab", (0,))
    assert choose_swarm([tower], None, waited_s=10) is tower
    assert choose_swarm([lab, tower], "tower", waited_s=10) is tower
    with pytest.raises(ConfigError, match=r"2 swarms heard: lab \(1 vehicle\), tower \(3 vehicles\): "
                                          r"pass --swarm-id"):
        choose_swarm([lab, tower], None, waited_s=10)
    with pytest.raises(NothingHeard, match=r"no swarm heard within 4 s"):
        choose_swarm([], None, waited_s=4)
    with pytest.raises(NothingHeard, match=r"no vehicle of swarm paper heard within 4 s "
                                          r"\(heard: lab \(1 vehicle\)\)"):
        choose_swarm([lab], "paper", waited_s=4)


def test_a_builtin_swarm_id_gives_its_scenario_with_the_heard_count(caplog) -> None:
    with caplog.at_level(logging.WARNING, logger="groundstation.monitor"):
        sc, known = scenario_for_swarm(SwarmSeen("tower", tuple(range(4))))
    assert known and sc.name == "tower" and sc.vehicles.count == 4
    assert "does not announce its scenario" in caplog.text and "'tower'" in caplog.text


def test_an_unknown_swarm_is_shown_with_what_is_heard(caplog) -> None:
    with caplog.at_level(logging.WARNING, logger="groundstation.monitor"):
        sc, known = scenario_for_swarm(SwarmSeen("lab-2", (0, 3)))
    assert not known and sc.swarm_id == "lab-2" and sc.vehicles.count == 4
    assert "showing the 4 vehicles heard" in caplog.text
    model = MonitorModel(sc, scenario_known=known)
    assert snapshot_lines(model)[0].startswith("# swarm lab-2 scenario unknown ")
    assert not any("G" in row for row in ascii_map(model))  # the stand-in's goal is not drawn
