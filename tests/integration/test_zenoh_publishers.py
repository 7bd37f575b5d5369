"""A Zenoh session's puts over real sessions on loopback: keys put once (an addressed ADMM
message's recipient sets) declare no publisher, a busy key gets one, every sample arrives, and
a session that does not hear its own publications hears none by either path."""

from __future__ import annotations

import threading

import pytest

from onboard.transport import zenoh_transport as zt
from onboard.transport.zenoh_transport import ZenohTransport, endpoint

pytestmark = pytest.mark.integration

BASE = 17980  # 17980..17981


def test_one_off_keys_and_a_busy_key_all_arrive_and_only_the_busy_key_is_declared() -> None:
    a = ZenohTransport.open(listen=[endpoint(BASE)], hear_own=False, lossless=True)
    b = ZenohTransport.open(listen=[endpoint(BASE + 1)], connect=[endpoint(BASE)],
                            lossless=True)
    got: list[tuple[str, bytes]] = []
    own: list[str] = []
    cv = threading.Condition()

    def on_b(key: str, payload: bytes) -> None:
        with cv:
            got.append((key, payload))
            cv.notify_all()

    try:
        b.subscribe("pubs/**", on_b)
        a.subscribe("pubs/**", lambda key, payload: own.append(key))
        assert a.wait_for_peers(1, 10.0) and b.wait_for_peers(1, 10.0)
        # the subscription reaches a's session shortly after the link: probe until one arrives
        with cv:
            for i in range(200):
                a.publish("pubs/probe", str(i).encode())
                if cv.wait_for(lambda: got, 0.05):
                    break
            assert got, "no probe arrived in 10 s"
        got.clear()
        a._publishers.clear()  # (the probes counted towards a publisher)
        one_off = [f"pubs/x/to/_{i}_{i + 1}_" for i in range(100)]
        busy = "pubs/state"
        sent = []
        for i, key in enumerate(one_off):
            for k in (key, busy):
                payload = f"{k}#{i}".encode()
                a.publish(k, payload)
                sent.append((k, payload))
        with cv:
            assert cv.wait_for(lambda: len(got) >= len(sent), 20.0), f"{len(got)}/{len(sent)}"
        assert sorted(got) == sorted(sent)
        # in order per key, through the session first and the publisher then
        assert [p for k, p in got if k == busy] == [p for k, p in sent if k == busy]
        assert a.declared_publishers == 1 and a.publish_errors == 0
        assert own == []  # hear_own=False holds for the session's puts and the publisher's
    finally:
        a.close()
        b.close()
    assert a.declared_publishers == 0


def test_the_cap_on_declared_publishers_holds_over_real_sessions() -> None:
    a = ZenohTransport.open(listen=[endpoint(BASE)], hear_own=False, lossless=True)
    try:
        for i in range(zt.MAX_PUBLISHERS + 10):
            for _ in range(zt.DECLARE_AFTER_PUTS):
                a.publish(f"pubs/k/{i}", b"x")
        assert a.declared_publishers == zt.MAX_PUBLISHERS and a.publish_errors == 0
    finally:
        a.close()
