"""The fault injection of ``--inject-transport-loss``: which messages it may lose, how many,
and that it is repeatable for a seed."""

from __future__ import annotations

import pytest

from onboard import cli as onboard_cli
from onboard import wire
from onboard.recording import ReplayTransport
from onboard.transport.faulty import LosingTransport, exposed

pytestmark = pytest.mark.unit


def test_only_update_states_and_admm_messages_are_exposed() -> None:
    assert exposed(wire.key_state("s", 3))
    assert exposed(wire.key_admm_x("s", 3)) and exposed(wire.key_admm_x("s", 3, (1, 2)))
    assert exposed(wire.key_admm_duals("s", 3, (4,)))
    for key in (wire.key_state("s", 3, between=True), wire.key_telemetry("s", 3),
                wire.key_group("s", 3), wire.key_command_ack("s", 3), wire.key_world("s")):
        assert not exposed(key), key


def _published(probability: float, seed: int, keys: list[str]) -> list[str]:
    inner = ReplayTransport(samples=[])
    t = LosingTransport(inner, probability, seed=seed)
    for k in keys:
        t.publish(k, b"payload")
    assert t.lost + t.passed == sum(1 for k in keys if exposed(k))
    return [k for k, _ in inner.published]


def test_the_share_lost_and_its_repeatability() -> None:
    keys = [wire.key_admm_x("s", 1)] * 4000 + [wire.key_telemetry("s", 1)] * 100
    out = _published(0.1, seed=5, keys=keys)
    lost = len(keys) - len(out)
    assert 300 < lost < 500  # 10 % of 4000, binomial spread far inside this
    assert out.count(wire.key_telemetry("s", 1)) == 100  # never exposed
    assert _published(0.1, seed=5, keys=keys) == out  # the same seed loses the same ones
    assert len(_published(0.0, seed=5, keys=keys)) == len(keys)


def test_a_share_outside_zero_to_one_is_refused() -> None:
    with pytest.raises(ValueError, match="injected transport loss"):
        LosingTransport(ReplayTransport(samples=[]), 1.0, seed=0)
    assert onboard_cli.main(["--id", "0", "--scenario", "tower",
                             "--inject-transport-loss", "1.5"]) == 2
