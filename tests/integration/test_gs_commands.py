"""``swarm-gs cmd`` over real Zenoh on loopback: vehicles' command channels (a SwarmBus each, as
the onboard process has) answer; the CLI waits for the answers and names who is missing; a
forged command and a replayed genuine one are refused and counted by the vehicles."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import pytest

from groundstation.cli import main as gs_main
from onboard import wire
from onboard.auth import SwarmKey, write_key_file
from onboard.commands import CommandChannel
from onboard.scenario import load_scenario
from onboard.transport.bus import SwarmBus
from onboard.transport.zenoh_transport import ZenohTransport, mesh_endpoints
from tests.integration.gs_fake_swarm import wait_until

pytestmark = pytest.mark.integration

BASE = 12400  # this file's port plan: BASE + vehicle id, BASE + 105 for the CLI (extra1)
N = 3


@contextlib.contextmanager
def vehicles(ids, key: SwarmKey | None, base: int = BASE) -> Iterator[dict[int, CommandChannel]]:
    sc = load_scenario("tower", count=N)
    opened = []
    chans: dict[int, CommandChannel] = {}
    try:
        for i in ids:
            listen, connect = mesh_endpoints(base, N, i, include_services=False)
            t = ZenohTransport.open(listen=listen, connect=connect)
            bus = SwarmBus(t, sc.swarm_id, i, key=key, subscribe_admm=False)
            bus.start()
            ch = CommandChannel(bus, i)
            ch.start()
            opened.append((ch, bus, t))
            chans[i] = ch
        yield chans
    finally:
        for ch, bus, t in opened:
            ch.close()
            bus.close()
            t.close()


def _cli(*args: str, key_file=None, base: int = BASE) -> list[str]:
    argv = ["cmd", *args, "--scenario", "tower", "-n", str(N), "--zenoh-base-port", str(base),
            "--log-level", "WARNING"]
    return argv + (["--key", str(key_file)] if key_file else ["--insecure"])


def test_hold_is_answered_by_every_vehicle(tmp_path, capsys) -> None:
    key_file = write_key_file(tmp_path / "swarm.key")
    key = SwarmKey.from_file(key_file)
    with vehicles(range(N), key) as chans:
        assert gs_main(_cli("hold", "--timeout", "20", key_file=key_file)) == 0
        out = capsys.readouterr().out
        assert "hold" in out and "acknowledged by [0, 1, 2]" in out
        for i, ch in chans.items():
            due = ch.due(0)
            assert due is not None and due.kind == "hold", i
            assert ch.counters["commands.accepted"] == 1
        assert gs_main(_cli("resume", "--timeout", "20", key_file=key_file)) == 0
        assert all(ch.due(0).kind == "resume" for ch in chans.values())


def test_a_vehicle_that_does_not_answer_is_named(tmp_path, capsys) -> None:
    key_file = write_key_file(tmp_path / "swarm.key")
    with vehicles((0, 1), SwarmKey.from_file(key_file), base=BASE + 200) as chans:
        code = gs_main(_cli("land", "--vehicles", "0,2", "--timeout", "3", key_file=key_file,
                            base=BASE + 200))
        err = capsys.readouterr().err
        assert code == 1
        assert "MISSING [2]" in err and "acknowledged by [0]" in err
        assert chans[0].due(0).kind == "land"
        assert chans[1].due(0) is None and chans[1].counters["commands.not_mine"] >= 1


def test_forged_and_replayed_commands_are_refused_and_counted(tmp_path, capsys) -> None:
    key_file = write_key_file(tmp_path / "swarm.key")
    forged_file = write_key_file(tmp_path / "forger.key")
    base = BASE + 400
    sc = load_scenario("tower", count=N)
    with vehicles((0,), SwarmKey.from_file(key_file), base=base) as chans:
        # signed under the wrong key: refused, no answer, counted
        assert gs_main(_cli("hold", "--vehicles", "0", "--timeout", "4", key_file=forged_file,
                            base=base)) == 1
        assert "MISSING [0]" in capsys.readouterr().err
        wait_until(lambda: chans[0].counters.get("rejected_auth.command_bad_tag", 0) >= 1,
                   5.0, "the forgery refused")
        assert chans[0].due(0) is None
        # a genuine command, captured as it came over the network to vehicle 0 (a tap of its
        # own could miss it: the CLI's session may reach the vehicle before it reaches the tap,
        # on a loaded machine) and sent again as it was by another peer
        captured: list[bytes] = []
        sub = chans[0].bus.transport.subscribe(wire.key_command(sc.swarm_id),
                                               lambda _k, p: captured.append(p))
        listen, connect = mesh_endpoints(base, N, "extra2", include_services=False)
        tap = ZenohTransport.open(listen=listen, connect=connect)
        try:
            assert gs_main(_cli("hold", "--vehicles", "0", "--timeout", "20", key_file=key_file,
                                base=base)) == 0
            wait_until(lambda: captured, 10.0, "the genuine command at vehicle 0")
            assert chans[0].due(0).kind == "hold"
            assert gs_main(_cli("resume", "--vehicles", "0", "--timeout", "20",
                                key_file=key_file, base=base)) == 0
            replayed = captured[0]

            def replay_refused() -> bool:  # sent again until the tap's link is up and it lands
                tap.publish(wire.key_command(sc.swarm_id), replayed)
                return chans[0].counters.get("rejected_auth.command_replay", 0) >= 1

            wait_until(replay_refused, 20.0, "the replay refused")
            assert chans[0].due(0).kind == "resume"  # the replayed hold changed nothing
        finally:
            sub.close()
            tap.close()
