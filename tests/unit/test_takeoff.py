"""Vehicles that start on the ground: the simulator's ground, takeoff and land model (as PX4
reports them), the onboard takeoff sequence step by step, and ``sim.start_on_ground`` in the
scenario."""

from __future__ import annotations

import math

import numpy as np
import pytest

from onboard import wire
from onboard.errors import ConfigError
from onboard.scenario import load_scenario
from onboard.takeoff import (
    MODE_GROUND,
    MODE_READY,
    MODE_TAKEOFF,
    LinkView,
    Phase,
    TakeoffSequence,
    all_started,
    health_of,
)
from sim_bridge.autopilot import (
    LANDED_IN_AIR,
    LANDED_LANDING,
    LANDED_ON_GROUND,
    LANDED_TAKEOFF,
    PREFLIGHT_DISARM_S,
    RESULT_ACCEPTED,
    RESULT_DENIED,
    TAKEOFF_CLIMB_MPS,
    AutopilotModel,
)

pytestmark = pytest.mark.unit


# ---------------------------------------------------------------- the simulator's model


def test_a_vehicle_on_the_ground_is_landed_and_does_not_move_armed_or_not() -> None:
    ap = AutopilotModel("px4", on_ground=True)
    assert ap.alt_m == 0.0 and not ap.armed and ap.landed_state == LANDED_ON_GROUND
    assert not ap.intent(0.0).active
    ap.arm(True, 0.0)
    ap.setpoint((1.0, 0.0), 0.0)
    assert ap.set_mode_px4(6, 0, 0.1).result == RESULT_ACCEPTED  # offboard on the ground
    assert ap.landed_state == LANDED_ON_GROUND and not ap.intent(0.1).active


def test_a_vehicle_starting_in_the_air_stays_as_before() -> None:
    ap = AutopilotModel("px4", altitude_m=5.0)
    assert ap.alt_m == 5.0 and ap.landed_state == LANDED_IN_AIR  # even before arming
    ap.arm(True, 0.0)
    assert ap.takeoff(0.0, 5.0).result == RESULT_ACCEPTED
    ap.update(1.0)
    assert ap.mode == "AUTO.TAKEOFF"
    ap.update(1.6)  # the short fixed phase of a takeoff from the air
    assert ap.mode == "AUTO.LOITER" and ap.alt_m == 5.0


def test_takeoff_from_the_ground_climbs_at_the_takeoff_speed_then_loiters() -> None:
    ap = AutopilotModel("px4", on_ground=True)
    assert ap.takeoff(0.0, 5.0).result == RESULT_DENIED  # not armed
    ap.arm(True, 1.0)
    assert ap.takeoff(1.0, 5.0).result == RESULT_ACCEPTED
    assert ap.landed_state == LANDED_TAKEOFF
    assert ap.intent(1.0).active and ap.intent(1.0).hold  # holds its position while climbing
    ap.update(2.0)
    assert ap.alt_m == pytest.approx(TAKEOFF_CLIMB_MPS) and ap.mode == "AUTO.TAKEOFF"
    ap.update(1.0 + 5.0 / TAKEOFF_CLIMB_MPS - 0.01)
    assert ap.mode == "AUTO.TAKEOFF" and ap.alt_m < 5.0
    assert ap.update(1.0 + 5.0 / TAKEOFF_CLIMB_MPS) == ["Takeoff complete"]
    assert ap.mode == "AUTO.LOITER" and ap.alt_m == 5.0 and ap.landed_state == LANDED_IN_AIR
    ap.update(60.0)
    assert ap.alt_m == 5.0 and ap.armed  # hovering: no preflight disarm up there


def test_takeoff_without_an_altitude_goes_to_the_default_and_a_silly_one_is_refused() -> None:
    ap = AutopilotModel("px4", on_ground=True)
    ap.arm(True, 0.0)
    assert ap.takeoff(0.0, 900.0).result == RESULT_DENIED
    assert ap.takeoff(0.0, math.nan).result == RESULT_ACCEPTED
    ap.update(30.0)
    assert ap.alt_m == 2.5 and ap.mode == "AUTO.LOITER"


def test_a_takeoff_below_the_minimum_altitude_is_raised_to_it() -> None:
    """PX4 raises a takeoff altitude below home + MIS_TAKEOFF_ALT (a stock client's param7 of 0
    AMSL is far below home) to that minimum instead of refusing it."""
    ap = AutopilotModel("px4", on_ground=True)
    ap.arm(True, 0.0)
    assert ap.takeoff(0.0, -488.0).result == RESULT_ACCEPTED
    ap.update(30.0)
    assert ap.alt_m == 2.5 and ap.mode == "AUTO.LOITER"


def test_land_descends_to_the_ground_and_disarms() -> None:
    ap = AutopilotModel("px4", on_ground=True)
    ap.arm(True, 0.0)
    ap.takeoff(0.0, 4.0)
    ap.update(10.0)
    ap.land(10.0)
    assert ap.landed_state == LANDED_LANDING
    ap.update(11.0)
    assert ap.alt_m == pytest.approx(2.0) and ap.armed
    assert "Landed, disarmed" in ap.update(12.0)
    assert ap.alt_m == 0.0 and not ap.armed and ap.landed_state == LANDED_ON_GROUND


def test_an_armed_vehicle_left_idle_on_the_ground_disarms_itself() -> None:
    ap = AutopilotModel("px4", on_ground=True)
    ap.arm(True, 0.0)
    ap.update(0.0)
    ap.update(PREFLIGHT_DISARM_S - 0.1)
    assert ap.armed
    assert ap.update(PREFLIGHT_DISARM_S) == ["Disarmed: no takeoff"]
    assert not ap.armed


# ---------------------------------------------------------------- the onboard sequence


def _view(ap: AutopilotModel) -> LinkView:
    return LinkView(ap.armed, ap.mode, ap.armed and ap.mode == "OFFBOARD", ap.alt_m)


def _fly_sequence(seq: TakeoffSequence, ap: AutopilotModel, t0: float, *,
                  refuse_first_arm: bool = False, t_end: float = 60.0
                  ) -> list[tuple[float, str]]:
    """Drive ``seq`` against the simulator's model at 50 Hz; the requests it made."""
    sent: list[tuple[float, str]] = []
    seq.start(t0)
    for k in range(int((t_end - t0) * 50)):
        t = t0 + k / 50
        ap.update(t)
        req = seq.step(t, _view(ap))
        if req is None:
            if seq.phase in (Phase.READY, Phase.FAILED):
                break
            continue
        sent.append((round(t, 3), req.kind if req.kind != "mode" else req.mode))
        if req.kind == "arm" and not (refuse_first_arm and len(sent) == 1):
            ap.arm(True, t)
        elif req.kind == "takeoff":
            ap.takeoff(t, req.alt_m)
        elif req.kind == "mode":
            ap.setpoint((0.0, 0.0), t)
            ap.set_mode_px4(6, 0, t)
    return sent


def test_px4_sequence_arms_takes_off_and_takes_offboard_only_up_there() -> None:
    ap = AutopilotModel("px4", on_ground=True)
    seq = TakeoffSequence("px4", 5.0)
    assert seq.state_mode == MODE_GROUND and seq.step(0.0, _view(ap)) is None  # no command yet
    sent = _fly_sequence(seq, ap, 2.0)
    assert [kind for _t, kind in sent] == ["arm", "takeoff", "OFFBOARD"]
    assert sent[0][0] == 2.0 and sent[1][0] == 2.02  # one request a position, no wall clock
    assert sent[2][0] >= 2.02 + 5.0 / TAKEOFF_CLIMB_MPS - 1e-9
    assert seq.phase is Phase.READY and seq.state_mode == MODE_READY
    assert ap.mode == "OFFBOARD" and ap.alt_m == 5.0 and seq.ready_s is not None


def test_a_request_the_autopilot_does_not_take_is_repeated_every_second() -> None:
    ap = AutopilotModel("px4", on_ground=True)
    seq = TakeoffSequence("px4", 5.0)
    sent = _fly_sequence(seq, ap, 0.0, refuse_first_arm=True)
    assert [kind for _t, kind in sent][:3] == ["arm", "arm", "takeoff"]
    assert sent[1][0] == pytest.approx(1.0)
    assert seq.phase is Phase.READY


def test_a_takeoff_that_does_not_happen_fails_in_bounded_time_and_says_why() -> None:
    ap = AutopilotModel("px4", on_ground=True)
    seq = TakeoffSequence("px4", 5.0, timeout_s=8.0)
    seq.start(0.0)
    for k in range(600):  # the autopilot never arms
        t = k / 50
        seq.step(t, _view(ap))
        if seq.phase is Phase.FAILED:
            break
    assert seq.phase is Phase.FAILED and 8.0 < t <= 8.05
    assert "arming" in seq.error and "disarmed" in seq.error and "0.00 m of 5 m" in seq.error
    assert seq.state_mode == MODE_GROUND


def _state(i: int, step: int, mode: str) -> wire.AgentState:
    return wire.AgentState(sender=i, t_s=step * 0.2, pos_m=np.zeros(2), vel_mps=np.zeros(2),
                           mode=mode, health=health_of(mode), step=step)


def test_the_mission_starts_once_every_vehicle_taking_off_is_ready() -> None:
    assert health_of(MODE_READY) == wire.HEALTH_OK
    assert health_of(MODE_TAKEOFF) & wire.HEALTH_NOT_IN_CONTROL
    assert health_of(MODE_GROUND) & wire.HEALTH_NOT_IN_CONTROL
    ready = {1: _state(1, 7, MODE_READY), 2: _state(2, 7, MODE_READY)}
    assert all_started(MODE_READY, ready, 7)
    assert not all_started(MODE_TAKEOFF, ready, 7)  # not this one
    assert not all_started(MODE_READY, {**ready, 3: _state(3, 7, MODE_TAKEOFF)}, 7)
    assert not all_started(MODE_READY, {**ready, 3: _state(3, 6, MODE_READY)}, 7)  # old news
    # a vehicle the takeoff was not for stays on the ground; the others go without it
    assert all_started(MODE_READY, {**ready, 3: _state(3, 7, MODE_GROUND)}, 7)
    assert all_started(MODE_READY, {}, 7)


# ---------------------------------------------------------------- the scenario


def test_start_on_ground_is_a_validated_sim_option() -> None:
    assert load_scenario("tower").sim.start_on_ground is False
    assert load_scenario("tower", overrides=("sim.start_on_ground=true",)).sim.start_on_ground
    with pytest.raises(ConfigError, match=r"sim.start_on_ground = 'yes': expected true or false"):
        load_scenario("tower", overrides=("sim.start_on_ground='yes'",))
    with pytest.raises(ConfigError, match=r"sim.start_on_ground = True: expected false with "
                                          r"sim.autopilot = 'ardupilot'"):
        load_scenario("tower", overrides=("sim.start_on_ground=true", "sim.autopilot=ardupilot"))
