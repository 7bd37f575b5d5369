"""Lockstep resend: a message the transport lost does not stall the vehicles that wait for it
until the wall-clock timeout; its sender, waiting too, sends its messages of the update again
(the same content under fresh sequence numbers), and the waits end with what they would have
had without the loss."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from onboard import wire
from onboard.errors import ConfigError
from onboard.recording import ReplayTransport
from onboard.scenario import load_scenario
from onboard.transport.bus import SwarmBus

pytestmark = pytest.mark.unit

GAP_S = 0.3  # the resend gap of these tests [s]
LONG_S = 30.0  # a wait that must end well before this, by a resend


class DropFirst:
    """A transport that loses the first publish on each key containing ``part``, otherwise the
    shared in-process one."""

    def __init__(self, inner: ReplayTransport, part: str) -> None:
        self.inner, self.part = inner, part
        self.dropped: list[str] = []

    def publish(self, key: str, payload: bytes) -> None:
        if self.part in key and key not in self.dropped:
            self.dropped.append(key)
            return
        self.inner.publish(key, payload)

    def __getattr__(self, name: str):  # subscribe, liveliness, close: the inner transport's
        return getattr(self.inner, name)


def _state(i: int, step: int) -> wire.AgentState:
    return wire.AgentState(i, 0.2 * step, np.array([float(i), 0.0]), np.zeros(2), "flying",
                           step=step)


def _x(i: int, step: int, it: int, to: tuple[int, ...]) -> wire.AdmmX:
    return wire.AdmmX(i, 0.2 * step, step, it, np.full((3, 2), float(i + it)), recipients=to)


def _duals(i: int, step: int, it: int, to: tuple[int, ...]) -> wire.AdmmDuals:
    entries = tuple(wire.AdmmDual(i, j, 0.2 * step, step, it, np.full((3, 2), float(j)),
                                  np.full((3, 2), 0.5)) for j in to)
    return wire.AdmmDuals(i, 0.2 * step, step, it, entries, recipients=to)


def _pair(resend_after_s: float | None) -> tuple[DropFirst, SwarmBus, SwarmBus]:
    """Vehicle 1, whose first duals are lost, and vehicle 2 on one in-process transport."""
    shared = ReplayTransport(samples=[])
    lossy = DropFirst(shared, "/admm/duals/")
    one = SwarmBus(lossy, "s", 1, seq_start=0, resend_after_s=resend_after_s)  # type: ignore[arg-type]
    two = SwarmBus(shared, "s", 2, seq_start=1000, resend_after_s=resend_after_s)
    one.start()
    two.start()
    return lossy, one, two


def test_a_lost_message_is_sent_again_and_ends_the_wait_with_the_same_content() -> None:
    lossy, one, two = _pair(GAP_S)
    sent = _duals(1, 7, 0, (2,))
    got: dict[str, object] = {}

    def vehicle_two() -> None:  # waits for 1's duals of (7, 0), then sends its x of (7, 1)
        two.publish(_state(2, 7))
        got["duals"] = two.wait_admm_duals(7, 0, {1}, LONG_S)
        two.publish(_x(2, 7, 1, (1,)))

    t = threading.Thread(target=vehicle_two)
    t.start()
    one.publish(_state(1, 7))
    one.publish(_x(1, 7, 0, ()))
    one.publish(sent)  # lost on the way
    xs, missed = one.wait_admm_x(7, 1, {2}, LONG_S)  # 2 cannot send it before it has 1's duals
    t.join(LONG_S)
    assert not t.is_alive()
    assert lossy.dropped == [wire.key_for("s", sent)]
    assert missed == set() and xs[2].iteration == 1
    duals, missed_duals = got["duals"]  # type: ignore[misc]
    assert missed_duals == set()
    d = duals[1].for_receiver(2)
    assert d is not None and np.array_equal(d.z_m, sent.duals[0].z_m)
    assert (duals[1].step, duals[1].iteration) == (7, 0)
    # the update's three messages again (once, unless the machine is so slow that the wait
    # outlived the doubled gap too)
    assert one.counters["resent"] >= 3 and one.counters["resent"] % 3 == 0
    assert two.counters["rejected_auth"] == {}  # fresh sequence numbers: no replay refused


def test_without_a_resend_gap_the_loss_runs_into_the_timeout() -> None:
    _, one, two = _pair(None)
    one.publish(_state(1, 7))
    one.publish(_duals(1, 7, 0, (2,)))  # lost
    duals, missed = two.wait_admm_duals(7, 0, {1}, 0.2)
    assert missed == {1} and duals == {}
    assert one.resend_if_stalled() == 0
    assert "resent" not in one.counters


def test_resends_back_off_and_start_again_with_each_update() -> None:
    _, one, two = _pair(GAP_S)
    seen: list[int] = []
    two.on(wire.AdmmX, lambda m: seen.append(m.step))
    assert one.resend_if_stalled() == 0  # nothing of an update sent yet
    one.publish(_state(1, 3))
    one.publish(_x(1, 3, 0, ()))
    assert one.resend_if_stalled() == 0  # not due yet
    assert one.wait_for(lambda: len(seen) >= 2, LONG_S)  # the waiting thread sent it again
    n_first = one.counters["resent"]
    assert n_first == 2 and seen == [3, 3]
    assert one.resend_if_stalled() == 0  # the next one after twice the gap
    one.publish(_state(1, 4))  # a new update: only its own messages, after one gap again
    assert one.wait_for(lambda: one.counters.get("resent", 0) > n_first, LONG_S)
    assert one.counters["resent"] == n_first + 1  # the state of step 4 alone
    assert seen == [3, 3]


def test_the_ground_tools_and_states_between_updates_are_never_resent() -> None:
    shared = ReplayTransport(samples=[])
    ground = SwarmBus(shared, "s", wire.GROUND_ID, resend_after_s=GAP_S)
    vehicle = SwarmBus(shared, "s", 1, resend_after_s=GAP_S)
    vehicle.publish(_state(1, 5), between=True)
    ground.publish(_state(1, 5))  # not its own message
    vehicle.wait_for(lambda: False, 4 * GAP_S)
    ground.wait_for(lambda: False, 4 * GAP_S)
    assert vehicle.resend_if_stalled() == 0 and ground.resend_if_stalled() == 0


def test_a_resend_gap_must_be_positive() -> None:
    with pytest.raises(ValueError, match="resend_after_s"):
        SwarmBus(ReplayTransport(samples=[]), "s", 1, resend_after_s=0.0)


def test_the_scenario_refuses_a_resend_gap_beyond_the_lockstep_timeout() -> None:
    sc = load_scenario("tower")
    assert 0.0 < sc.planner.lockstep_resend_s <= sc.planner.lockstep_exchange_timeout_s
    with pytest.raises(ConfigError, match=r"planner\.lockstep_resend_s"):
        load_scenario("tower", overrides=["planner.lockstep_exchange_timeout_s=5.0",
                                          "planner.lockstep_resend_s=6.0"])
