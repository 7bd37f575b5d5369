"""The launcher's lockstep tick gate: a scripted command goes out at its lead and holds the
clock at its step until every live, reachable vehicle has answered; a vehicle killed meanwhile
is not waited for, and a command unanswered past ``sim.lockstep_timeout_s`` is given up."""

from __future__ import annotations

import pytest

from groundstation.commands import CommandIssuer
from onboard import wire
from onboard.commands import CommandGate
from onboard.recording import ReplayTransport
from onboard.scenario import load_scenario
from sim_bridge import launcher as launcher_mod
from sim_bridge.launcher import Launcher, LaunchOptions, parse_command_at

pytestmark = pytest.mark.unit


def _launcher(tmp_path, deaf: set[int], timeout_s: float = 60.0) -> Launcher:
    sc = load_scenario("empty", count=3, overrides=[f"sim.lockstep_timeout_s={timeout_s}"])
    options = LaunchOptions(scenario="empty", count=3, out=tmp_path, lockstep=True,
                            commands=(parse_command_at("hold@2"),))
    lau = Launcher(sc, options, tmp_path)
    shared = ReplayTransport(samples=[])
    lau.issuer = CommandIssuer(shared, sc.swarm_id, key=None, seq_start=0)
    lau.issuer.start()
    gates = {i: CommandGate(i) for i in range(3)}

    def on_cmd(_key: str, payload: bytes) -> None:  # the vehicles: judge and answer
        for i, gate in gates.items():
            _c, ack = gate.judge(payload)
            if ack is not None and i not in deaf:
                shared.publish(wire.key_command_ack(sc.swarm_id, i), wire.encode(ack, seq=1))

    shared.subscribe(wire.key_command(sc.swarm_id), on_cmd)
    lau._vehicle_alive = lambda i: i not in lau.killed  # every process alive but the killed
    return lau


def test_a_command_holds_the_clock_at_its_step_until_every_live_vehicle_answered(tmp_path):
    deaf = {2}
    lau = _launcher(tmp_path, deaf)
    assert lau._lockstep_tick(0.95) and not lau.issuer.issued  # before its lead: not sent
    assert lau._lockstep_tick(1.0)  # sent 1 s early, for step 10 (t = 2 s)
    (item,) = lau.issuer.issued.values()
    assert item.command.apply_step == 10 and item.missing == {2}
    assert lau._lockstep_tick(1.95)  # its step has not come: the clock runs
    assert not lau._lockstep_tick(2.0)  # vehicle 2 has not answered: hold
    lau.killed.add(2)  # killed meanwhile: no longer waited for
    assert lau._lockstep_tick(2.0) and lau._commands_given_up == set()


def test_a_command_unanswered_past_the_lockstep_timeout_is_given_up(tmp_path, monkeypatch):
    lau = _launcher(tmp_path, deaf={1}, timeout_s=5.0)
    now = [100.0]
    monkeypatch.setattr(launcher_mod.time, "monotonic", lambda: now[0])
    assert lau._lockstep_tick(1.0)
    assert not lau._lockstep_tick(2.0)
    now[0] += 4.0
    assert not lau._lockstep_tick(2.0)  # still within the timeout
    now[0] += 2.0
    assert lau._lockstep_tick(2.0)  # given up, named, and not waited for again
    (seq,) = lau.issuer.issued
    assert lau._commands_given_up == {seq}
    assert lau._lockstep_tick(2.05)
