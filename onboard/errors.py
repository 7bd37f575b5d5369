"""One exception tree for the whole product, rooted on standard types.

Boundaries (file loading, network decode, MAVLink) raise these with ``from e`` so that the
original cause stays visible while callers catch one family.
"""

from __future__ import annotations


class SwarmError(Exception):
    """Base of every error this product raises on purpose."""


class ConfigError(SwarmError, ValueError):
    """A scenario, key file or command-line override is invalid.

    The message is one line naming the file, the field, the value and what was expected.
    """


class DecodeError(SwarmError, ValueError):
    """A payload from the network could not be accepted.

    ``reason`` is a short machine-readable tag used for drop counters
    (``"msgpack"``, ``"schema"``, ``"shape"``, ``"nonfinite"``, ``"size"``, ``"auth"``, ...).
    """

    def __init__(self, message: str, reason: str = "schema") -> None:
        super().__init__(message)
        self.reason = reason


class AutopilotError(SwarmError, RuntimeError):
    """The autopilot link failed: no heartbeat, refused command, lost connection."""


class SolverError(SwarmError, RuntimeError):
    """A numerical solver could not be built or called (not a mere non-converged status)."""
