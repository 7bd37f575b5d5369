"""Operator commands on a vehicle: which ones it takes, when it flies them, what it answers.

The ground station (``swarm-gs cmd``, the monitor's keys, ``swarm-sim launch --cmd``) publishes
a :class:`~onboard.wire.Command` on ``gs/cmd``; every vehicle answers each command addressed to
it with a :class:`~onboard.wire.CommandAck` on ``agent/<i>/cmd_ack``.

:class:`CommandGate` is the vehicle's judgement, sans-IO. A command passes, in this order:

1. decode under the swarm key (a forged tag is refused: ``rejected_auth.command_bad_tag``, an
   unsigned payload ``rejected_auth.command_unsigned``; anything malformed ``malformed.command_*``);
2. addressed to this vehicle (``targets`` empty or naming it), else ignored (``commands.not_mine``);
3. a payload seen before (the same command sequence number *and* envelope seq) is a replay:
   refused, counted ``rejected_auth.command_replay``, not answered;
4. the same ``cmd_seq`` as one accepted before, in a new envelope: a re-send by the ground
   station (it had not yet heard the answer): answered again, changes nothing
   (``commands.resent``);
5. a ``cmd_seq`` not newer than the newest accepted one: out of order, refused with reason
   ``stale`` (``rejected_auth.command_stale``) and answered so;
6. otherwise accepted (``commands.accepted``) and answered.

Command sequence numbers are not the envelope's: they name the command across re-sends and
are made from the wall clock in microseconds by whoever issues it (:func:`next_cmd_seq`), so the
commands of several ground tools (the CLI, the monitor, a launcher script) order by time.

An accepted command is flown from its ``apply_step`` (:meth:`CommandGate.due`): the driver
hands the newest due command to :meth:`onboard.core.AgentCore.begin_update`, which records its
``cmd_seq`` in the update's inputs, so that a replay feeds the same command at the same step.

:class:`CommandChannel` is the driver's side: it subscribes on the bus's transport, judges with
the gate under the bus's key and publishes the answers through the bus.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable

from onboard import wire
from onboard.auth import SwarmKey
from onboard.errors import DecodeError

log = logging.getLogger(__name__)

REMEMBER = 256  # command sequence numbers (and their envelopes) a vehicle remembers

_last_seq = 0
_seq_lock = threading.Lock()


def next_cmd_seq(now_us: int | None = None) -> int:
    """A new command sequence number: the wall clock in microseconds, strictly increasing in
    this process."""
    global _last_seq
    with _seq_lock:
        t = int(time.time() * 1e6) if now_us is None else int(now_us)
        _last_seq = max(_last_seq + 1, t)
        return _last_seq


class CommandGate:
    """Vehicle ``agent_id``'s judgement of operator commands (see the module docstring)."""

    def __init__(self, agent_id: int, key: SwarmKey | None = None) -> None:
        self.id = int(agent_id)
        self.key = key
        self.newest = 0  # the newest cmd_seq accepted
        self._seen: OrderedDict[int, set[int]] = OrderedDict()  # cmd_seq -> envelope seqs
        self._accepted: OrderedDict[int, wire.Command] = OrderedDict()
        self.counters: dict[str, int] = {}
        self._lock = threading.Lock()

    def _count(self, name: str) -> None:
        self.counters[name] = self.counters.get(name, 0) + 1

    def judge(self, payload: bytes, *, step: int = -1, t_s: float = 0.0
              ) -> tuple[wire.Command | None, wire.CommandAck | None]:
        """``(command accepted now or None, answer to publish or None)`` for one payload."""
        try:
            dec = wire.decode(payload, key=self.key)
        except DecodeError as e:
            with self._lock:
                group = "rejected_auth" if e.reason in wire.AUTH_REASONS else "malformed"
                self._count(f"{group}.command_{e.reason}")
            log.warning("agent %d: command refused: %s", self.id, e)
            return None, None
        cmd = dec.msg
        if not isinstance(cmd, wire.Command):
            with self._lock:
                self._count("malformed.command_type")
            return None, None
        with self._lock:
            if cmd.targets and self.id not in cmd.targets:
                self._count("commands.not_mine")
                return None, None
            seen = self._seen.get(cmd.cmd_seq)
            if seen is not None and dec.seq in seen:
                self._count("rejected_auth.command_replay")
                log.warning("agent %d: command %d (%s) replayed: refused", self.id, cmd.cmd_seq,
                            cmd.kind)
                return None, None
            self._remember(cmd.cmd_seq, dec.seq)
            if cmd.cmd_seq in self._accepted:
                self._count("commands.resent")
                return None, self._ack(cmd, True, "", step, t_s)
            if cmd.cmd_seq <= self.newest:
                self._count("rejected_auth.command_stale")
                log.warning("agent %d: command %d (%s) is older than command %d: refused",
                            self.id, cmd.cmd_seq, cmd.kind, self.newest)
                return None, self._ack(cmd, False, "stale", step, t_s)
            self.newest = cmd.cmd_seq
            self._accepted[cmd.cmd_seq] = cmd
            while len(self._accepted) > REMEMBER:
                self._accepted.popitem(last=False)
            self._count("commands.accepted")
            log.info("agent %d: command %d accepted: %s%s", self.id, cmd.cmd_seq, cmd.kind,
                     f" from step {cmd.apply_step}" if cmd.apply_step >= 0 else "")
            return cmd, self._ack(cmd, True, "", step, t_s)

    def _remember(self, cmd_seq: int, seq: int) -> None:
        self._seen.setdefault(cmd_seq, set()).add(seq)
        self._seen.move_to_end(cmd_seq)
        while len(self._seen) > REMEMBER:
            self._seen.popitem(last=False)

    def _ack(self, cmd: wire.Command, accepted: bool, reason: str, step: int,
             t_s: float) -> wire.CommandAck:
        return wire.CommandAck(sender=self.id, t_s=float(t_s), cmd_seq=cmd.cmd_seq,
                               accepted=accepted, reason=reason, step=int(step))

    def due(self, step: int) -> wire.Command | None:
        """The newest accepted command whose ``apply_step`` has come at ``step``."""
        with self._lock:
            ready = [c for c in self._accepted.values() if c.apply_step < 0 or c.apply_step <= step]
        return max(ready, key=lambda c: c.cmd_seq) if ready else None

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self.counters)


class CommandChannel:
    """The operator commands of one vehicle over its bus: subscribe ``gs/cmd``, judge each
    payload with a :class:`CommandGate` under the bus's key, publish the answers."""

    def __init__(self, bus, agent_id: int, *,
                 clock: Callable[[], tuple[int, float]] | None = None) -> None:
        self.bus = bus
        self.gate = CommandGate(agent_id, key=bus.key)
        self._clock = clock or (lambda: (-1, 0.0))  # (newest step, its t_s), for the answers
        self._sub = None

    def start(self) -> None:
        if self._sub is None:
            self._sub = self.bus.transport.subscribe(wire.key_command(self.bus.swarm_id),
                                                     self._on_sample)

    def close(self) -> None:
        sub, self._sub = self._sub, None
        if sub is not None:
            try:
                sub.close()
            except Exception as e:  # best effort on the way out
                log.debug("command channel close: %s", e)

    def _on_sample(self, _key: str, payload: bytes) -> None:
        try:
            step, t_s = self._clock()
            _cmd, ack = self.gate.judge(payload, step=step, t_s=t_s)
            if ack is not None:
                self.bus.publish(ack)
        except Exception:  # never into the transport's thread
            log.exception("agent %d: command could not be handled", self.gate.id)

    def due(self, step: int) -> wire.Command | None:
        return self.gate.due(step)

    @property
    def counters(self) -> dict[str, int]:
        return self.gate.snapshot()
