"""The cheaper receive and publish path decides exactly as before: arrays decode as read-only
views and are checked element by element when their sum is not finite, the HMAC from a keyed
copy is the HMAC, line-of-sight verdicts kept per position pair follow the world, and a bus
that does not subscribe to telemetry never sees it."""

from __future__ import annotations

import hashlib
import hmac

import msgpack
import numpy as np
import pytest

from onboard import wire
from onboard.auth import SwarmKey
from onboard.errors import DecodeError
from onboard.recording import ReplayTransport
from onboard.scenario import RadioConfig
from onboard.transport.bus import SwarmBus
from onboard.transport.linkfilter import LinkFilter
from onboard.world import Obstacle

pytestmark = pytest.mark.unit

KEY = SwarmKey(b"receive-path-test-key-0123456789")


def _x(rows: np.ndarray) -> wire.AdmmX:
    return wire.AdmmX(1, 0.5, 3, 0, rows, (2,), 0)


def test_decoded_arrays_are_read_only_and_equal_to_what_was_sent() -> None:
    rows = np.arange(40.0).reshape(20, 2) - 7.25
    msg = wire.decode(wire.encode(_x(rows), seq=1, key=KEY), key=KEY).msg
    assert msg.positions_m.dtype == np.float64 and msg.positions_m.shape == (20, 2)
    assert np.array_equal(msg.positions_m, rows)
    assert not msg.positions_m.flags.writeable
    with pytest.raises(ValueError):
        msg.positions_m[0, 0] = 1.0


@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")
def test_finite_values_whose_sum_overflows_still_pass() -> None:
    rows = np.full((4, 2), 1.5e308)  # every value finite, their sum is not
    assert not np.isfinite(rows.sum())
    msg = wire.decode(wire.encode(_x(rows), seq=1), key=None).msg
    assert np.array_equal(msg.positions_m, rows)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_a_non_finite_element_is_refused_both_ways(bad: float) -> None:
    rows = np.zeros((3, 2))
    rows[2, 1] = bad
    with pytest.raises(wire.EncodeError):
        wire.encode(_x(rows), seq=1)
    # forge the payload past the encoder: the decoder refuses it with reason "nonfinite"
    good = wire.encode(_x(np.zeros((3, 2))), seq=1)
    outer = wire._unpack(good, "payload")
    header = wire._unpack(outer[0], "message")
    header[5][2][1] = rows.astype("<f8").tobytes()
    forged = wire.seal(msgpack.packb(header, use_bin_type=True), None)
    with pytest.raises(DecodeError) as e:
        wire.decode(forged)
    assert e.value.reason == "nonfinite"


def test_sign_is_the_hmac_sha256_for_every_key() -> None:
    other = SwarmKey(b"another-receive-path-key-abcdefgh")
    for data in (b"", b"x", bytes(range(256)) * 9):
        for k in (KEY, other, KEY):
            assert k.sign(data) == hmac.new(k.secret, data, hashlib.sha256).digest()
            assert k.verify(data, k.sign(data))
    assert not KEY.verify(b"x", other.sign(b"x"))


def _tower(velocity=(0.0, 0.0)) -> wire.WorldMsg:
    ob = Obstacle(obstacle_id=1, center_m=np.array([5.0, 0.0]), size_m=np.array([2.0, 2.0]),
                  velocity_mps=np.array(velocity), blocks_radio=True)
    return wire.WorldMsg(wire.SIM_ID, 0.0, np.array([-50.0, -50.0]), np.array([50.0, 50.0]),
                         (ob,))


def _link() -> LinkFilter:
    link = LinkFilter(0, RadioConfig(range_m=100.0), seed=0)
    link.set_own_position(np.array([0.0, 0.0]))
    link.observe(1, np.array([10.0, 0.0]))
    return link


def test_line_of_sight_verdicts_follow_the_world() -> None:
    link = _link()
    assert link.judge(1) is None  # no world yet: nothing blocks
    link.update_world(_tower())
    assert link.judge(1) == "blocked"
    assert link.judge(1, t_s=50.0) == "blocked"  # a static tower blocks at any time
    link.update_world(wire.WorldMsg(wire.SIM_ID, 1.0, np.array([-50.0, -50.0]),
                                    np.array([50.0, 50.0]), ()))
    assert link.judge(1) is None  # the tower went: the kept verdict went with it
    link.observe(1, np.array([10.0, 30.0]))
    link.update_world(_tower())
    assert link.judge(1) is None  # another position pair is judged afresh


def test_a_moving_blocker_is_judged_at_each_time() -> None:
    link = _link()
    link.update_world(_tower(velocity=(0.0, 1.0)))  # moves north-east off the line
    assert link.judge(1, t_s=0.0) == "blocked"
    assert link.judge(1, t_s=10.0) is None
    assert link.judge(1, t_s=0.0) == "blocked"


def test_a_bus_without_telemetry_neither_receives_nor_counts_it() -> None:
    t = ReplayTransport(samples=[])
    bus = SwarmBus(t, "s", 0, subscribe_telemetry=False)
    bus.start()
    tel = wire.Telemetry(
        sender=1, t_s=0.2, step=1, mode="flying", pos_m=np.zeros(2), vel_mps=np.zeros(2),
        plan_m=np.zeros((3, 2)), neighbours=(), group_id=0, epoch=0, prediction_ms=1.0,
        coordination_ms=1.0, waiting_ms=0.0, update_ms=2.0, primal_residual=0.0,
        dual_residual=0.0, fitness_deg=0.0, solver_status="ok", slack=0.0, arrived=False)
    state = wire.AgentState(1, 0.2, np.zeros(2), np.zeros(2), "flying", step=1)
    for seq, msg in enumerate((tel, state), start=1):
        t.publish(wire.key_for("s", msg), wire.encode(msg, seq=seq))
    assert bus.latest_telemetry() == {}
    assert set(bus.latest_states()) == {1}
    assert bus.counters["received"] == 1
    bus.close()
