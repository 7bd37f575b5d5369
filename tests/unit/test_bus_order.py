"""Duplicates and reordering are harmless: the bus's latest message per sender is never replaced
by an older one (AgentState by (step, t_s), GroupReport and Telemetry by step, Assignment by
epoch, WorldMsg by t_s), whether the older one comes late from the network or from the
emulated radio's delay and jitter."""

from __future__ import annotations

import dataclasses
import threading

import numpy as np
import pytest

from onboard import wire
from onboard.recording import ReplayTransport
from onboard.scenario import RadioConfig
from onboard.transport.bus import SwarmBus
from onboard.transport.linkfilter import LinkFilter

pytestmark = pytest.mark.unit


def _bus(**radio: float) -> tuple[ReplayTransport, SwarmBus]:
    t = ReplayTransport(samples=[])
    link = None
    if radio:
        cfg = dataclasses.replace(RadioConfig(range_m=100.0), **radio)
        link = LinkFilter(0, cfg, seed=0, lockstep=False)
    bus = SwarmBus(t, "s", 0, link=link)
    bus.start()
    return t, bus


def _send(t: ReplayTransport, msg: object, seq: int) -> None:
    t.publish(wire.key_for("s", msg), wire.encode(msg, seq=seq))


def _state(step: int, t_s: float, x: float = 0.0) -> wire.AgentState:
    return wire.AgentState(1, t_s, np.array([x, 0.0]), np.zeros(2), "flying", step=step)


def _report(step: int, group_id: int = 0) -> wire.AgentState:
    """Vehicle 1's state of ``step + 1``, carrying its group report of ``step``."""
    r = wire.GroupReport(1, 0.2 * step, step, (), (1,), (1,), group_id, 0)
    return wire.AgentState(1, 0.2 * step + 0.2, np.zeros(2), np.zeros(2), "flying",
                           step=step + 1, report=r)


def _telemetry(step: int, mode: str = "flying") -> wire.Telemetry:
    return wire.Telemetry(
        sender=1, t_s=0.2 * step, step=step, mode=mode, pos_m=np.zeros(2), vel_mps=np.zeros(2),
        plan_m=np.zeros((3, 2)), neighbours=(), group_id=0, epoch=0, prediction_ms=1.0,
        coordination_ms=1.0, waiting_ms=0.0, update_ms=2.0, primal_residual=0.0,
        dual_residual=0.0, fitness_deg=0.0, solver_status="converged", slack=0.0, arrived=False)


def _assignment(epoch: int) -> wire.Assignment:
    return wire.Assignment(wire.GROUND_ID, 1.0, 0, epoch, epoch, (0,), np.zeros(2), np.zeros(2),
                           {0: np.zeros(2)})


def _world(t_s: float) -> wire.WorldMsg:
    return wire.WorldMsg(wire.SIM_ID, t_s, np.zeros(2), np.ones(2), ())


def test_an_older_agent_state_never_replaces_a_newer_one() -> None:
    t, bus = _bus()
    _send(t, _state(5, 1.0, x=5.0), 10)
    _send(t, _state(4, 0.8, x=4.0), 11)  # an older step, arriving later (higher seq)
    assert bus.latest_states()[1].step == 5
    _send(t, _state(5, 0.9, x=-1.0), 12)  # the same step, earlier in time
    assert bus.latest_states()[1].pos_m[0] == 5.0
    _send(t, _state(5, 1.1, x=5.5), 13)  # the same step, later (a state between updates)
    assert bus.latest_states()[1].pos_m[0] == 5.5
    _send(t, _state(6, 1.2, x=6.0), 14)
    assert bus.latest_states()[1].step == 6
    assert bus.counters["consumed"] == 5  # the late ones are consumed, only not kept as latest


def test_older_group_reports_and_telemetry_never_replace_newer_ones() -> None:
    t, bus = _bus()
    _send(t, _report(7, group_id=7), 1)
    _send(t, _report(6, group_id=6), 2)
    assert bus.latest_group_reports()[1].group_id == 7
    _send(t, _report(7, group_id=8), 3)  # the same step again: the later one is kept
    assert bus.latest_group_reports()[1].group_id == 8
    # the ground tools' bus also takes a report sent alone (the key of earlier versions)
    tg = ReplayTransport(samples=[])
    ground = SwarmBus(tg, "s", wire.GROUND_ID)
    ground.start()
    _send(tg, wire.GroupReport(1, 1.4, 7, (), (1,), (1,), 3, 0), 1)
    assert ground.latest_group_reports()[1].group_id == 3
    _send(t, _telemetry(9, "arrived"), 4)
    _send(t, _telemetry(8, "flying"), 5)
    assert bus.latest_telemetry()[1].mode == "arrived"
    got, missed = bus.wait_group_reports(7, {1}, 0.0)
    assert got[1].step == 7 and not missed


def test_older_assignments_and_world_messages_never_replace_newer_ones() -> None:
    t, bus = _bus()
    _send(t, _assignment(3), 1)
    _send(t, _assignment(2), 2)
    latest = bus.latest_assignment()
    assert latest is not None and latest.epoch == 3
    _send(t, _world(2.0), 1)
    _send(t, _world(1.5), 2)
    world = bus.latest_world()
    assert world is not None and world.t_s == 2.0


def test_a_duplicate_of_an_old_message_does_not_bring_back_the_past() -> None:
    """The same payload again is refused by the replay guard; an old message re-sent under a
    new seq (a retransmission) is consumed but does not replace the newer one."""
    t, bus = _bus()
    old = wire.encode(_state(3, 0.6, x=3.0), seq=5)
    t.publish(wire.key_state("s", 1), old)
    _send(t, _state(4, 0.8, x=4.0), 6)
    t.publish(wire.key_state("s", 1), old)
    assert bus.drops("rejected_auth") == {"replay": 1}
    _send(t, _state(3, 0.6, x=3.0), 7)
    assert bus.latest_states()[1].step == 4


def test_the_radio_reorders_states_and_the_latest_stays_the_newest() -> None:
    """Real-time radio delay with a large jitter and duplicates: the states of a sender arrive
    out of order, and after each arrival the stored one is the newest that has arrived."""
    t, bus = _bus(latency_s=0.01, jitter_s=0.05, duplicate_probability=0.3)
    arrived: list[int] = []
    stored: list[int] = []
    done = threading.Event()
    n = 30

    def seen(m: wire.AgentState) -> None:  # runs after the store, on the delay thread
        if m.sender != 1:
            return
        arrived.append(m.step)
        stored.append(bus.latest_states()[1].step)
        if len(set(arrived)) == n:
            done.set()

    bus.on(wire.AgentState, seen)
    for k in range(n):
        # this vehicle's own state of the step first: the link then judges the peer's at once
        bus.publish(wire.AgentState(0, 0.2 * k, np.zeros(2), np.zeros(2), "flying", step=k))
        _send(t, _state(k, 0.2 * k, x=float(k)), 100 + k)
    assert done.wait(5.0)
    assert arrived != sorted(arrived), "the jitter should have reordered some states"
    assert stored == [max(arrived[: i + 1]) for i in range(len(arrived))]
    assert bus.latest_states()[1].step == n - 1
    bus.close()
