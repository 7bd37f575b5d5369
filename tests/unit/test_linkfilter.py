"""Link emulation drops exactly what the geometry says (range, radio-blocking tower), nothing else."""

from __future__ import annotations

import dataclasses
import threading
import time

import numpy as np
import pytest

from onboard import wire
from onboard.planner.geometry import segment_intersects_rect
from onboard.recording import ReplayTransport
from onboard.scenario import RadioConfig, load_scenario
from onboard.transport import bus as bus_module
from onboard.transport.bus import SwarmBus
from onboard.transport.linkfilter import LinkFilter, loss_draw
from onboard.world import Obstacle

pytestmark = pytest.mark.unit


# ---------------------------------------------------------------- an independent oracle


def _orient(a, b, c) -> float:
    return (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])


def _segments_cross(p, q, r, s) -> bool:
    d1, d2 = _orient(r, s, p), _orient(r, s, q)
    d3, d4 = _orient(p, q, r), _orient(p, q, s)
    return (d1 * d2 < 0) and (d3 * d4 < 0)


def _inside(poly: np.ndarray, p) -> bool:
    return all(_orient(poly[k], poly[(k + 1) % 4], p) > 0 for k in range(4))  # CCW corners


def oracle_blocked(p0, p1, ob: Obstacle, t_s: float) -> bool:
    poly = ob.corners_at(t_s)
    if _inside(poly, p0) or _inside(poly, p1):
        return True
    return any(_segments_cross(p0, p1, poly[k], poly[(k + 1) % 4]) for k in range(4))


def oracle(own, other, blockers, range_m: float, t_s: float) -> str | None:
    if np.linalg.norm(np.asarray(other) - own) > range_m:
        return "range"
    if any(oracle_blocked(own, other, ob, t_s) for ob in blockers):
        return "blocked"
    return None


def _clear_of_boundaries(p0, p1, obstacles, t_s: float, margin: float = 1e-6) -> bool:
    """Skip configurations that graze a corner or an edge, where 'touching' is a convention."""
    for ob in obstacles:
        poly = ob.corners_at(t_s)
        for k in range(4):
            a, b = poly[k], poly[(k + 1) % 4]
            for p in (p0, p1):
                if abs(_orient(a, b, p)) / np.linalg.norm(b - a) < margin:
                    return False
            if abs(_orient(p0, p1, a)) / max(np.linalg.norm(p1 - p0), 1e-12) < margin:
                return False
    return True


# ---------------------------------------------------------------- geometry


def test_segment_box_basic_cases() -> None:
    box = Obstacle(0, np.array([0.0, 0.0]), np.array([2.0, 2.0]))
    assert segment_intersects_rect(box, 0.0, np.array([-5.0, 0.0]), np.array([5.0, 0.0]))
    assert not segment_intersects_rect(box, 0.0, np.array([-5.0, 1.5]), np.array([5.0, 1.5]))
    assert segment_intersects_rect(box, 0.0, np.array([0.0, 0.0]), np.array([0.1, 0.1]))  # inside
    assert not segment_intersects_rect(box, 0.0, np.array([-5.0, 0.0]), np.array([-2.0, 0.0]))  # short
    rotated = Obstacle(1, np.array([0.0, 0.0]), np.array([2.0, 2.0]), rotation_rad=np.pi / 4)
    # 45-degree box reaches sqrt(2) along the axes
    assert segment_intersects_rect(rotated, 0.0, np.array([-5.0, 1.3]), np.array([5.0, 1.3]))
    assert not segment_intersects_rect(box, 0.0, np.array([-5.0, 1.3]), np.array([5.0, 1.3]))
    moving = Obstacle(
        2, np.array([0.0, 10.0]), np.array([2.0, 2.0]), velocity_mps=np.array([0.0, -1.0])
    )
    seg = (np.array([-5.0, 0.0]), np.array([5.0, 0.0]))
    assert not segment_intersects_rect(moving, 0.0, *seg)
    assert segment_intersects_rect(moving, 10.0, *seg)


def test_segment_box_matches_oracle_on_random_cases() -> None:
    rng = np.random.default_rng(7)
    checked = 0
    for _ in range(3000):
        ob = Obstacle(
            0,
            rng.uniform(-3, 3, 2),
            rng.uniform(0.5, 4, 2),
            rotation_rad=float(rng.uniform(-np.pi, np.pi)),
            velocity_mps=rng.uniform(-1, 1, 2),
        )
        t_s = float(rng.uniform(0, 2))
        p0, p1 = rng.uniform(-8, 8, 2), rng.uniform(-8, 8, 2)
        if not _clear_of_boundaries(p0, p1, [ob], t_s):
            continue
        assert segment_intersects_rect(ob, t_s, p0, p1) == oracle_blocked(p0, p1, ob, t_s)
        checked += 1
    assert checked > 2900


# ---------------------------------------------------------------- through the bus


def tower_world() -> tuple[wire.WorldMsg, RadioConfig]:
    sc = load_scenario("tower")
    obstacles = (
        *sc.obstacles_at_start(),
        # a non-blocking obstacle must never cut a link
        Obstacle(9, np.array([5.0, -6.0]), np.array([4.0, 4.0]), blocks_radio=False),
    )
    world = wire.WorldMsg(
        wire.SIM_ID,
        0.0,
        np.array(sc.world.bottom_left),
        np.array(sc.world.top_right),
        obstacles,
    )
    return world, sc.radio


def test_bus_link_filter_drops_exactly_what_geometry_says() -> None:
    world, radio = tower_world()
    radio = dataclasses.replace(radio, loss_probability=0.0, latency_s=0.0)
    blockers = [o for o in world.obstacles if o.blocks_radio]
    assert blockers, "the tower scenario has a radio-blocking tower"
    rng = np.random.default_rng(11)
    t = ReplayTransport(samples=[])
    link = LinkFilter(0, radio, seed=3)
    bus = SwarmBus(t, "tower", 0, link=link, seq_start=0)
    bus.start()
    t.publish(wire.key_world("tower"), wire.encode(world, seq=1))
    assert bus.latest_world() is not None

    expected: dict[str, int] = {"range": 0, "blocked": 0}
    consumed = 0
    seq = 1
    step = 0
    while step < 400:
        own = rng.uniform([-8, -15], [40, 15])
        other = rng.uniform([-8, -15], [40, 15])
        if not _clear_of_boundaries(own, other, blockers, 0.0):
            continue
        step += 1
        bus.publish(wire.AgentState(0, 0.0, own, np.zeros(2), "flying", step=step))
        sender = 1 + step % 5
        seq += 1
        payload = wire.encode(
            wire.AgentState(sender, 0.0, other, np.zeros(2), "flying", step=step), seq=seq
        )
        t.publish(wire.key_state("tower", sender), payload)
        verdict = oracle(own, other, blockers, radio.range_m, 0.0)
        got = bus.latest_states().get(sender)
        if verdict is None:
            consumed += 1
            assert got is not None and got.step == step, (own, other)
        else:
            expected[verdict] += 1
            assert got is None or got.step != step, (own, other, verdict)
    assert bus.drops("dropped_link") == {k: v for k, v in expected.items() if v}
    assert expected["range"] > 20 and expected["blocked"] > 5 and consumed > 100
    assert link.counters["consumed"] >= consumed


def test_positions_come_from_admm_x_and_unknown_is_dropped(monkeypatch) -> None:
    monkeypatch.setattr(bus_module, "PENDING_MAX_S", 0.1)
    world, radio = tower_world()
    t = ReplayTransport(samples=[])
    link = LinkFilter(0, dataclasses.replace(radio, loss_probability=0.0), seed=0)
    bus = SwarmBus(t, "tower", 0, link=link)
    bus.start()
    t.publish(wire.key_world("tower"), wire.encode(world, seq=1))
    entry = wire.AdmmDual(2, 0, 0.0, 1, 0, np.zeros((3, 2)), np.zeros((3, 2)))
    duals = wire.AdmmDuals(2, 0.0, 1, 0, (entry,))
    t.publish(wire.key_admm_duals("tower", 2), wire.encode(duals, seq=1))
    assert bus.drops("dropped_link") == {}  # held back: positions may still come
    t0 = time.monotonic()
    assert bus.wait_admm_duals(1, 0, {2}, 2.0) == ({}, {2})
    assert 0.1 <= time.monotonic() - t0 < 1.0
    assert bus.drops("dropped_link") == {"unknown_position": 1}
    bus.publish(wire.AgentState(0, 0.0, np.array([10.0, 0.0]), np.zeros(2), "flying"))
    plan = np.array([[18.0, 0.0], [19.0, 0.0], [20.0, 0.0]])  # first point behind the tower
    t.publish(wire.key_admm_x("tower", 2), wire.encode(wire.AdmmX(2, 0.0, 1, 0, plan), seq=2))
    t.publish(wire.key_admm_duals("tower", 2), wire.encode(duals, seq=3))
    assert bus.drops("dropped_link")["blocked"] == 2  # x and the duals that followed it
    plan2 = plan + np.array([0.0, 5.0])  # beside the tower: visible
    t.publish(wire.key_admm_x("tower", 2), wire.encode(wire.AdmmX(2, 0.0, 1, 1, plan2), seq=4))
    got, missed = bus.wait_admm_x(1, 1, {2}, 0.0)
    assert set(got) == {2} and not missed


def test_service_senders_and_self_are_never_filtered() -> None:
    link = LinkFilter(0, RadioConfig(range_m=1.0), seed=0)
    assert link.allows(wire.GROUND_ID, 1) is None
    assert link.allows(wire.SIM_ID, 1) is None
    assert link.allows(0, 1) is None
    assert link.allows(5, 1) == "unknown_position"


def test_loss_is_deterministic_and_order_independent() -> None:
    radio = RadioConfig(range_m=100.0, loss_probability=0.3)
    idents = [(2, step, it) for step in range(200) for it in range(3)]

    def run(order: list[tuple[int, int, int]]) -> dict[tuple[int, int, int], str | None]:
        f = LinkFilter(0, radio, seed=42)
        f.set_own_position(np.zeros(2))
        f.observe(1, np.array([1.0, 0.0]))
        return {i: f.allows(1, 0, ident=i) for i in order}

    a = run(idents)
    b = run(list(reversed(idents)))
    assert a == b
    lost = sum(1 for v in a.values() if v == "loss")
    assert 0.25 < lost / len(a) < 0.35
    assert loss_draw(42, 1, 0, (2, 3, 0)) == loss_draw(42, 1, 0, (2, 3, 0))
    assert loss_draw(42, 1, 0, (2, 3, 0)) != loss_draw(43, 1, 0, (2, 3, 0))


def test_latency_delays_delivery() -> None:
    radio = RadioConfig(range_m=100.0, latency_s=0.15)
    t = ReplayTransport(samples=[])
    bus = SwarmBus(t, "s", 0, link=LinkFilter(0, radio, seed=0))
    bus.start()
    bus.publish(wire.AgentState(0, 0.0, np.zeros(2), np.zeros(2), "flying"))
    arrived = threading.Event()
    bus.on(wire.AgentState, lambda m: arrived.set() if m.sender == 1 else None)
    t0 = time.monotonic()
    t.publish(
        wire.key_state("s", 1),
        wire.encode(wire.AgentState(1, 0.0, np.ones(2), np.zeros(2), "x"), seq=1),
    )
    assert 1 not in bus.latest_states()
    assert arrived.wait(2.0)
    assert time.monotonic() - t0 >= 0.15
    bus.close()


def test_bad_radio_config_is_refused() -> None:
    with pytest.raises(ValueError, match="range_m"):
        LinkFilter(0, RadioConfig(range_m=0.0), seed=0)
    with pytest.raises(ValueError, match="loss_probability"):
        LinkFilter(0, RadioConfig(loss_probability=1.5), seed=0)


def test_waits_do_not_run_into_the_deadline_for_link_dropped_messages() -> None:
    world, radio = tower_world()
    t = ReplayTransport(samples=[])
    bus = SwarmBus(
        t, "tower", 0, link=LinkFilter(0, dataclasses.replace(radio, loss_probability=0.0), seed=0)
    )
    bus.start()
    t.publish(wire.key_world("tower"), wire.encode(world, seq=1))
    bus.publish(wire.AgentState(0, 0.0, np.array([10.0, 0.0]), np.zeros(2), "flying", step=4))
    behind = np.array([18.0, 0.0])  # the tower (14, 0) is between
    visible = np.array([10.0, 5.0])
    t.publish(
        wire.key_state("tower", 2),
        wire.encode(wire.AgentState(2, 0.0, behind, np.zeros(2), "f", step=4), seq=1),
    )
    t.publish(
        wire.key_state("tower", 3),
        wire.encode(wire.AgentState(3, 0.0, visible, np.zeros(2), "f", step=4), seq=1),
    )
    t.publish(
        wire.key_admm_x("tower", 2), wire.encode(wire.AdmmX(2, 0.0, 4, 1, behind[None, :]), seq=2)
    )
    t0 = time.monotonic()
    got, missed = bus.wait_states(4, {2, 3}, 5.0)
    assert set(got) == {3} and missed == {2}
    got, missed = bus.wait_admm_x(4, 1, {2}, 5.0)
    assert got == {} and missed == {2}
    got, missed = bus.wait_group_reports(4, {2}, 0.05)  # nothing known: the deadline applies
    assert missed == {2}
    assert time.monotonic() - t0 < 1.0
    # (4, 0) precedes the dropped (4, 1): lost at once; (5, 0) is unknown: the deadline applies
    t1 = time.monotonic()
    assert bus.wait_admm_x(4, 0, {2}, 5.0)[1] == {2}
    assert time.monotonic() - t1 < 1.0
    t1 = time.monotonic()
    assert bus.wait_admm_x(5, 0, {2}, 0.1)[1] == {2}
    assert time.monotonic() - t1 >= 0.1


def _tower_bus(**kw) -> tuple[ReplayTransport, SwarmBus]:
    world, radio = tower_world()
    t = ReplayTransport(samples=[])
    link = LinkFilter(0, dataclasses.replace(radio, loss_probability=0.0, **kw), seed=0)
    bus = SwarmBus(t, "tower", 0, link=link)
    bus.start()
    t.publish(wire.key_world("tower"), wire.encode(world, seq=1))
    return t, bus


def _send(t: ReplayTransport, msg: object, seq: int) -> None:
    t.publish(wire.key_for("tower", msg), wire.encode(msg, seq=seq))


def st(i: int, pos, step: int) -> wire.AgentState:
    return wire.AgentState(i, 0.2 * step, np.asarray(pos, float), np.zeros(2), "flying", step=step)


@pytest.mark.parametrize("order", ["own_first", "peer_first", "x_before_state"])
def test_verdict_uses_positions_of_the_same_step_whatever_the_arrival_order(order: str) -> None:
    """At step 1 the receiver sits behind the tower from the peer, at step 2 it has moved out of
    the shadow: messages of step 2 are consumed however they interleave with its own state."""
    t, bus = _tower_bus()
    peer_pos = np.array([18.0, 0.0])
    bus.publish(st(0, [10.0, 0.0], 1))  # step 1: the tower (14, 0) is in between
    _send(t, st(2, peer_pos, 1), 1)
    assert bus.drops("dropped_link") == {"blocked": 1}
    x2 = wire.AdmmX(2, 0.4, 2, 0, np.vstack([peer_pos, peer_pos]))
    if order == "own_first":
        bus.publish(st(0, [10.0, 6.0], 2))
        _send(t, st(2, peer_pos, 2), 2)
        _send(t, x2, 3)
    elif order == "peer_first":
        _send(t, st(2, peer_pos, 2), 2)
        _send(t, x2, 3)
        assert 2 not in bus.latest_states() or bus.latest_states()[2].step != 2  # held back
        bus.publish(st(0, [10.0, 6.0], 2))
    else:
        bus.publish(st(0, [10.0, 6.0], 2))
        _send(t, x2, 3)  # overtook the peer's state of step 2: held until it is known
        _send(t, st(2, peer_pos, 2), 2)
    got, missed = bus.wait_states(2, {2}, 0.0)
    assert set(got) == {2} and not missed
    got, missed = bus.wait_admm_x(2, 0, {2}, 0.0)
    assert set(got) == {2} and not missed
    assert bus.drops("dropped_link") == {"blocked": 1}


def test_held_back_messages_are_judged_after_a_deadline(monkeypatch) -> None:
    monkeypatch.setattr(bus_module, "PENDING_MAX_S", 0.1)
    t, bus = _tower_bus()
    bus.publish(st(0, [10.0, 6.0], 1))
    _send(t, st(2, [18.0, 0.0], 1), 1)
    _send(t, st(2, [18.0, 0.0], 2), 2)  # our own state of step 2 never comes
    t0 = time.monotonic()
    got, missed = bus.wait_states(2, {2}, 2.0)
    assert set(got) == {2} and not missed  # judged on the newest positions after 0.1 s
    assert 0.1 <= time.monotonic() - t0 < 1.0


def test_message_before_own_position_is_known_is_held_not_dropped() -> None:
    t, bus = _tower_bus()
    _send(t, st(3, [10.0, 5.0], 0), 1)  # we have not published anything yet
    assert 3 not in bus.latest_states()
    bus.publish(st(0, [10.0, 0.0], 0))
    got, missed = bus.wait_states(0, {3}, 0.0)
    assert set(got) == {3} and not missed
    assert bus.drops("dropped_link") == {}
