"""Fault injection: a transport that loses some of what its process publishes.

For the fault campaign and tests only (``swarm-onboard --inject-transport-loss P``, ``swarm-sim
launch --inject-transport-loss P``). The emulated radio (:mod:`onboard.transport.radio`) decides
at each receiver, as a function of the message, what the radio would have lost; this instead
loses a message on its way out, for every receiver at once, the recorder included, as a
transport that should lose nothing (lockstep's blocking Zenoh sessions) once did. It shows that
a lockstep vehicle recovers such a message by its resend (:mod:`onboard.transport.bus`) and flies
the flight it would have flown without the loss.

Only the messages whose loss would stall a lockstep exchange are exposed to it: AgentStates of
control updates (``agent/<i>/state``) and ADMM x and AdmmDuals (``agent/<i>/admm/...``).
The draws come from a generator seeded with ``seed``; which messages are lost may depend on the
machine's timing (a resend draws too), which is the point: the flight must not.
"""

from __future__ import annotations

import logging
import random
import threading

from onboard.transport.base import DataCallback, LivelinessCallback, Subscription, Token, Transport

log = logging.getLogger(__name__)


def exposed(key: str) -> bool:
    """Whether a message on ``key`` may be lost: a control update's state or an ADMM message."""
    return key.endswith("/state") or "/admm/" in key


class LosingTransport:
    """``inner`` with a share ``probability`` of the exposed publishes lost (see the module)."""

    def __init__(self, inner: Transport, probability: float, *, seed: int) -> None:
        if not 0.0 <= float(probability) < 1.0:
            raise ValueError(f"injected transport loss {probability!r}: expected a share in [0, 1)")
        self.inner = inner
        self.probability = float(probability)
        self._rng = random.Random(int(seed))
        self._lock = threading.Lock()
        self.lost = 0
        self.passed = 0

    def publish(self, key: str, payload: bytes) -> None:
        if exposed(key):
            with self._lock:
                lose = self._rng.random() < self.probability
                if lose:
                    self.lost += 1
                else:
                    self.passed += 1
            if lose:
                log.debug("injected loss: %s", key)
                return
        self.inner.publish(key, payload)

    def subscribe(self, key_expr: str, callback: DataCallback) -> Subscription:
        return self.inner.subscribe(key_expr, callback)

    def declare_liveliness(self, key: str) -> Token:
        return self.inner.declare_liveliness(key)

    def subscribe_liveliness(self, key_expr: str, callback: LivelinessCallback) -> Subscription:
        return self.inner.subscribe_liveliness(key_expr, callback)

    def close(self) -> None:
        log.warning("fault injection: %d of %d states and ADMM messages lost on their way out",
                    self.lost, self.lost + self.passed)
        self.inner.close()
