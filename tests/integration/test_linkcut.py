"""The link cut of ``swarm-sim launch --blackout``: a TCP relay on loopback that closes what it
carries and refuses new connections until restored; with a real Zenoh router and two clients
(ports 13980-13981), the relayed client's liveliness token goes for the other and the other's
for it, and both come back once the link is restored."""

from __future__ import annotations

import socket
import threading
import time

import pytest

from groundstation.router import Router, router_config
from onboard.errors import ConfigError
from onboard.transport.zenoh_transport import open_transport, router_endpoint
from sim_bridge.launcher import LaunchOptions
from sim_bridge.linkcut import BlackoutSpec, LinkRelay, parse_blackout

pytestmark = pytest.mark.integration

BASE = 13880  # the router on BASE + 101 (the simulator's port of the plan)


class _Echo:
    """A TCP server on loopback that sends back what it gets."""

    def __init__(self) -> None:
        self.server = socket.create_server(("127.0.0.1", 0))
        self.port = self.server.getsockname()[1]
        threading.Thread(target=self._loop, daemon=True).start()

    def _loop(self) -> None:
        while True:
            try:
                c, _ = self.server.accept()
            except OSError:
                return
            threading.Thread(target=self._echo, args=(c,), daemon=True).start()

    @staticmethod
    def _echo(c: socket.socket) -> None:
        with c:
            while data := c.recv(4096):
                c.sendall(data)


def _roundtrip(port: int, payload: bytes) -> socket.socket:
    s = socket.create_connection(("127.0.0.1", port), timeout=5.0)
    s.sendall(payload)
    got = b""
    while len(got) < len(payload):
        chunk = s.recv(4096)
        assert chunk, "closed by the relay"
        got += chunk
    assert got == payload
    return s


def _closed(s: socket.socket) -> bool:
    try:
        return s.recv(1) == b""
    except (ConnectionResetError, TimeoutError):
        return True


def test_the_relay_carries_cuts_refuses_and_restores() -> None:
    echo = _Echo()
    relay = LinkRelay(("127.0.0.1", echo.port), name="test")
    try:
        assert relay.endpoint == f"tcp/127.0.0.1:{relay.port}"
        s = _roundtrip(relay.port, b"x" * 100_000)
        relay.cut()
        assert relay.is_cut and _closed(s)
        late = socket.create_connection(("127.0.0.1", relay.port), timeout=5.0)
        assert _closed(late)  # accepted, then closed at once while cut
        relay.restore()
        _roundtrip(relay.port, b"back").close()
        assert relay.counters["cuts"] == 1 and relay.counters["refused"] == 1
        assert relay.counters["accepted"] == 2 and relay.counters["bytes"] >= 200_008
    finally:
        relay.close()
        echo.server.close()


def test_a_silenced_relay_holds_bytes_back_and_delivers_them_when_restored() -> None:
    echo = _Echo()
    relay = LinkRelay(("127.0.0.1", echo.port), name="test")
    try:
        s = _roundtrip(relay.port, b"before")
        relay.silence()
        assert relay.is_cut
        s.sendall(b"held")
        s.settimeout(0.3)
        with pytest.raises(TimeoutError):
            s.recv(16)  # nothing comes back while silenced ...
        relay.restore()
        s.settimeout(5.0)
        got = b""
        while len(got) < 4:
            got += s.recv(16)
        assert got == b"held"  # ... and nothing was lost
        assert relay.counters["silences"] == 1 and relay.counters["cuts"] == 0
        s.close()
    finally:
        relay.close()
        echo.server.close()


def _wait(cond, timeout_s: float = 15.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.02)
    return True


def test_a_cut_link_takes_the_liveliness_tokens_both_ways_and_restoring_brings_them_back():
    ep = router_endpoint(BASE)
    port = int(ep.rsplit(":", 1)[1])
    seen: dict[str, dict[str, bool]] = {"a": {}, "b": {}}
    with Router(router_config(None, [ep], lease_ms=1000)):
        relay = LinkRelay(("127.0.0.1", port), name="link-a")
        a = open_transport(config_file=None, base_port=BASE, count=2, role=0,
                           router=relay.endpoint)
        b = open_transport(config_file=None, base_port=BASE, count=2, role=1, router=ep)
        try:
            a.declare_liveliness("linkcut/alive/a")
            b.declare_liveliness("linkcut/alive/b")
            a.subscribe_liveliness("linkcut/alive/*",
                                   lambda k, up: seen["a"].__setitem__(k.rsplit("/", 1)[1], up))
            b.subscribe_liveliness("linkcut/alive/*",
                                   lambda k, up: seen["b"].__setitem__(k.rsplit("/", 1)[1], up))
            assert _wait(lambda: seen["a"].get("b") is True and seen["b"].get("a") is True)
            t0 = time.monotonic()
            relay.cut()
            assert _wait(lambda: seen["a"].get("b") is False and seen["b"].get("a") is False)
            gone_s = time.monotonic() - t0
            assert gone_s < 5.0  # the router drops the closed link at once, not at lease end
            relay.restore()  # the client reconnects by itself (Zenoh's connect retry)
            assert _wait(lambda: seen["a"].get("b") is True and seen["b"].get("a") is True)
        finally:
            a.close()
            b.close()
            relay.close()


def test_blackout_arguments_are_checked() -> None:
    assert parse_blackout("3@10+5") == BlackoutSpec(3, 10.0, 5.0)
    assert parse_blackout("0@0.5+0.25").end_s == 0.75
    assert parse_blackout("3@10+5/silent") == BlackoutSpec(3, 10.0, 5.0, silent=True)
    assert str(BlackoutSpec(3, 10.0, 5.0, silent=True)) == "3@10.0+5.0/silent"
    for bad in ("3@10", "x@1+2", "3@-1+2", "3@1+0", "3@1+inf", "3@1+2/loud"):
        with pytest.raises(ConfigError, match="--blackout"):
            parse_blackout(bad)
    spec = BlackoutSpec(1, 2.0, 3.0)
    with pytest.raises(ConfigError, match="blackouts"):
        LaunchOptions(blackouts=(spec,), router=False)
    with pytest.raises(ConfigError, match="one blackout per vehicle"):
        LaunchOptions(blackouts=(spec, BlackoutSpec(1, 9.0, 1.0)))
    assert "--blackout" in LaunchOptions(blackouts=(spec,)).to_argv()
