"""The radio hold: a vehicle that hears too few of the vehicles in its radio reach brakes to a
hold and flies on when it hears them again; one whose messages stop coming but that should be
in reach is still avoided. Three real cores (real planner) over the in-memory swarm of
``test_agent_core``."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from onboard import wire
from onboard.core import RADIO_MIN_SAMPLES, RADIO_SILENCE_SAMPLES, AgentCore, HeardShare
from onboard.replay import verify
from onboard.scenario import load_scenario

from .test_agent_core import SC, Swarm, _assert_plan_ok, _recording

pytestmark = pytest.mark.unit


def test_heard_share_judges_the_newest_samples_of_recent_updates() -> None:
    hs = HeardShare(max_samples=10, min_samples=4, max_steps=5)
    hs.add(0, 2, 2)
    assert hs.share() is None  # 2 samples: no verdict
    hs.add(1, 2, 0)
    assert hs.share() == pytest.approx(0.5)
    for k in range(2, 6):
        hs.add(k, 2, 0)
    # the newest 10 samples (steps 1..5) only: step 0's two heard ones are gone
    assert hs.share() == 0.0
    hs.add(6, 0, 0)
    hs.add(12, 3, 3)  # steps up to 7 are older than max_steps: forgotten
    assert hs.share() is None
    hs.add(13, 3, 0)
    assert hs.share() == pytest.approx(0.5)
    hs.clear()
    assert hs.share() is None
    with pytest.raises(ValueError, match="heard 3 of 2"):
        hs.add(14, 2, 3)
    with pytest.raises(ValueError, match="min_samples"):
        HeardShare(max_samples=3, min_samples=4)


def _deaf(first: int, end: int):
    """Vehicle 0 and the others stop hearing each other (every kind) at steps first..end-1."""
    def drop(_kind: str, s: int, r: int, k: int, _it: int) -> bool:
        return first <= k < end and (s == 0) != (r == 0) and wire.GROUND_ID not in (s, r)
    return drop


#: the share heard on its own (no verdict on a silence of a few updates)
SC_SHARE = dataclasses.replace(SC, planner=dataclasses.replace(SC.planner, radio_silence_updates=0))


def _first(sw: Swarm, steps: range, held: bool) -> int | None:
    """Update ``sw`` over ``steps``; the first step after which vehicle 0's radio hold is
    ``held`` (None: never)."""
    found = None
    for k in steps:
        sw.update(k)
        if found is None and sw.cores[0].radio_held == held:
            found = k
    return found


def _flying(sw: Swarm) -> Swarm:
    for c in sw.cores:
        c.took_control()
    return sw


def test_a_vehicle_that_hears_none_in_reach_brakes_to_a_hold_and_flies_on_when_it_hears_again():
    """The share heard on its own (the silence rule off: it would hold sooner, see below)."""
    deaf_from, deaf_to = 2, 20
    sw = _flying(Swarm(SC_SHARE, drop=_deaf(deaf_from, deaf_to)))
    # vehicle 0 expects 1 and 2 (two samples an update) and hears neither from step 2 on
    hold_step = _first(sw, range(deaf_to), held=True)
    # the share falls below radio_hold_share once the window has its samples
    heard = 2 * deaf_from  # steps 0 .. deaf_from - 1 (at step 0 as not heard yet, at start)
    first = next(k for k in range(deaf_from, deaf_to)
                 if 2 * (k + 1) >= RADIO_MIN_SAMPLES
                 and heard / (2 * (k + 1)) < SC.planner.radio_hold_share)
    assert hold_step == first
    core = sw.cores[0]
    assert core.held and core.mode == "holding"
    assert sw.states[deaf_to - 1][0].health & wire.HEALTH_RADIO_HOLD
    plan = core.plan
    assert plan is not None and np.all(np.isfinite(plan.positions_m))
    assert np.linalg.norm(plan.velocities_mps[-1]) < 1e-6  # braking to rest
    # the others hear each other: half of what they expect, no hold
    for i in (1, 2):
        assert not sw.cores[i].radio_held and sw.cores[i].mode == "flying"
    # the radio is back: it flies on once the share reaches radio_resume_share
    resumed = _first(sw, range(deaf_to, deaf_to + 40), held=False)
    assert resumed is not None and resumed > deaf_to
    assert not core.held and core.mode == "flying"
    assert not sw.states[deaf_to + 39][0].health & wire.HEALTH_RADIO_HOLD
    for i in range(3):
        _assert_plan_ok(SC, sw.telemetry[deaf_to + 39][i])
    # the decisions follow from the recorded inputs: replay reproduces the updates (all but
    # the last, as in test_agent_core)
    assert verify(SC_SHARE, _recording(sw, 0), tol=0.0) == (deaf_to + 39, None)


def test_a_vehicle_deaf_from_the_start_holds_and_the_others_fly_on():
    """Vehicle 0 hears no one from its first update: no vehicle was ever heard, yet it expects
    those whose start position is in reach, and holds as soon as the window has its samples
    (before, it expected no one and flew blind). The others miss only vehicle 0: no hold. The
    share heard on its own (the silence rule off)."""
    sw = _flying(Swarm(SC_SHARE, drop=_deaf(0, 60)))
    hold_step = _first(sw, range(20), held=True)
    first = next(k for k in range(20) if 2 * (k + 1) >= RADIO_MIN_SAMPLES)
    assert hold_step == first
    core = sw.cores[0]
    assert not core.heard_at and core.held and core.mode == "holding"
    for i in (1, 2):
        assert 0 not in sw.cores[i].heard_at
        assert not sw.cores[i].radio_held and sw.cores[i].mode == "flying"
    # past the first updates the expectation of the never-heard ends: the hold stays (no
    # verdict on no samples), it is not judged over
    for k in range(20, 60):
        sw.update(k)
    assert core.radio_held and core.held
    assert verify(SC_SHARE, _recording(sw, 0), tol=0.0) == (59, None)


def test_a_silent_vehicle_that_should_be_in_reach_is_still_avoided_where_its_plan_goes():
    keep = SC.planner.keep_neighbour_steps
    sw = Swarm(drop=_deaf(2, 40))
    sw.run(2 + keep + 3)
    core = sw.cores[1]
    assert 0 not in core.heard  # unheard beyond the window ...
    assert 0 in core.planner._others  # ... and still in its separation rows
    # with the memory set to nothing, it is dropped as before
    import dataclasses
    sc = dataclasses.replace(SC, planner=dataclasses.replace(SC.planner, unheard_avoid_s=0.0))
    sw0 = Swarm(sc, drop=_deaf(2, 40)).run(2 + keep + 3)
    assert 0 not in sw0.cores[1].heard and 0 not in sw0.cores[1].planner._others


def test_an_operator_resume_ends_a_radio_hold() -> None:
    sw = _flying(Swarm(drop=_deaf(2, 60)))
    k = 0
    while not sw.cores[0].radio_held:
        sw.update(k)
        k += 1
        assert k < 40
    core = sw.cores[0]
    resume = wire.Command(sender=wire.GROUND_ID, t_s=k * SC.planner.ts_s, cmd_seq=1,
                          kind="resume", targets=(), goal_m=np.zeros(2), formation="",
                          apply_step=k)
    core.begin_update(k, k * SC.planner.ts_s, sw.pos[0].copy(), sw.vel[0].copy(), None, resume)
    assert not core.radio_held and not core.held and core.mode == "flying"
    assert core.heard_share.share() is None  # judged afresh


def test_a_vehicle_that_sees_everyone_gone_at_once_holds_and_flies_on_when_they_are_back():
    """Vehicle 0's link is cut at steps 5..11: it hears no one, and the others' liveliness is
    gone for it at once (as Zenoh drops a link it cannot reach within its lease, about as fast
    as the share heard falls). With no one alive there is no one to expect, so the share heard
    cannot judge it; two of two vehicles gone together is judged its own link: it holds at the
    cut's first update. The others see only vehicle 0 gone (one of two: no hold) and avoid it
    as a lost vehicle. Once the link is back it flies on on what it hears after the cut."""
    cut_from, cut_to = 5, 12

    def alive(i: int, k: int) -> set[int]:
        if not cut_from <= k < cut_to:
            return {0, 1, 2}
        return {0} if i == 0 else {1, 2}

    sw = _flying(Swarm(drop=_deaf(cut_from, cut_to), alive=alive))
    core = sw.cores[0]
    hold_step = _first(sw, range(cut_to), held=True)
    assert hold_step == cut_from
    assert core.held and core.mode == "holding"
    assert sw.states[cut_to - 1][0].health & wire.HEALTH_RADIO_HOLD
    assert np.linalg.norm(core.plan.velocities_mps[-1]) < 1e-6  # braking to rest
    for i in (1, 2):
        assert not sw.cores[i].radio_held and sw.cores[i].mode == "flying"
        assert 0 in sw.cores[i].lost_agents
    resumed = _first(sw, range(cut_to, cut_to + 30), held=False)
    # judged anew after the cut: the window's RADIO_MIN_SAMPLES (two samples an update)
    assert resumed is not None and cut_to < resumed <= cut_to + RADIO_MIN_SAMPLES // 2 + 1
    assert not core.held and core.mode == "flying"
    for i in range(3):
        _assert_plan_ok(SC, sw.telemetry[cut_to + 29][i])
    assert sw.telemetry[cut_to + 29][0].counters["radio_hold.isolated"] == 1
    assert verify(SC, _recording(sw, 0), tol=0.0) == (cut_to + 29, None)


def test_a_few_vehicles_gone_is_not_taken_for_a_dead_link():
    """One of two vehicles gone (a process that died): the remaining ones fly on."""
    def alive(i: int, k: int) -> set[int]:
        return {0, 1, 2} if k < 5 else {0, 1}

    def drop(_kind: str, s: int, r: int, k: int, _it: int) -> bool:
        return k >= 5 and 2 in (s, r)

    sw = _flying(Swarm(drop=drop, alive=alive)).run(10)
    for i in (0, 1):
        assert not sw.cores[i].radio_held and sw.cores[i].mode == "flying"
        assert 2 in sw.cores[i].lost_agents


def test_a_silence_counts_its_updates_and_samples_and_anything_heard_ends_it() -> None:
    core = AgentCore(0, SC)
    n = SC.planner.radio_silence_updates
    assert n == 3 and RADIO_SILENCE_SAMPLES == 16
    # 11 vehicles in reach: the updates decide (3); 2 in reach: the samples (8 updates)
    assert [core._silent(11, 0) for _ in range(4)] == [False, False, True, True]
    assert not core._silent(11, 1)  # one heard: the silence is over
    assert [core._silent(2, 0) for _ in range(8)] == [False] * 7 + [True]
    assert not core._silent(0, 0)  # no one expected: no silence either
    assert [core._silent(5, 0) for _ in range(4)] == [False, False, False, True]
    off = AgentCore(0, dataclasses.replace(
        SC, planner=dataclasses.replace(SC.planner, radio_silence_updates=0)))
    assert not any(off._silent(11, 0) for _ in range(50))


SC4 = load_scenario("tower", count=4)


def test_a_vehicle_that_hears_no_one_for_a_few_updates_holds_long_before_the_share_falls():
    """Four vehicles; vehicle 0 stops hearing the others at step 4 while their liveliness stays
    (the transport has not dropped the links): three live vehicles in reach unheard, 16 samples
    after six updates, so it holds at step 9. The share heard alone would still count the
    first updates' samples and hold only about 18 updates into the silence. The others miss
    only vehicle 0: no hold. The radio back, it flies on on what it hears after the silence."""
    deaf_from, deaf_to = 4, 16
    sw = _flying(Swarm(SC4, drop=_deaf(deaf_from, deaf_to)))
    core = sw.cores[0]
    hold_step = _first(sw, range(deaf_to), held=True)
    assert hold_step == deaf_from + math.ceil(RADIO_SILENCE_SAMPLES / 3) - 1
    assert core.held and core.mode == "holding"
    assert np.linalg.norm(core.plan.velocities_mps[-1]) < 1e-6  # braking to rest
    for i in (1, 2, 3):
        assert not sw.cores[i].radio_held and sw.cores[i].mode == "flying"
    resumed = _first(sw, range(deaf_to, deaf_to + 20), held=False)
    # the silence's samples were dropped: RADIO_MIN_SAMPLES heard ones (three an update) do
    assert resumed is not None and deaf_to < resumed <= deaf_to + math.ceil(RADIO_MIN_SAMPLES / 3)
    assert not core.held and core.mode == "flying"
    for i in range(4):
        _assert_plan_ok(SC4, sw.telemetry[deaf_to + 19][i])
    assert sw.telemetry[deaf_to + 19][0].counters["radio_hold.silence"] == 1
    assert not any(k.startswith("radio_hold.") for k in sw.telemetry[deaf_to + 19][1].counters)
    assert verify(SC4, _recording(sw, 0), tol=0.0) == (deaf_to + 19, None)
    # the share alone: no hold yet where the silence rule held
    alone = dataclasses.replace(SC4, planner=dataclasses.replace(SC4.planner,
                                                                 radio_silence_updates=0))
    sw = _flying(Swarm(alone, drop=_deaf(deaf_from, deaf_to)))
    sw.run(deaf_to)
    assert not sw.cores[0].radio_held


def test_a_silence_of_vehicles_not_heard_lately_is_left_to_the_share():
    """Vehicle 0 stops hearing 1 and 2 at step 2 (as if they had gone behind a radio blocker:
    alive, and in reach where their old plans end) and 3 at step 12. From step 12 no one is
    heard, but only 3 was heard within RADIO_SILENCE_RECENT_S: one sample an update, which
    the 1.5 s run out before 16. So the silence rule does not hold it; the share heard does,
    later, having weighed the whole window. Counting 1 and 2 as well, the silence rule held
    at step 17 (three samples an update)."""
    def drop(_kind: str, s: int, r: int, k: int, _it: int) -> bool:
        if wire.GROUND_ID in (s, r) or 0 not in (s, r):
            return False
        other = r if s == 0 else s
        return k >= (2 if other in (1, 2) else 12)

    sw = _flying(Swarm(SC4, drop=drop))
    hold_step = _first(sw, range(30), held=True)
    counters = sw.telemetry[29][0].counters
    assert counters.get("radio_hold.share") == 1 and "radio_hold.silence" not in counters
    assert hold_step is not None and hold_step > 12 + math.ceil(RADIO_SILENCE_SAMPLES / 3) - 1
