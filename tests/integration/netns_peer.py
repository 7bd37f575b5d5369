"""A host process for the network-namespace tests (run as a script, not collected by pytest).

Modes (each prints one JSON line):
- ``zenoh CONFIG NAME SECONDS [EXPECT ...]``: open a session with the project's transport from
  CONFIG (no endpoints of anyone else), wait (at most SECONDS) for as many peers as EXPECTed
  names and until each of them hears everybody (probes), publish 150 messages
  ``netns-test/NAME`` (a sequence number and the wall time) at 50 Hz, wait up to 5 s for
  everything of the others, and report the peers found, what was heard from whom and the
  one-way delays [ms] (the hosts share the clock).
- ``udp-recv PORT SECONDS``: count datagrams on PORT until SECONDS of silence after the first.
- ``udp-send ADDRESS PORT COUNT``: send COUNT numbered datagrams, 2 ms apart.
"""

from __future__ import annotations

import json
import socket
import struct
import sys
import threading
import time

from onboard.transport.zenoh_transport import ZenohTransport

COUNT = 150  # messages each host publishes


def zenoh_mode(config: str, name: str, seconds: float, expect: list[str]) -> dict:
    # lossless (congestion control BLOCK): a loaded machine delays, never drops, a message
    t = ZenohTransport.open(config_file=config, lossless=True)
    lock = threading.Lock()
    heard: dict[str, int] = {}
    delays: dict[str, list[float]] = {}
    ready: set[str] = set()  # peers that hear everybody (so my messages reach them)
    seen: set[str] = set()

    def on(key: str, payload: bytes) -> None:
        sender = key.rsplit("/", 1)[1]
        if sender == name:
            return
        seq, sent = struct.unpack("<qd", payload)
        with lock:
            seen.add(sender)
            if seq < 0:  # a probe; -2: its sender hears everybody
                if seq == -2:
                    ready.add(sender)
                return
            ready.add(sender)
            heard[sender] = heard.get(sender, 0) + 1
            delays.setdefault(sender, []).append(1e3 * (time.time() - sent))

    t.subscribe("netns-test/*", on)
    t0 = time.monotonic()
    t.wait_for_peers(len(expect), seconds)
    peers = t.peer_count()
    # probe until every peer says it hears everybody: from then on nothing I send is missed
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        with lock:
            hear_all, all_ready = seen >= set(expect), ready >= set(expect)
        t.publish(f"netns-test/{name}", struct.pack("<qd", -2 if hear_all else -1, time.time()))
        if all_ready:
            break
        time.sleep(0.05)
    for _ in range(3):  # the others' last probes, once more in case they wait for mine
        t.publish(f"netns-test/{name}", struct.pack("<qd", -2, time.time()))
    for seq in range(COUNT):
        t.publish(f"netns-test/{name}", struct.pack("<qd", seq, time.time()))
        time.sleep(0.02)
    deadline = time.monotonic() + 5.0  # what others still send or is in flight
    while time.monotonic() < deadline:
        with lock:
            if all(heard.get(e, 0) >= COUNT for e in expect):
                break
        time.sleep(0.05)
    t.close()
    with lock:
        return {"name": name, "peers": peers, "sent": COUNT, "heard": heard,
                "delay_ms": {k: sorted(v) for k, v in delays.items()},
                "elapsed_s": time.monotonic() - t0}


def udp_recv(port: int, seconds: float) -> dict:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("0.0.0.0", port))
    s.settimeout(30.0)  # the first datagram
    print(json.dumps({"ready": True}), flush=True)
    got = set()
    try:
        while True:
            data, _ = s.recvfrom(64)
            got.add(struct.unpack("<q", data[:8])[0])
            s.settimeout(seconds)
    except TimeoutError:
        pass
    return {"received": len(got)}


def udp_send(address: str, port: int, count: int) -> dict:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    for k in range(count):
        s.sendto(struct.pack("<q", k), (address, port))
        time.sleep(0.002)
    return {"sent": count}


def main(argv: list[str]) -> int:
    mode = argv[0]
    if mode == "zenoh":
        out = zenoh_mode(argv[1], argv[2], float(argv[3]), argv[4:])
    elif mode == "udp-recv":
        out = udp_recv(int(argv[1]), float(argv[2]))
    elif mode == "udp-send":
        out = udp_send(argv[1], int(argv[2]), int(argv[3]))
    else:
        print(f"unknown mode {mode!r}", file=sys.stderr)
        return 2
    print(json.dumps(out), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
