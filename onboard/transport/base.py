"""The transport interface the rest of onboard talks to: publish, subscribe, liveliness.

Two implementations exist: :class:`~onboard.transport.zenoh_transport.ZenohTransport` (flight
and simulation) and :class:`~onboard.recording.ReplayTransport` (a recorded log, for tests).
Callbacks run on the transport's threads; they receive the concrete key and the payload bytes.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol, runtime_checkable

DataCallback = Callable[[str, bytes], None]
LivelinessCallback = Callable[[str, bool], None]


@runtime_checkable
class Subscription(Protocol):
    def close(self) -> None: ...


@runtime_checkable
class Token(Protocol):
    def close(self) -> None: ...


@runtime_checkable
class Transport(Protocol):
    def publish(self, key: str, payload: bytes) -> None:
        """Send ``payload`` on the concrete key ``key`` (never blocks for long)."""
        ...

    def subscribe(self, key_expr: str, callback: DataCallback) -> Subscription:
        """Call ``callback(key, payload)`` for every sample matching ``key_expr``."""
        ...

    def declare_liveliness(self, key: str) -> Token:
        """Announce this process as alive on ``key`` until the token is closed."""
        ...

    def subscribe_liveliness(self, key_expr: str, callback: LivelinessCallback) -> Subscription:
        """``callback(key, alive)`` for tokens already alive (history) and on join/leave."""
        ...

    def close(self) -> None: ...


class Closer:
    """A Subscription/Token that runs a function once on ``close()``."""

    def __init__(self, fn: Callable[[], None]) -> None:
        self._fn: Callable[[], None] | None = fn

    def close(self) -> None:
        fn, self._fn = self._fn, None
        if fn is not None:
            fn()

    undeclare = close
