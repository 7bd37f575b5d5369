"""The hostile peer against a real vehicle process: the drops are counted, the vehicle flies on.

One ``python -m onboard.cli`` process flies the one-vehicle ``empty`` scenario against the
simulator in this process, whose world goes out through a SwarmBus here (the simulator's place
in the port plan). The hostile peer joins the mesh, listens, and sends its mix of random,
bit-flipped, truncated, oversized, replayed and forged messages. Without a key (``--insecure``)
the checksum of unsigned payloads still refuses every bit flip; with the swarm key every forged
message is refused too: the bus here sees each payload it consumed, and none is a hostile one.

Ports: MAVLink 18700-18719, Zenoh 18800-18920 and 19000-19120.
"""

from __future__ import annotations

import contextlib
import hashlib
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from onboard import wire
from onboard.auth import SwarmKey
from onboard.scenario import load_scenario
from onboard.transport.base import DataCallback, LivelinessCallback, Subscription, Token
from onboard.transport.bus import SwarmBus
from onboard.transport.zenoh_transport import ZenohTransport, mesh_endpoints
from sim_bridge.hostile import ATTACK_CLASSES, HostileConfig, HostilePeer

pytestmark = pytest.mark.integration

KEY_HEX = "0f1e2d3c4b5a69788796a5b4c3d2e1f00112233445566778"
ATTACK_S = 4.0


class Tap:
    """A Transport that remembers, per delivering thread, the payload being handled, so that a
    bus callback knows which exact bytes it consumed."""

    def __init__(self, inner: ZenohTransport) -> None:
        self.inner = inner
        self.local = threading.local()

    def publish(self, key: str, payload: bytes) -> None:
        self.inner.publish(key, payload)

    def subscribe(self, key_expr: str, callback: DataCallback) -> Subscription:
        def tapped(key: str, payload: bytes) -> None:
            self.local.payload = payload
            callback(key, payload)

        return self.inner.subscribe(key_expr, tapped)

    def declare_liveliness(self, key: str) -> Token:
        return self.inner.declare_liveliness(key)

    def subscribe_liveliness(self, key_expr: str, callback: LivelinessCallback) -> Subscription:
        return self.inner.subscribe_liveliness(key_expr, callback)

    def close(self) -> None:
        self.inner.close()


@dataclass
class Flight:
    bus: SwarmBus
    proc: subprocess.Popen
    log_path: Path
    zenoh_base: int
    swarm_id: str
    consumed: set[bytes]  # sha256 of every payload the bus here consumed

    def telemetry(self) -> wire.Telemetry | None:
        return self.bus.latest_telemetry().get(0)

    def wait_step_beyond(self, step: int, timeout_s: float) -> wire.Telemetry:
        ok = self.bus.wait_for(lambda: (self.telemetry() or _NO_STEP).step > step, timeout_s)
        assert ok, f"vehicle stuck at step {step}; its log:\n{self.log_tail()}"
        tel = self.telemetry()
        assert tel is not None
        return tel

    def log_tail(self) -> str:
        return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-15:])


@dataclass(frozen=True)
class _NoStep:
    step: int = -1


_NO_STEP = _NoStep()


def _digest(payload: bytes) -> bytes:
    return hashlib.sha256(payload).digest()


@contextlib.contextmanager
def one_vehicle(tmp: Path, mav_base: int, zenoh_base: int, key_file: Path | None) -> Iterator[Flight]:
    from sim_bridge.simulator import Simulator

    sc = load_scenario("empty", count=1, overrides=(f"sim.base_port={mav_base}",))
    listen, connect = mesh_endpoints(zenoh_base, 1, "sim")
    tap = Tap(ZenohTransport.open(listen=listen, connect=connect))
    key = SwarmKey.load(key_file, warn_if_missing=False)
    bus = SwarmBus(tap, sc.swarm_id, wire.SIM_ID, subscribe_admm=False, key=key)
    consumed: set[bytes] = set()

    def on_consumed(_msg: object) -> None:
        consumed.add(_digest(tap.local.payload))

    for cls in wire.MESSAGE_TYPES:
        bus.on(cls, on_consumed)
    bus.start()
    sim = Simulator(sc, lockstep=False, world_publisher=bus.publish, base_port=mav_base)
    sim.start()
    log_path = tmp / "onboard0.log"
    argv = [sys.executable, "-m", "onboard.cli", "--id", "0", "--scenario", "empty", "-n", "1",
            "--set", f"sim.base_port={mav_base}", "--zenoh-base-port", str(zenoh_base),
            "--log-level", "WARNING"]
    argv += ["--key", str(key_file)] if key_file is not None else ["--insecure"]
    with open(log_path, "wb") as fh:
        proc = subprocess.Popen(argv, stdout=fh, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL)
    flight = Flight(bus, proc, log_path, zenoh_base, sc.swarm_id, consumed)
    try:
        flight.wait_step_beyond(5, 90.0)
        yield flight
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        sim.stop()
        bus.close()
        tap.close()


def _group_total(counters: dict[str, int], group: str) -> int:
    return sum(v for k, v in counters.items() if k.startswith(group + "."))


def test_open_vehicle_counts_the_garbage_and_flies_on(tmp_path: Path) -> None:
    """No key: the vehicle process counts the malformed and replayed messages, keeps running and
    keeps consuming (its control steps go on, through the attack and after it); the command line
    prints what it sent per class. Only the classes an open swarm can refuse are sent first (bit
    flips among them: an unsigned payload's checksum no longer matches); then forgeries alone,
    which it takes (a forger computes the checksum like any sender)."""
    zbase = 18800
    with one_vehicle(tmp_path, 18700, zbase, None) as fl:
        before = fl.telemetry()
        assert before is not None
        refusable = ("random", "bitflip", "truncated", "oversized", "replay")
        argv = [sys.executable, "-m", "sim_bridge.hostile", "--swarm-id", fl.swarm_id,
                "--zenoh-base-port", str(zbase), "--agents", "1", "--rate", "150",
                "--duration", str(ATTACK_S), "--seed", "7", "--listen", "0.5",
                "--listen-timeout", "20", "--classes", ",".join(refusable),
                "--log-level", "WARNING"]
        out = subprocess.run(argv, capture_output=True, text=True, timeout=60,
                             stdin=subprocess.DEVNULL)
        assert out.returncode == 0, out.stderr[-2000:]
        printed = {line.split()[0]: int(line.split()[1]) for line in out.stdout.splitlines()
                   if line.split() and line.split()[0] in (*ATTACK_CLASSES, "total")}
        assert all(printed[c] > 0 for c in refusable), out.stdout
        assert printed["forged"] == 0, out.stdout
        assert printed["total"] >= 0.8 * 150 * ATTACK_S, out.stdout
        assert fl.proc.poll() is None, f"vehicle process died:\n{fl.log_tail()}"
        during = fl.telemetry()
        assert during is not None
        after = fl.wait_step_beyond(during.step + 5, 20.0)
        c_before, c_after = before.counters, after.counters
        assert _group_total(c_after, "malformed") > _group_total(c_before, "malformed") + 20, c_after
        assert c_after.get("malformed.size", 0) > 0, c_after  # the oversized ones
        assert c_after.get("malformed.checksum", 0) > 0, c_after  # the bit flips
        assert c_after.get("rejected_auth.replay", 0) > 0, c_after
        assert c_after["consumed"] > c_before["consumed"] + 20, (c_before, c_after)
        assert fl.proc.poll() is None

        # without the key nothing tells a forgery from the real message: some are consumed
        forged: set[bytes] = set()
        cfg = HostileConfig(swarm_id=fl.swarm_id, zenoh_base_port=zbase, n_agents=1,
                            rate_hz=100.0, duration_s=1.0, seed=3, listen_s=0.2,
                            classes=("forged",))
        result = HostilePeer(cfg, on_send=lambda _k, _key, p: forged.add(_digest(p))).run()
        assert result.sent["forged"] > 20, result
        time.sleep(0.5)
        assert forged & fl.consumed, "an open swarm refused every forgery"


def test_with_the_key_every_forged_message_is_refused(tmp_path: Path) -> None:
    """With the swarm key no hostile payload is consumed by the bus here (random, bit-flipped,
    truncated, oversized, forged: none; a replay's bytes were consumed once, when they were
    real), forgeries are refused as unsigned and as a bad tag, replays as replays; the vehicle
    process refuses them too and flies on."""
    key_file = tmp_path / "swarm.key"
    key_file.write_text(KEY_HEX)
    zbase = 19000
    with one_vehicle(tmp_path, 18710, zbase, key_file) as fl:
        before = fl.telemetry()
        assert before is not None
        hostile: dict[str, set[bytes]] = {c: set() for c in ATTACK_CLASSES}

        def on_send(kind: str, _key: str, payload: bytes) -> None:
            hostile[kind].add(_digest(payload))

        cfg = HostileConfig(swarm_id=fl.swarm_id, zenoh_base_port=zbase, n_agents=1,
                            rate_hz=150.0, duration_s=ATTACK_S, seed=11, listen_s=0.5,
                            listen_timeout_s=20.0)
        result = HostilePeer(cfg, on_send=on_send).run()
        assert all(result.sent[c] > 0 for c in ATTACK_CLASSES), result
        assert result.sent["forged"] >= 40, result
        time.sleep(0.5)  # the last hostile messages reach the bus
        refused = {c: len(hostile[c] & fl.consumed) for c in ATTACK_CLASSES if c != "replay"}
        assert refused == dict.fromkeys(refused, 0), f"hostile payloads consumed: {refused}"
        here = fl.bus.counters
        assert here.get("rejected_auth.unsigned", 0) > 0, here
        assert here.get("rejected_auth.bad_tag", 0) > 0, here
        assert here.get("rejected_auth.replay", 0) > 0, here
        assert _group_total(here, "malformed") > 0, here
        assert fl.proc.poll() is None, f"vehicle process died:\n{fl.log_tail()}"
        during = fl.telemetry()
        assert during is not None
        after = fl.wait_step_beyond(during.step + 5, 20.0)
        c_before, c_after = before.counters, after.counters
        assert (_group_total(c_after, "rejected_auth")
                > _group_total(c_before, "rejected_auth") + 20), c_after
        assert _group_total(c_after, "malformed") > _group_total(c_before, "malformed"), c_after
        assert c_after["consumed"] > c_before["consumed"] + 20, (c_before, c_after)
