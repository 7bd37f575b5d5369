"""The emulated radio: loss, bursts, delay, duplicates at their configured rates, the same for the
same seed whatever the order of evaluation; and how the bus applies them (lockstep holds a
delayed message in simulated time without a wait running into its deadline, real time delays
in wall time and reorders, a duplicate meets the replay guard)."""

from __future__ import annotations

import dataclasses
import random
import threading
import time

import numpy as np
import pytest

from onboard import wire
from onboard.recording import ReplayTransport
from onboard.scenario import RadioConfig
from onboard.transport.bus import SwarmBus
from onboard.transport.linkfilter import LinkFilter
from onboard.transport.radio import (
    BLOCK,
    EPOCH_BLOCKS,
    RadioModel,
    check_radio,
    link_ordinal,
    loss_draw,
    slots_per_step,
)

pytestmark = pytest.mark.unit

STATE, X, DUAL, GROUP, TELEMETRY = (
    wire.TYPE_CODES[t]
    for t in (wire.AgentState, wire.AdmmX, wire.AdmmDuals, wire.GroupReport, wire.Telemetry)
)
N = 20_000


def idents(steps: int, iterations: int = 2) -> list[tuple[int, int, int]]:
    """Every message a neighbour sends per control step, in the order it sends them."""
    out = []
    for k in range(steps):
        out.append((STATE, k, 0))
        for it in range(iterations):
            out += [(X, k, it), (DUAL, k, it)]
        out += [(GROUP, k, 0), (TELEMETRY, k, 0)]
    return out


def runs_of(flags: np.ndarray) -> np.ndarray:
    """Lengths of the runs of True in ``flags``."""
    edges = np.diff(np.concatenate([[0], flags.astype(int), [0]]))
    return np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)


# ---------------------------------------------------------------- the model


def test_link_ordinals_are_dense_in_the_order_a_control_update_sends() -> None:
    for iterations in (1, 2, 5):
        ids = idents(40, iterations)
        assert [link_ordinal(i, iterations) for i in ids] == list(range(len(ids)))
        assert len(ids) == 40 * slots_per_step(iterations)
    assert link_ordinal((X, 3, 2), 2) is None  # an initial iteration beyond m
    assert link_ordinal((STATE, -1, 0), 2) is None  # no step
    assert link_ordinal((123456,), 2) is None  # identified by its seq
    assert link_ordinal((wire.TYPE_CODES[wire.WorldMsg], 3, 0), 2) is None
    # the dual slot is the AdmmDuals bundle of the iteration; the retired code 3 has none
    assert DUAL == 8 and link_ordinal((DUAL, 3, 1), 2) == 3 * slots_per_step(2) + 4
    assert link_ordinal((3, 3, 1), 2) is None


def test_independent_loss_rate_and_the_same_draw_as_before() -> None:
    radio = RadioConfig(loss_probability=0.2)
    model = RadioModel(radio, 5)
    ids = idents(N // 7 + 1)[:N]
    lost = [model.lost(1, 0, i) for i in ids]
    assert set(lost) == {None, "loss"}
    assert abs(sum(v is not None for v in lost) / N - 0.2) < 0.015
    # runs that only set loss_probability lose exactly the messages they lost before
    assert all((v == "loss") == (loss_draw(5, 1, 0, i) < 0.2) for v, i in zip(lost, ids, strict=True))


@pytest.mark.parametrize(("share", "length", "good_loss"), [(0.1, 5.0, 0.0), (0.3, 20.0, 0.05)])
def test_burst_share_and_mean_length(share: float, length: float, good_loss: float) -> None:
    radio = RadioConfig(burst_loss_probability=share, mean_burst_length=length,
                        loss_probability=good_loss)
    model = RadioModel(radio, 11)
    steps = 60_000 // slots_per_step(2)
    verdicts = [model.lost(2, 4, i) for i in idents(steps)]
    burst = np.array([v == "burst" for v in verdicts])
    assert abs(burst.mean() - share) < 0.25 * share
    assert abs(runs_of(burst).mean() - length) < 0.2 * length
    lost = np.array([v is not None for v in verdicts])
    assert abs(lost.mean() - (share + (1 - share) * good_loss)) < 0.25 * share
    if good_loss:
        assert abs((lost & ~burst).sum() / (~burst).sum() - good_loss) < 0.01
    # the chain's own states (one per ordinal) over many seeds: no bias
    models = [RadioModel(radio, seed) for seed in range(10)]
    shares = [np.mean([m.in_burst(0, 1, n) for n in range(5000)]) for m in models]
    assert abs(float(np.mean(shares)) - share) < 0.2 * share


def test_messages_without_a_slot_are_lost_at_the_burst_share() -> None:
    model = RadioModel(RadioConfig(burst_loss_probability=0.25, mean_burst_length=8.0), 3)
    lost = [model.lost(1, 0, (seq,)) for seq in range(N)]
    assert abs(sum(v == "burst" for v in lost) / N - 0.25) < 0.015


def test_delay_has_the_configured_floor_mean_and_spread() -> None:
    radio = RadioConfig(latency_s=0.05, jitter_s=0.02)
    model = RadioModel(radio, 9)
    delays = np.array([model.timing(1, 0, i)[0] for i in idents(N // 7 + 1)[:N]])
    assert delays.min() >= 0.05
    assert abs(delays.mean() - 0.07) < 0.001  # latency + jitter
    assert abs(delays.std() - 0.02) < 0.001  # jitter
    fixed = RadioModel(RadioConfig(latency_s=0.05), 9)
    assert {fixed.timing(1, 0, i) for i in idents(50)} == {(0.05, None)}
    none = RadioModel(RadioConfig(), 9)
    assert {none.timing(1, 0, i) for i in idents(50)} == {(0.0, None)}
    assert not none.delays and fixed.delays


def test_duplicates_at_the_configured_rate_and_after_the_original() -> None:
    model = RadioModel(RadioConfig(duplicate_probability=0.1, jitter_s=0.01), 4)
    timings = [model.timing(3, 1, i) for i in idents(N // 7 + 1)[:N]]
    copies = [(d, c) for d, c in timings if c is not None]
    assert abs(len(copies) / N - 0.1) < 0.01
    assert all(c >= d >= 0.0 for d, c in copies)
    assert any(c > d for d, c in copies)


def test_same_seed_same_verdicts_other_seed_others_and_order_does_not_matter() -> None:
    radio = RadioConfig(loss_probability=0.1, burst_loss_probability=0.15, mean_burst_length=6.0,
                        latency_s=0.02, jitter_s=0.03, duplicate_probability=0.05)
    # steps spanning more than one epoch of blocks, so fresh and cached block states both count
    steps = (EPOCH_BLOCKS + 2) * BLOCK // slots_per_step(2)
    ids = [i for i in idents(steps) if i[1] % 37 == 0 or i[1] > steps - 300]
    links = [(1, 0), (0, 1), (2, 0)]
    work = [(s, r, i) for s, r in links for i in ids]

    def verdicts(seed: int, order: list) -> dict:
        model = RadioModel(radio, seed)
        return {(s, r, i): model.verdict(s, r, i) for s, r, i in order}

    a = verdicts(1, work)
    shuffled = list(work)
    random.Random(0).shuffle(shuffled)
    assert verdicts(1, shuffled) == a
    assert verdicts(1, list(reversed(work))) == a
    other = verdicts(2, work)
    assert sum(other[k] != a[k] for k in work) > 0.5 * len(work)
    # the two directions of a link and different links are independent channels
    bursts = {link: [a[(*link, i)].lost == "burst" for i in ids] for link in links}
    assert bursts[(1, 0)] != bursts[(0, 1)] and bursts[(1, 0)] != bursts[(2, 0)]


def test_bad_parameters_are_refused_with_the_field_named() -> None:
    for kw, field in [
        ({"loss_probability": 1.5}, "loss_probability"),
        ({"jitter_s": -0.1}, "jitter_s"),
        ({"latency_s": float("nan")}, "latency_s"),
        ({"burst_loss_probability": 1.0}, "burst_loss_probability"),
        ({"burst_loss_probability": 0.5, "mean_burst_length": 1.5}, "mean_burst_length"),
        ({"mean_burst_length": 0.5}, "mean_burst_length"),
        ({"duplicate_probability": -0.01}, "duplicate_probability"),
    ]:
        with pytest.raises(ValueError, match=field):
            check_radio(RadioConfig(**kw))
        with pytest.raises(ValueError, match=field):
            LinkFilter(0, RadioConfig(**kw), seed=0)
    check_radio(RadioConfig(burst_loss_probability=0.5, mean_burst_length=2.0))  # independent


# ---------------------------------------------------------------- through the bus


def _bus(lockstep: bool, **radio) -> tuple[ReplayTransport, SwarmBus]:
    t = ReplayTransport(samples=[])
    cfg = dataclasses.replace(RadioConfig(range_m=100.0), **radio)
    bus = SwarmBus(t, "s", 0, link=LinkFilter(0, cfg, seed=0, lockstep=lockstep))
    bus.start()
    return t, bus


def _state(i: int, step: int, t_s: float) -> wire.AgentState:
    return wire.AgentState(i, t_s, np.array([float(i), 0.0]), np.zeros(2), "flying", step=step)


def _send(t: ReplayTransport, msg: object, seq: int) -> None:
    t.publish(wire.key_for("s", msg), wire.encode(msg, seq=seq))


def test_lockstep_delay_counts_in_simulated_time_and_waits_end_at_once() -> None:
    t, bus = _bus(True, latency_s=0.05)
    bus.publish(_state(0, 1, 0.2))
    _send(t, _state(1, 1, 0.2), 1)  # due at 0.25: held
    _send(t, wire.AdmmX(1, 0.2, 1, 0, np.ones((3, 2))), 2)
    t0 = time.monotonic()
    got, missed = bus.wait_states(1, {1}, 3.0)
    assert got == {} and missed == {1}
    got, missed = bus.wait_admm_x(1, 0, {1}, 3.0)
    assert got == {} and missed == {1}
    assert bus.wait_admm_x(1, 1, {1}, 0.05)[1] == {1}  # not sent (yet): the deadline applies
    assert time.monotonic() - t0 < 1.0
    assert 1 not in bus.latest_states()
    assert bus.counters["radio.delayed"] == 2
    bus.publish(_state(0, 1, 0.25))  # own simulated time reaches the due time: consumed
    assert bus.latest_states()[1].step == 1
    assert set(bus.wait_admm_x(1, 0, {1}, 0.0)[0]) == {1}
    _send(t, _state(1, 1, 0.2), 3)  # a late message already due when it arrives: at once
    assert bus.latest_states()[1].t_s == 0.2
    bus.close()


def test_a_later_x_dropped_does_not_make_an_earlier_one_count_as_lost() -> None:
    """The first x (to every vehicle) and the later ones (addressed) come on different keys,
    each on a callback thread of its own, so a later one can be handled first. Its drop says
    nothing of the earlier one: the wait still takes that one when it comes. (It counted as
    lost, and which x a lockstep wait took depended on thread timing.)"""
    t, bus = _bus(True, loss_probability=0.5)
    radio = bus.link.model if bus.link is not None else None
    assert radio is not None
    step = next(k for k in range(1, 500)
                if radio.lost(1, 0, (X, k, 1)) and not radio.lost(1, 0, (X, k, 0)))
    t_s = 0.2 * step
    bus.publish(_state(0, step, t_s))
    _send(t, _state(1, step, t_s), 1)
    result: dict[str, object] = {}
    waiter = threading.Thread(target=lambda: result.update(
        zip(("got", "missed"), bus.wait_admm_x(step, 0, {1}, 10.0), strict=True)))
    waiter.start()
    deadline = time.monotonic() + 5.0
    while not bus._waiters and time.monotonic() < deadline:  # the wait has begun
        time.sleep(0.001)
    _send(t, wire.AdmmX(1, t_s, step, 1, np.ones((3, 2)), recipients=(0,)), 3)  # dropped
    assert bus.counters["dropped_link.loss"] == 1
    waiter.join(0.5)  # (it returned within microseconds when the drop counted for it0 too)
    assert waiter.is_alive()
    _send(t, wire.AdmmX(1, t_s, step, 0, np.ones((3, 2))), 2)
    waiter.join(5.0)
    assert not waiter.is_alive()
    assert set(result["got"]) == {1} and result["missed"] == set()  # type: ignore[arg-type]
    # the dropped one itself counts as not coming: its wait ends at once
    t0 = time.monotonic()
    assert bus.wait_admm_x(step, 1, {1}, 10.0)[1] == {1}
    assert time.monotonic() - t0 < 1.0
    bus.close()


def test_lockstep_release_order_is_by_due_time_not_arrival() -> None:
    t, bus = _bus(True, jitter_s=0.05)
    bus.publish(_state(0, 0, 0.0))
    order: list[int] = []
    bus.on(wire.AdmmX, lambda m: order.append(m.iteration))
    link = bus.link
    assert link is not None
    due = {}
    for it in range(12):
        due[it] = 0.2 + link.timing(1, 0, ident=(X, 1, it))[0]
        _send(t, wire.AdmmX(1, 0.2, 1, it, np.ones((3, 2))), 10 + it)
    assert order == []
    bus.publish(_state(0, 5, 1.0))
    assert order == sorted(due, key=lambda it: due[it])
    assert order != sorted(order)  # the jitter reordered them
    bus.close()


def test_real_time_delay_is_wall_time_per_message_and_reorders() -> None:
    t, bus = _bus(False, latency_s=0.02, jitter_s=0.1)
    bus.publish(_state(0, 0, 0.0))
    link = bus.link
    assert link is not None
    order: list[int] = []
    done = threading.Event()

    def seen(m: wire.AdmmX) -> None:
        order.append(m.iteration)
        if len(order) == 8:
            done.set()

    bus.on(wire.AdmmX, seen)
    delays = {it: link.timing(1, 0, ident=(X, 0, it))[0] for it in range(8)}
    t0 = time.monotonic()
    for it in range(8):
        _send(t, wire.AdmmX(1, 0.0, 0, it, np.ones((3, 2))), 1 + it)
    assert done.wait(5.0)
    assert time.monotonic() - t0 >= max(delays.values()) - 0.01
    expected = sorted(delays, key=lambda it: delays[it])
    assert order == expected and expected != sorted(expected)
    bus.close()


@pytest.mark.parametrize("lockstep", [True, False])
def test_duplicates_are_counted_and_refused_by_the_replay_guard(lockstep: bool) -> None:
    t, bus = _bus(lockstep, duplicate_probability=0.5, latency_s=0.01)
    bus.publish(_state(0, 0, 0.0))
    for k in range(40):
        _send(t, _state(1, k, 0.2 * k), 1 + k)
        if lockstep:
            bus.publish(_state(0, k + 1, 0.2 * (k + 1)))
    own = 41 if lockstep else 1  # the bus hears its own states too (never filtered)
    assert bus.wait_for(lambda: bus.counters.get("consumed", 0) >= own + 40, 2.0)
    c = bus.counters
    assert c["consumed"] == own + 40 and c["radio.delayed"] == 40
    assert 8 < c["radio.duplicated"] < 32
    assert bus.wait_for(
        lambda: bus.counters.get("rejected_auth.replay", 0) == c["radio.duplicated"], 2.0
    )
    assert bus.counters["received"] == own + 40 + c["radio.duplicated"]
    assert bus.drops("radio") == {"delayed": 40, "duplicated": c["radio.duplicated"]}
    bus.close()


def test_burst_losses_are_counted_apart_from_independent_ones() -> None:
    t, bus = _bus(True, loss_probability=0.1, burst_loss_probability=0.2, mean_burst_length=4.0)
    for k in range(300):
        bus.publish(_state(0, k, 0.2 * k))
        _send(t, _state(1, k, 0.2 * k), 1 + k)
    drops = bus.drops("dropped_link")
    assert set(drops) == {"loss", "burst"}
    assert 30 < drops["burst"] < 90 and 10 < drops["loss"] < 45
    assert bus.counters["consumed"] == 300 + 300 - drops["loss"] - drops["burst"]  # + its own
    assert "radio.delayed" not in bus.counters  # no delay configured: consumed at once
    bus.close()
