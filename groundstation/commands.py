"""The ground station's side of operator commands: issue, re-send, collect the answers.

:class:`CommandIssuer` publishes :class:`~onboard.wire.Command` on ``gs/cmd`` (signed with the
swarm key, as the ground station, ``GROUND_ID``) and listens to every vehicle's
``agent/<i>/cmd_ack``. A command not yet answered by every vehicle it waits for is sent again
(same ``cmd_seq``, a new envelope) every ``resend_s``: a vehicle answers a re-send again and
flies the command once. :meth:`CommandIssuer.wait_acks` waits (bounded) and returns who has not
answered; ``swarm-gs cmd``, the monitor and ``swarm-sim launch --cmd`` use it.

See :mod:`onboard.commands` for what a vehicle accepts and refuses.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from groundstation.allocator import FORMATIONS
from onboard import wire
from onboard.auth import SwarmKey
from onboard.commands import next_cmd_seq
from onboard.errors import ConfigError, DecodeError

log = logging.getLogger(__name__)

CONFIRM_KINDS = ("takeoff", "land")  # the monitor asks before sending these


def parse_vehicles(text: str | None) -> tuple[int, ...]:
    """``"1,3"`` -> (1, 3); None or "" -> () (every vehicle). ConfigError naming the option."""
    if not text:
        return ()
    try:
        ids = tuple(sorted({int(p) for p in text.split(",") if p.strip()}))
    except ValueError as e:
        raise ConfigError(f"--vehicles {text!r}: expected vehicle ids like 0,2,5") from e
    if not ids or not all(wire.is_agent_id(i) for i in ids):
        raise ConfigError(f"--vehicles {text!r}: expected ids in [0, {wire.MAX_AGENTS - 1}]")
    return ids


@dataclass(frozen=True)
class CommandSpec:
    """One command to send: ``kind`` with its goal (goto), formation and vehicles."""

    kind: str
    goal_m: tuple[float, float] | None = None
    formation: str = ""
    targets: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        if self.kind not in wire.COMMAND_KINDS:
            raise ConfigError(f"command {self.kind!r}: expected one of "
                              f"{', '.join(wire.COMMAND_KINDS)}")
        if (self.kind == "goto") != (self.goal_m is not None):
            raise ConfigError(f"command {self.kind!r}: a goal X Y goes with goto, and only there")
        if self.goal_m is not None and not all(math.isfinite(v) for v in self.goal_m):
            raise ConfigError(f"command goto {self.goal_m}: expected a finite goal")
        if len(self.formation) > wire.MAX_STR:
            raise ConfigError(f"formation {self.formation!r}: at most {wire.MAX_STR} characters")
        if self.formation and (self.kind != "goto" or self.formation not in FORMATIONS):
            raise ConfigError(f"formation {self.formation!r}: expected goto with one of "
                              f"{', '.join(FORMATIONS)}")


def parse_command(text: str) -> CommandSpec:
    """``"hold"``, ``"goto 40 10"``, ``"goto 40 10 line"`` -> a CommandSpec (ConfigError)."""
    words = text.split()
    if not words:
        raise ConfigError("empty command: expected one of " + ", ".join(wire.COMMAND_KINDS))
    kind, rest = words[0], words[1:]
    if kind == "goto":
        if len(rest) not in (2, 3):
            raise ConfigError(f"command {text!r}: expected goto X Y [FORMATION]")
        try:
            goal = (float(rest[0]), float(rest[1]))
        except ValueError as e:
            raise ConfigError(f"command {text!r}: X and Y must be numbers [m]") from e
        return CommandSpec("goto", goal, rest[2] if len(rest) == 3 else "")
    if rest:
        raise ConfigError(f"command {text!r}: {kind} takes no arguments")
    return CommandSpec(kind)


@dataclass
class Issued:
    """A command sent and the answers heard so far."""

    command: wire.Command
    expect: frozenset[int]
    acks: dict[int, wire.CommandAck] = field(default_factory=dict)
    sent: int = 1
    last_sent_wall: float = 0.0

    @property
    def missing(self) -> set[int]:
        return set(self.expect) - set(self.acks)

    @property
    def accepted(self) -> set[int]:
        return {i for i, a in self.acks.items() if a.accepted}

    @property
    def refused(self) -> dict[int, str]:
        return {i: a.reason for i, a in self.acks.items() if not a.accepted}


def wait_for_vehicles(transport, swarm_id: str, ids: Iterable[int], timeout_s: float) -> set[int]:
    """Wait (bounded) until this session sees the liveliness token of every vehicle of ``ids``,
    so that a command sent next reaches them at its first send (a session just opened may take
    a moment to link to its peers, longer on a loaded machine). Returns the vehicles not seen."""
    want = {int(i) for i in ids}
    seen: set[int] = set()
    cv = threading.Condition()

    def on_alive(key: str, alive: bool) -> None:
        try:
            parsed = wire.parse_key(key)
        except DecodeError:
            return
        if parsed.kind == wire.KIND_ALIVE and wire.is_agent_id(parsed.agent_id):
            with cv:
                (seen.add if alive else seen.discard)(int(parsed.agent_id))
                cv.notify_all()

    sub = transport.subscribe_liveliness(wire.key_alive_any(swarm_id), on_alive)
    try:
        with cv:
            cv.wait_for(lambda: want <= seen, timeout=max(0.0, timeout_s))
            return want - seen
    finally:
        sub.close()


class CommandIssuer:
    """Operator commands of the ground station over ``transport`` for swarm ``swarm_id``."""

    def __init__(self, transport, swarm_id: str, *, key: SwarmKey | None,
                 resend_s: float = 0.5, seq_start: int | None = None) -> None:
        self.transport = transport
        self.swarm_id = wire.check_swarm_id(swarm_id)
        self.key = key
        self.resend_s = float(resend_s)
        self._seq = int(time.time() * 1e6) if seq_start is None else int(seq_start)
        self._cv = threading.Condition()
        self.issued: dict[int, Issued] = {}
        self.rejected: dict[str, int] = {}  # answers that did not decode, by reason
        self._sub = None

    def start(self) -> None:
        if self._sub is None:
            self._sub = self.transport.subscribe(wire.key_command_ack(self.swarm_id, "*"),
                                                 self._on_ack)

    def close(self) -> None:
        sub, self._sub = self._sub, None
        if sub is not None:
            try:
                sub.close()
            except Exception as e:
                log.debug("command issuer close: %s", e)

    def _on_ack(self, key: str, payload: bytes) -> None:
        try:
            parsed = wire.parse_key(key)
            dec = wire.decode(payload, key=self.key)
            ack = dec.msg
            if not isinstance(ack, wire.CommandAck) or not wire.key_matches_message(parsed, ack):
                raise DecodeError("not a command answer of its key", reason="sender_mismatch")
        except DecodeError as e:
            with self._cv:
                self.rejected[e.reason] = self.rejected.get(e.reason, 0) + 1
            return
        except Exception:  # never into the transport's thread
            log.exception("command answer on %s could not be handled", key)
            return
        with self._cv:
            item = self.issued.get(ack.cmd_seq)
            if item is not None and ack.sender not in item.acks:
                item.acks[ack.sender] = ack
                if not ack.accepted:
                    log.warning("vehicle %d refused command %d (%s): %s", ack.sender,
                                ack.cmd_seq, item.command.kind, ack.reason)
            self._cv.notify_all()

    def _publish(self, cmd: wire.Command) -> None:
        with self._cv:
            self._seq += 1
            seq = self._seq
        self.transport.publish(wire.key_command(self.swarm_id),
                               wire.encode(cmd, seq=seq, key=self.key))

    def issue(self, spec: CommandSpec, expect: Iterable[int], *, apply_step: int = -1,
              t_s: float = 0.0) -> Issued:
        """Send ``spec`` (flown from ``apply_step``; -1: at once), waiting for the answers of
        ``expect`` (the addressed vehicles); returns its :class:`Issued` record."""
        goal = np.zeros(2) if spec.goal_m is None else np.asarray(spec.goal_m, dtype=float)
        cmd = wire.Command(sender=wire.GROUND_ID, t_s=float(t_s), cmd_seq=next_cmd_seq(),
                           kind=spec.kind, targets=tuple(spec.targets), goal_m=goal,
                           formation=spec.formation, apply_step=int(apply_step))
        want = frozenset(spec.targets) if spec.targets else frozenset(expect)
        item = Issued(cmd, want, last_sent_wall=time.monotonic())
        with self._cv:
            self.issued[cmd.cmd_seq] = item
        self._publish(cmd)
        log.info("command %d sent: %s%s to %s", cmd.cmd_seq, spec.kind,
                 f" {spec.goal_m}" if spec.goal_m is not None else "",
                 "every vehicle" if not spec.targets else list(spec.targets))
        return item

    def resend_due(self, now: float | None = None) -> int:
        """Send again every command still missing answers whose last send is ``resend_s`` old;
        returns how many were sent."""
        now = time.monotonic() if now is None else now
        with self._cv:
            due = [it for it in self.issued.values()
                   if it.missing and now - it.last_sent_wall >= self.resend_s]
            for it in due:
                it.sent += 1
                it.last_sent_wall = now
        for it in due:
            self._publish(it.command)
        return len(due)

    def unanswered(self, step: int) -> dict[int, set[int]]:
        """``{cmd_seq: vehicles that have not answered}`` of every command flown from a step
        (``apply_step`` >= 0) not after ``step``: what a lockstep run waits for before it."""
        with self._cv:
            return {seq: it.missing for seq, it in self.issued.items()
                    if 0 <= it.command.apply_step <= step and it.missing}

    def wait_acks(self, item: Issued, timeout_s: float) -> set[int]:
        """Wait until every vehicle of ``item.expect`` has answered (re-sending meanwhile), at
        most ``timeout_s``; returns the vehicles that did not answer."""
        deadline = time.monotonic() + max(0.0, float(timeout_s))
        while True:
            with self._cv:
                if not item.missing:
                    return set()
                left = deadline - time.monotonic()
                if left <= 0.0:
                    return item.missing
                self._cv.wait(min(left, self.resend_s / 2))
            self.resend_due()

    def events(self) -> list[dict]:
        """The commands issued, as ``summary.json`` events."""
        with self._cv:
            items = sorted(self.issued.values(), key=lambda it: it.command.cmd_seq)
        return [command_event(it) for it in items]


def command_event(item: Issued) -> dict:
    c = item.command
    ev = {"kind": "command", "command": c.kind, "t": round(float(c.t_s), 3),
          "step": int(c.apply_step),
          "cmd_seq": int(c.cmd_seq), "vehicles": sorted(c.targets) or "all",
          "acknowledged": sorted(item.accepted), "refused": dict(sorted(item.refused.items())),
          "missing": sorted(item.missing), "sent": int(item.sent)}
    if c.kind == "goto":
        ev["goal_m"] = [float(v) for v in c.goal_m]
    if c.formation:
        ev["formation"] = c.formation
    return ev


def describe(item: Issued, missing: Sequence[int] | set[int]) -> str:
    """One line for the operator: who accepted, refused, did not answer."""
    c = item.command
    parts = [f"command {c.kind} ({c.cmd_seq}): acknowledged by {sorted(item.accepted) or 'none'}"]
    if item.refused:
        parts.append(f"refused by {item.refused}")
    if missing:
        parts.append(f"MISSING {sorted(missing)}")
    return "; ".join(parts)


# ---------------------------------------------------------------- the monitor's keys

KEYS = {"t": "takeoff", "h": "hold", "r": "resume", "b": "return", "l": "land"}
KEY_HELP = "h hold  r resume  b return  t takeoff  l land"


class CommandKeys:
    """The monitor's command keys: one key sends a command to every vehicle of ``expect()``;
    takeoff and land wait for ``y`` (any other key cancels). :meth:`status` is the line the
    dashboard shows: the prompt, or the last command and who has and has not answered."""

    def __init__(self, issuer: CommandIssuer, expect) -> None:
        self.issuer = issuer
        self.expect = expect
        self.confirm: str | None = None
        self.last: Issued | None = None

    def on_key(self, text: str) -> None:
        for ch in text.lower():
            if self.confirm is not None:
                kind, self.confirm = self.confirm, None
                if ch == "y":
                    self._send(kind)
                continue
            kind = KEYS.get(ch)
            if kind in CONFIRM_KINDS:
                self.confirm = kind
            elif kind is not None:
                self._send(kind)
        self.issuer.resend_due()

    def _send(self, kind: str) -> None:
        self.last = self.issuer.issue(CommandSpec(kind), sorted(self.expect()))

    def status(self) -> str:
        if self.confirm is not None:
            return f"{self.confirm} every vehicle? y confirms, any other key cancels"
        if self.last is None:
            return KEY_HELP
        it = self.last
        text = (f"cmd {it.command.kind}: acked {len(it.accepted)}/{len(it.expect)}")
        if it.missing:
            text += f" missing {sorted(it.missing)}"
        if it.refused:
            text += f" refused {sorted(it.refused)}"
        return text
