"""Operator commands: the wire messages, the vehicle's gate (forged, replayed, stale, re-sent
commands), the core's hold and resume, and the ground station's parsing."""

from __future__ import annotations

import dataclasses

import msgpack
import numpy as np
import pytest

from groundstation.commands import CommandSpec, parse_command, parse_vehicles
from onboard import wire
from onboard.auth import SwarmKey
from onboard.commands import CommandGate, next_cmd_seq
from onboard.core import AgentCore
from onboard.errors import ConfigError, DecodeError
from onboard.scenario import load_scenario

pytestmark = pytest.mark.unit

KEY = SwarmKey(b"unit-test-swarm-key-0123456789")
OTHER = SwarmKey(b"another-swarm-key-9876543210xx")


def _cmd(kind: str = "hold", seq: int = 100, **kw) -> wire.Command:
    return wire.Command(sender=wire.GROUND_ID, t_s=1.0, cmd_seq=seq, kind=kind, **kw)


# ---------------------------------------------------------------- wire


@pytest.mark.parametrize("signed", [False, True])
def test_command_and_ack_round_trip(signed: bool) -> None:
    key = KEY if signed else None
    c = _cmd("goto", 7, targets=(0, 3), goal_m=np.array([40.0, 10.0]), formation="line",
             apply_step=125)
    dec = wire.decode(wire.encode(c, seq=5, key=key), key=key)
    assert dec.authenticated is signed
    m = dec.msg
    assert isinstance(m, wire.Command)
    assert (m.cmd_seq, m.kind, m.targets, m.formation, m.apply_step) == (7, "goto", (0, 3),
                                                                        "line", 125)
    np.testing.assert_array_equal(m.goal_m, [40.0, 10.0])
    a = wire.CommandAck(sender=3, t_s=2.0, cmd_seq=7, accepted=True, step=10)
    assert wire.decode(wire.encode(a, seq=1, key=key), key=key).msg == a


def test_command_keys() -> None:
    c = _cmd()
    key = wire.key_for("tower", c)
    assert key == wire.key_command("tower") == "swarm/tower/gs/cmd"
    parsed = wire.parse_key(key)
    assert parsed.kind == wire.KIND_COMMAND and wire.key_matches_message(parsed, c)
    a = wire.CommandAck(4, 0.0, 7, True)
    ak = wire.key_for("tower", a)
    assert ak == "swarm/tower/agent/4/cmd_ack"
    assert wire.parse_key(ak) == wire.ParsedKey("tower", wire.KIND_COMMAND_ACK, 4)
    assert not wire.key_matches_message(wire.parse_key("swarm/tower/agent/5/cmd_ack"), a)
    assert wire.sub_keys("tower")[wire.KIND_COMMAND_ACK] == "swarm/tower/agent/*/cmd_ack"


def test_command_validation() -> None:
    with pytest.raises(wire.EncodeError):
        wire.encode(_cmd("explode"), seq=1)
    with pytest.raises(wire.EncodeError):
        wire.encode(_cmd(goal_m=np.array([np.nan, 0.0])), seq=1)
    with pytest.raises(wire.EncodeError):  # only the ground station commands
        wire.encode(dataclasses.replace(_cmd(), sender=2), seq=1)
    with pytest.raises(wire.EncodeError):
        wire.encode(_cmd(seq=0), seq=1)
    # a kind this version does not know is refused on decode too
    signed, _ = msgpack.unpackb(wire.encode(_cmd(), seq=1), raw=False)
    h = msgpack.unpackb(signed, raw=False)
    h[5][1] = "explode"
    with pytest.raises(DecodeError) as e:
        wire.decode(wire.seal(msgpack.packb(h, use_bin_type=True)))
    assert e.value.reason == "range"


def test_inputs_of_an_older_vehicle_decode_without_a_command() -> None:
    """Telemetry inputs of before the command field (7 entries) decode with command_seq 0."""
    inputs = wire.UpdateInputs(alive=(1,), states=((1, 0.2),), xs=((),), duals=((),),
                               epoch=2, command_seq=9)
    tel = wire.Telemetry(sender=0, t_s=0.2, step=1, mode="flying", pos_m=np.zeros(2),
                         vel_mps=np.zeros(2), plan_m=np.zeros((3, 2)), neighbours=(),
                         group_id=0, epoch=2, prediction_ms=0, coordination_ms=0, waiting_ms=0,
                         update_ms=0, primal_residual=0, dual_residual=0, fitness_deg=0,
                         solver_status="converged", slack=0, arrived=False, inputs=inputs)
    signed, _ = msgpack.unpackb(wire.encode(tel, seq=1), raw=False)
    h = msgpack.unpackb(signed, raw=False)
    assert h[5][13][7] == 9
    del h[5][13][7]
    got = wire.decode(wire.seal(msgpack.packb(h, use_bin_type=True))).msg.inputs
    assert got == dataclasses.replace(inputs, command_seq=0)


# ---------------------------------------------------------------- the vehicle's gate


def test_gate_accepts_answers_and_flies_from_apply_step() -> None:
    gate = CommandGate(2, key=KEY)
    cmd, ack = gate.judge(wire.encode(_cmd("hold", 100, apply_step=40), seq=1, key=KEY),
                          step=35, t_s=7.0)
    assert cmd is not None and ack is not None
    assert (ack.sender, ack.cmd_seq, ack.accepted, ack.step) == (2, 100, True, 35)
    assert gate.due(39) is None and gate.due(40).cmd_seq == 100
    gate.judge(wire.encode(_cmd("resume", 101, apply_step=60), seq=2, key=KEY))
    assert gate.due(59).kind == "hold" and gate.due(60).kind == "resume"
    assert gate.snapshot()["commands.accepted"] == 2


def test_forged_command_is_refused_and_counted() -> None:
    gate = CommandGate(0, key=KEY)
    forged = wire.encode(_cmd("land", 100), seq=1, key=OTHER)  # signed under another key
    assert gate.judge(forged) == (None, None)
    unsigned = wire.encode(_cmd("land", 101), seq=2)
    assert gate.judge(unsigned) == (None, None)
    c = gate.snapshot()
    assert c["rejected_auth.command_bad_tag"] == 1
    assert c["rejected_auth.command_unsigned"] == 1
    assert gate.due(10**6) is None and gate.newest == 0


def test_replayed_command_is_refused_and_counted_resend_is_answered() -> None:
    gate = CommandGate(1, key=KEY)
    genuine = wire.encode(_cmd("hold", 100), seq=11, key=KEY)
    assert gate.judge(genuine)[0] is not None
    # the same payload again: a replay, refused without an answer
    assert gate.judge(genuine) == (None, None)
    # the ground station sending the same command again in a new envelope: answered, not flown
    cmd, ack = gate.judge(wire.encode(_cmd("hold", 100), seq=12, key=KEY))
    assert cmd is None and ack is not None and ack.accepted
    # a resume, then the recorded hold replayed after it: still refused, the resume stands
    gate.judge(wire.encode(_cmd("resume", 101), seq=13, key=KEY))
    assert gate.judge(genuine) == (None, None)
    assert gate.due(0).kind == "resume"
    c = gate.snapshot()
    assert c["rejected_auth.command_replay"] == 2
    assert c["commands.resent"] == 1 and c["commands.accepted"] == 2


def test_out_of_order_command_is_refused_as_stale() -> None:
    gate = CommandGate(1, key=KEY)
    gate.judge(wire.encode(_cmd("resume", 200), seq=1, key=KEY))
    cmd, ack = gate.judge(wire.encode(_cmd("hold", 150), seq=2, key=KEY))
    assert cmd is None and ack is not None and not ack.accepted and ack.reason == "stale"
    assert gate.snapshot()["rejected_auth.command_stale"] == 1
    assert gate.due(0).cmd_seq == 200


def test_command_for_other_vehicles_is_ignored() -> None:
    gate = CommandGate(4, key=None)
    assert gate.judge(wire.encode(_cmd("hold", 5, targets=(0, 1)), seq=1)) == (None, None)
    assert gate.judge(wire.encode(_cmd("hold", 6, targets=(4,)), seq=2))[0] is not None
    assert gate.snapshot()["commands.not_mine"] == 1


def test_command_seqs_increase() -> None:
    a = next_cmd_seq(10)
    b = next_cmd_seq(5)
    assert b > a


# ---------------------------------------------------------------- the core


def _core() -> AgentCore:
    return AgentCore(0, load_scenario("tower"))


def _begin(core: AgentCore, k: int, pos, vel, command=None) -> None:
    core.begin_update(k, k * core.cfg.ts_s, np.asarray(pos, float), np.asarray(vel, float),
                      None, command)


def test_core_hold_steers_to_the_braking_point_and_resume_returns_to_the_slot() -> None:
    core = _core()
    core.took_control()
    slot = core.mission.destination_m.copy()
    _begin(core, 40, [5.0, 1.0], [2.0, 0.0], _cmd("hold", 100, apply_step=40))
    assert core.held and core.mode == "holding" and core.command_seq == 100
    # braking at 2 m/s^2 from 2 m/s stops 1 m on
    np.testing.assert_allclose(core.planner.goal_m, [6.0, 1.0])
    core._phase = core._phase.__class__.IDLE  # next update (the phases are tested elsewhere)
    _begin(core, 60, [6.0, 1.0], [0.0, 0.0], _cmd("resume", 101, apply_step=60))
    assert not core.held and core.mode == "flying"
    np.testing.assert_allclose(core.planner.goal_m, slot)


def test_core_flies_a_command_only_from_its_step_and_once() -> None:
    core = _core()
    core.took_control()
    _begin(core, 10, [0.0, 0.0], [1.0, 0.0], _cmd("hold", 100, apply_step=12))
    assert not core.held and core.command_seq == 0
    core._phase = core._phase.__class__.IDLE
    _begin(core, 12, [0.4, 0.0], [1.0, 0.0], _cmd("hold", 100, apply_step=12))
    assert core.held and core.command_seq == 100
    point = core.hold_point_m.copy()
    core._phase = core._phase.__class__.IDLE
    _begin(core, 13, [0.6, 0.0], [0.5, 0.0], _cmd("hold", 100, apply_step=12))
    np.testing.assert_array_equal(core.hold_point_m, point)  # the same command: no new point


# ---------------------------------------------------------------- ground-station parsing


def test_parse_command_and_vehicles() -> None:
    assert parse_command("hold") == CommandSpec("hold")
    assert parse_command("goto 40 10") == CommandSpec("goto", (40.0, 10.0))
    assert parse_command("goto 40 -2 line").formation == "line"
    for bad in ("", "explode", "goto 1", "goto a b", "hold now"):
        with pytest.raises(ConfigError):
            parse_command(bad)
    assert parse_vehicles("3,1,1") == (1, 3) and parse_vehicles(None) == ()
    with pytest.raises(ConfigError):
        parse_vehicles("1,x")


# ---------------------------------------------------------------- the controller's goto


def test_goto_becomes_the_next_epoch_at_the_new_goal() -> None:
    from groundstation.controller import ControllerCore
    from tests.unit.test_allocator_controller import feed_step

    sc = load_scenario("tower")
    core = ControllerCore(sc, views_from="group")
    pos = {i: p for i, p in enumerate(sc.start_positions() + np.array([5.0, 0.0]))}
    feed_step(core, 0, [range(6)], pos)
    assert core.process() == []
    goal = np.array([20.0, 10.0])
    assert core.on_command(_cmd("goto", 300, goal_m=goal, apply_step=6))
    assert not core.on_command(_cmd("goto", 299, goal_m=goal))  # older: ignored
    assert not core.on_command(_cmd("hold", 301))  # not the controller's
    delay = sc.planner.assignment_delay_steps
    k = 1
    out: list[wire.Assignment] = []
    while not out and k < 20:
        feed_step(core, k, [range(6)], pos)
        out = core.process()
        k += 1
    assert out and core.epoch == 1
    assert k - 1 + delay >= 6  # not before its vehicles could fly it from step 6
    assert {a.apply_step for a in out} == {max(6, k - 1 + delay)}
    centre = np.mean([a.destination_m for a in out], axis=0)
    np.testing.assert_allclose(centre, goal, atol=1e-6)
    assert {a.receiver for a in out} == set(range(6))
    assert core.events[-1].kind == "goto"
    # return: the start formation's centre
    assert core.on_command(_cmd("return", 302))
    feed_step(core, k, [range(6)], pos, epoch=1)
    back = core.process()
    np.testing.assert_allclose(np.mean([a.destination_m for a in back], axis=0),
                               sc.vehicles.formation.center, atol=1e-6)


def test_launch_cmd_option_round_trips() -> None:
    from sim_bridge.cli import build_launch_parser, launch_options
    from sim_bridge.launcher import CommandAt, LaunchOptions, command_text, parse_command_at

    c = parse_command_at("goto 40 10@25")
    assert (c.spec.kind, c.spec.goal_m, c.t_s) == ("goto", (40.0, 10.0), 25.0)
    opts = LaunchOptions(scenario="tower", commands=(parse_command_at("hold@8"), c,
                                                     CommandAt(CommandSpec("land"), 30.0)))
    back = launch_options(build_launch_parser().parse_args(opts.to_argv()))
    assert [(x.spec, x.t_s) for x in back.commands] == [(x.spec, x.t_s) for x in opts.commands]
    assert command_text(c.spec) == "goto 40.0 10.0"
    for bad in ("hold", "hold@-1", "explode@3", "goto 1@2", "hold@x"):
        with pytest.raises(ConfigError):
            parse_command_at(bad)


def test_issuer_names_the_unanswered_commands_due_by_a_step() -> None:
    """What a lockstep launcher holds its clock for: the vehicles that have not answered a
    command flown from a step not after the one about to come."""
    from groundstation.commands import CommandIssuer
    from onboard.recording import ReplayTransport

    shared = ReplayTransport(samples=[])
    issuer = CommandIssuer(shared, "swarm", key=KEY, seq_start=0)
    issuer.start()
    gates = {i: CommandGate(i, key=KEY) for i in range(3)}
    deaf = {2}  # a vehicle whose answers do not come yet

    def on_cmd(_key: str, payload: bytes) -> None:
        for i, gate in gates.items():
            _c, ack = gate.judge(payload, step=8, t_s=1.6)
            if ack is not None and i not in deaf:
                shared.publish(wire.key_command_ack("swarm", i), wire.encode(ack, seq=1, key=KEY))

    shared.subscribe(wire.key_command("swarm"), on_cmd)
    hold = issuer.issue(CommandSpec("hold"), {0, 1, 2}, apply_step=10, t_s=2.0)
    now = issuer.issue(CommandSpec("resume"), {0, 1, 2}, apply_step=-1, t_s=2.0)
    assert issuer.unanswered(9) == {}  # not due yet; one flown at once is never waited for
    assert issuer.unanswered(10) == {hold.command.cmd_seq: {2}}
    deaf.clear()
    assert issuer.resend_due(now=1e12) == 2  # both re-sent: vehicle 2 answers now
    assert issuer.unanswered(10) == {} and not now.missing
    assert gates[2].due(10).cmd_seq == now.command.cmd_seq
    issuer.close()
