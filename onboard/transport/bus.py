"""SwarmBus: the wire contract over a Transport, for the control loop and the ground station.

Outbound, :meth:`SwarmBus.publish` encodes (and signs) a message with this process's sequence
number and publishes it on its key. Inbound, every sample passes, in this order:

1. key parse and decode (size, type, shape, finiteness; without a key the checksum of an
   unsigned payload) -> counter ``malformed.<reason>`` (``malformed.checksum``);
2. authentication: tag (``rejected_auth.bad_tag`` / ``rejected_auth.unsigned``), the
   sender/receiver in the payload must match the key (``rejected_auth.sender_mismatch``), and
   last the replay guard (``rejected_auth.replay``), so that no refused message moves its
   window;
3. link emulation when a :class:`LinkFilter` is given -> ``dropped_link.<reason>``, then the
   radio's delay (``radio.delayed``; in lockstep in simulated time: the message is held until
   this vehicle's own newest AgentState reaches its ``t_s`` plus the delay, and a wait counts
   it as not coming now) and duplicates (``radio.duplicated``; the copy meets the replay
   guard again);
4. storage (the newest per sender, ADMM x and AdmmDuals per (step, iteration) for KEEP_STEPS
   steps), waiters are woken, optional callbacks run. A delayed or duplicated message never replaces a newer one of its
   sender: the latest AgentState is the one of the highest (step, t_s), GroupReport and
   Telemetry of the highest step, Assignment of the highest epoch, WorldMsg of the latest t_s.

The waits end once each expected message has come or cannot come (dropped or held by the
radio emulation, sender gone), or at their deadline, and return each sender's message of the
round or, standing in for one that did not come, its newest older one (the caller sees how old
from its step and t_s); see :meth:`SwarmBus.wait_states`.

Nothing raised by a malformed or hostile message escapes a transport callback.

Radio-aware addressing (with a link filter and ``fleet_size``, what a vehicle of a simulation
opens): an own AdmmX or AdmmDuals of control step k goes out on a key addressing its
recipients (every vehicle, if it names none) less those whose link the emulated radio certainly
cuts at step k (:meth:`LinkFilter.cut`: both vehicles' states of step k known, out of range or
behind a radio-blocking obstacle). Such a vehicle would have dropped it unread; it reaches the
same verdict and counts the message as not coming (:meth:`SwarmBus._lost`), so it consumes
what it did before and is spared the rest. The message and its signature are unchanged.

Sequence numbers start at the wall-clock time in microseconds (or ``seq_start``) and increase
by one per message, so a restarted process is not taken for a replay by its peers.

Lockstep resend (``resend_after_s``, what a vehicle of a lockstep run opens): a message a lossless
transport lost anyway (one such loss was seen through a Zenoh router) would stall every vehicle
waiting for it until the wall-clock timeout, after which the flight differs from the one without
the loss. So a vehicle still waiting (for its peers, or for the simulator's next tick,
:meth:`SwarmBus.resend_if_stalled`) ``resend_after_s`` after its last publish publishes its
own messages of the current control update again (its AgentState, ADMM x and AdmmDuals so far;
fresh sequence numbers, the same content), then again after twice as long, and so on. Simulated
time waits for the vehicles, so a resend changes nothing but the wall time; a receiver that had
the message stores the same content again, the emulated radio judges the copy as the original
(its verdicts are functions of the message's identity), and the replay indexes messages by
identity too. Counted as ``resent``.
"""

from __future__ import annotations

import heapq
import itertools
import logging
import math
import threading
import time
from collections import defaultdict
from collections.abc import Callable, Iterable

import numpy as np

from onboard import wire
from onboard.auth import ReplayGuard, SwarmKey
from onboard.cpu import CpuAccount
from onboard.errors import DecodeError
from onboard.transport.base import Subscription, Token, Transport
from onboard.transport.linkfilter import DelayLine, LinkFilter
from onboard.wire import (
    AdmmDuals,
    AdmmX,
    AgentState,
    Assignment,
    GroupReport,
    Telemetry,
    WorldMsg,
)

log = logging.getLogger(__name__)

KEEP_STEPS = 8  # ADMM buffers keep this many steps behind the newest seen (stale stand-ins)
PENDING_MAX_S = 1.0  # wall seconds a message may wait for the AgentStates of its step
MAX_PENDING = 4096
RESEND_BACKOFF = 2.0  # each further resend of one stall waits this many times longer
MAX_BUFFERED_ROUNDS = 64  # (step, iteration) entries at most, whatever the steps claim


class SwarmBus:
    """Typed publish/subscribe for one process of swarm ``swarm_id`` with id ``self_id``."""

    def __init__(
        self,
        transport: Transport,
        swarm_id: str,
        self_id: int,
        *,
        key: SwarmKey | None = None,
        link: LinkFilter | None = None,
        subscribe_admm: bool = True,
        subscribe_telemetry: bool = True,
        seq_start: int | None = None,
        resend_after_s: float | None = None,
        fleet_size: int | None = None,
        burst: bool = False,
    ) -> None:
        """``fleet_size``: the vehicles of the swarm (ids 0..n-1), with ``link``: the ADMM
        messages of a control update go only to the vehicles the emulated radio does not
        certainly cut off (see the module docstring). ``burst``: the transport's threads only
        queue each state and ADMM message; they are handled in one burst once a wait's
        missing messages may all be in (see :meth:`_drain`)."""
        if resend_after_s is not None and not resend_after_s > 0.0:
            raise ValueError(f"SwarmBus resend_after_s {resend_after_s!r}: expected > 0 s or None")
        self.transport = transport
        self.swarm_id = wire.check_swarm_id(swarm_id)
        self.self_id = int(self_id)
        self.key = key
        self.link = link
        self.fleet_size = None if fleet_size is None else int(fleet_size)
        self.subscribe_admm = subscribe_admm
        self.subscribe_telemetry = subscribe_telemetry
        # a vehicle decodes only its own entry of each AdmmDuals bundle (wire.decode receiver);
        # the ground tools keep every entry
        self._receiver = self.self_id if wire.is_agent_id(self.self_id) else None
        self._seq = int(time.time() * 1e6) if seq_start is None else int(seq_start)
        self._seq_lock = threading.Lock()
        self._cv = threading.Condition()
        # burst handling: states and ADMM messages queued by the transport's threads, handled
        # in arrival order (one drain at a time) once the queue holds as many as the waits in
        # progress miss (their smallest count; none in progress: they wait for the next wait)
        self.burst = bool(burst)
        self._inbox: list[tuple[str, bytes]] = []
        self._inbox_lock = threading.Lock()
        self._drain_lock = threading.Lock()
        self._drain_needs: dict[int, Callable[[], int] | None] = {}
        self._drain_at: float = math.inf
        self._draining = False  # a drain in progress (set under _drain_lock, cleared under _cv)
        # the waits in progress: their predicate, or None for a caller's own (see _wake)
        self._waiters: dict[int, Callable[[], bool] | None] = {}
        self._waiter_ids = itertools.count()
        self._guard = ReplayGuard()
        wall_delays = link is not None and link.delays and not link.lockstep
        self._delay = DelayLine(link.latency_s) if wall_delays else None
        # lockstep: messages the radio delays, held until this vehicle's simulated time (its
        # newest own AgentState) reaches their due time; a heap of (due_s, sender, ident, seq,
        # is_copy, n, dec, msg)
        self._held: list[tuple] = []
        self._held_count = itertools.count()
        self._sim_now_s = float("-inf")
        self._states: dict[int, AgentState] = {}
        self._groups: dict[int, GroupReport] = {}
        self._telemetry: dict[int, Telemetry] = {}
        self._world: WorldMsg | None = None
        self._assignment: Assignment | None = None
        self._x: dict[tuple[int, int], dict[int, AdmmX]] = {}
        self._dual: dict[tuple[int, int], dict[int, AdmmDuals]] = {}
        # newest (step, iteration) the link filter dropped, or held for later (lockstep delay),
        # per (message type, sender): a wait need not run into its deadline for a message the
        # emulated radio is known to have lost or to deliver only after this update
        self._link_dropped: dict[tuple[type, int], tuple[int, int]] = {}
        # the same for the ADMM messages, one entry per message (type, sender, step, iteration):
        # they come on more than one key (the first x to every vehicle, the later x and the duals
        # addressed), each key on a callback thread of its own, so a later x dropped says nothing
        # of an earlier one still on its way; "a later one" made which x a wait took depend on
        # thread timing, and lockstep flights at 90 % loss on the load of the machine
        self._dropped_rounds: set[tuple[type, int, int, int]] = set()
        # messages held back until the AgentStates of their step are known (link emulation)
        self._pending: list[tuple[float, wire.Decoded, object]] = []
        self._pending_lock = threading.Lock()
        self._newest_step = -1
        self._alive: set[int | str] = set()
        self._gone: set[int | str] = set()  # tokens seen and then withdrawn (process gone)
        self._callbacks: dict[type, list[Callable[[object], None]]] = defaultdict(list)
        self._alive_callbacks: list[Callable[[int | str, bool], None]] = []
        self._subs: list[Subscription] = []
        self._token: Token | None = None
        self._started = False
        self._closed = False
        # a vehicle's CPU account (onboard/cpu.py): the inbound dispatch's CPU, per thread
        self.cpu: CpuAccount | None = None
        self._counters: dict[str, object] = {
            "sent": 0,
            "received": 0,
            "consumed": 0,
            "sent_bytes": 0,  # payload bytes (the key and Zenoh's framing aside)
            "received_bytes": 0,
            "malformed": defaultdict(int),
            "rejected_auth": defaultdict(int),
            "dropped_link": defaultdict(int),
            "radio": defaultdict(int),
        }
        self._counter_lock = threading.Lock()
        # lockstep resend (see the module docstring): this control update's own messages, and
        # when the next resend is due (pushed back by every publish and doubled by each resend)
        self._resend_after_s = resend_after_s
        self._update_sent: list[AgentState | AdmmX | AdmmDuals] = []
        self._resend_gap_s = resend_after_s or 0.0
        self._resend_due = float("inf")
        self._resend_lock = threading.Lock()

    # ------------------------------------------------------------ lifecycle

    def start(self) -> None:
        """Declare the subscriptions and this process's liveliness token ``alive/<self_id>``."""
        if self._started:
            return
        self._started = True
        keys = wire.sub_keys(self.swarm_id)
        kinds = [wire.KIND_STATE, wire.KIND_WORLD]
        if self.subscribe_telemetry:
            kinds.append(wire.KIND_TELEMETRY)
        if self._receiver is not None:  # a vehicle: the states of control updates only (the
            # group reports come inside them)
            keys[wire.KIND_STATE] = wire.vehicle_state_key(self.swarm_id)
        else:  # the ground tools: the group reports sent alone too
            kinds.append(wire.KIND_GROUP)
        for kind in kinds:
            self._subs.append(self.transport.subscribe(keys[kind], self._on_sample))
        if self.subscribe_admm:
            # a vehicle takes what is sent to every vehicle and what is addressed to it; any
            # other process all of it
            exprs = (wire.vehicle_admm_keys(self.swarm_id, self.self_id)
                     if self._receiver is not None
                     else (keys[wire.KIND_ADMM_X], keys[wire.KIND_ADMM_DUALS]))
            for expr in exprs:
                self._subs.append(self.transport.subscribe(expr, self._on_sample))
        root = wire.key_root(self.swarm_id)
        assign_expr = (
            keys[wire.KIND_ASSIGN]
            if self.self_id in wire.SERVICE_IDS
            else f"{root}/gs/assign/{self.self_id}"
        )
        self._subs.append(self.transport.subscribe(assign_expr, self._on_sample))
        self._subs.append(
            self.transport.subscribe_liveliness(keys[wire.KIND_ALIVE], self._on_alive)
        )
        self._token = self.transport.declare_liveliness(wire.key_alive(self.swarm_id, self.self_id))

    def close(self) -> None:
        """Withdraw the liveliness token and subscriptions; wake every waiter. Idempotent."""
        if self._closed:
            return
        self._closed = True
        for sub in self._subs:
            _quiet(sub.close)
        self._subs.clear()
        if self._token is not None:
            _quiet(self._token.close)
            self._token = None
        if self._delay is not None:
            self._delay.close()
        with self._pending_lock:
            self._held.clear()
        with self._inbox_lock:
            self._inbox = []
        with self._cv:
            self._cv.notify_all()

    def __enter__(self) -> SwarmBus:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------ outbound

    def next_seq(self) -> int:
        with self._seq_lock:
            self._seq += 1
            return self._seq

    def publish(self, msg: object, *, between: bool = False) -> None:
        """Encode (sign) ``msg`` and publish it on its key. EncodeError for an invalid message.

        ``between``: an AgentState between control updates, on ``agent/<i>/state/between``
        (:func:`wire.key_state`), which the ground tools take and the vehicles do not."""
        payload = wire.encode(msg, seq=self.next_seq(), key=self.key)
        own = getattr(msg, "sender", None) == self.self_id
        if self.link is not None and own:
            if isinstance(msg, AgentState) and msg.step >= 0:
                self.link.record_own_state(msg.step, msg.pos_m, msg.t_s)
            else:
                pos = _carried_position(msg)
                if pos is not None:
                    self.link.set_own_position(pos)
        self._put(self._key_of(msg, between=between), payload)
        if self._resend_after_s is not None and own and not between:
            self._keep_for_resend(msg)
        if self.link is not None and isinstance(msg, AgentState):
            if own and self.link.lockstep:
                with self._pending_lock:
                    self._sim_now_s = max(self._sim_now_s, float(msg.t_s))
            self._release_pending()
            self._release_due()

    def _put(self, key: str, payload: bytes) -> None:
        """Hand an encoded message to the transport and count it as sent."""
        self.transport.publish(key, payload)
        with self._counter_lock:
            self._counters["sent"] += 1  # type: ignore[operator]
            self._counters["sent_bytes"] += len(payload)  # type: ignore[operator]

    def _key_of(self, msg: object, *, between: bool = False) -> str:
        """The key to publish ``msg`` on: its own (:func:`wire.key_for`), except that an own
        AdmmX or AdmmDuals of a control step, with the link emulation and ``fleet_size``, is
        addressed to its recipients (every vehicle, if it names none) less those whose link
        the emulation certainly cuts at that step (:meth:`LinkFilter.cut`): they would drop
        it unread, and they count it as not coming. The message itself is unchanged."""
        key = wire.key_for(self.swarm_id, msg, between=between)
        link = self.link
        if (link is None or self.fleet_size is None or not isinstance(msg, (AdmmX, AdmmDuals))
                or msg.sender != self.self_id or msg.step < 0
                or not link.own_step_t_is(msg.step, msg.t_s)):
            return key
        to = set(msg.recipients) if msg.recipients else self._fleet_ids()
        cut = {j for j in to if link.cut(j, msg.step, outbound=True)}
        if not cut:
            return key
        # none left: to this vehicle alone, which hears none of its own (the recorder and the
        # ground tools take every message whatever its address)
        reach = tuple(sorted(to - cut - {self.self_id})) or (self.self_id,)
        make = wire.key_admm_x if isinstance(msg, AdmmX) else wire.key_admm_duals
        narrowed = make(self.swarm_id, msg.sender, reach)
        return narrowed if len(narrowed) <= wire.MAX_KEY_CHARS else key

    def _fleet_ids(self) -> set[int]:
        """Every vehicle id this process knows of: 0..fleet_size-1, those alive, those heard."""
        ids = set(range(self.fleet_size or 0))
        with self._cv:
            ids.update(j for j in self._alive if isinstance(j, int) and wire.is_agent_id(j))
            ids.update(self._states)
        ids.discard(self.self_id)
        return ids

    def _keep_for_resend(self, msg: object) -> None:
        """Lockstep: note an own message of the current control update (an AgentState of a step
        starts the next update) and push the next resend back."""
        with self._resend_lock:
            if isinstance(msg, AgentState) and msg.step >= 0:
                self._update_sent = [msg]
            elif isinstance(msg, (AdmmX, AdmmDuals)):
                self._update_sent.append(msg)
            self._resend_gap_s = float(self._resend_after_s)  # type: ignore[arg-type]
            self._resend_due = time.monotonic() + self._resend_gap_s

    def resend_if_stalled(self) -> int:
        """Lockstep: publish this control update's own messages again if nothing was sent (or
        resent) for the resend gap (``resend_after_s``, doubled by each resend of one stall);
        returns how many were sent. A no-op (0) without ``resend_after_s``; called by the waits
        and by the vehicle while the simulator's next tick does not come."""
        if self._resend_after_s is None or self._closed:
            return 0
        with self._resend_lock:
            if not self._update_sent or time.monotonic() < self._resend_due:
                return 0
            msgs = list(self._update_sent)
            self._resend_gap_s *= RESEND_BACKOFF
            self._resend_due = time.monotonic() + self._resend_gap_s
        for msg in msgs:
            self._put(self._key_of(msg), wire.encode(msg, seq=self.next_seq(), key=self.key))
        with self._counter_lock:
            self._counters["resent"] = int(self._counters.get("resent", 0)) + len(msgs)  # type: ignore[call-overload]
        log.info("vehicle %d: still waiting in lockstep: sent its %d messages of step %d again",
                 self.self_id, len(msgs), msgs[0].step)
        return len(msgs)

    def set_own_position(self, pos_m: np.ndarray) -> None:
        """Where this vehicle is now [m], for the link emulation (a no-op without one)."""
        if self.link is not None:
            self.link.set_own_position(pos_m)

    # ------------------------------------------------------------ inbound

    def _count(self, group: str, reason: str) -> None:  # group: one of the drop groups
        with self._counter_lock:
            self._counters[group][reason] += 1  # type: ignore[index]

    def _on_sample(self, key: str, payload: bytes) -> None:
        if self.burst and _queued_kind(key):
            with self._inbox_lock:
                self._inbox.append((key, payload))
                go = len(self._inbox) >= self._drain_at
            if go:
                self._drain()
            return
        self._dispatch(key, payload)

    def _drain(self) -> None:
        """Handle every queued message, in arrival order, one drain at a time. A message that
        arrives alone finds the dispatch's code and data out of the caches and costs about five
        times one handled right after another (docs/scale.md): a round's messages handled
        together cost the cold start once.

        Once the queue is empty the waits' counts are taken again (they now miss fewer); if
        what came meanwhile is already that many, the drain goes on. A message queued between
        the last batch and that count found the old, higher count and started no drain: the
        check is what hands it on (without it the wait slept to its deadline)."""
        with self._drain_lock:
            self._draining = True
            try:
                self._drain_all()
            finally:
                self._draining = False

    def _drain_all(self) -> None:
        """:meth:`_drain`'s loop, with ``_drain_lock`` held."""
        drained = False
        while True:
            with self._inbox_lock:
                batch = self._inbox
                if batch:
                    self._inbox = []
            if batch:
                for key, payload in batch:
                    self._dispatch(key, payload)
                drained = True
                continue
            with self._cv:
                if not drained or not self._set_need(None, None):
                    self._draining = False  # under _cv: see _wake
                    return
            drained = False

    def _set_need(self, token: int | None, need: Callable[[], int] | None, *,
                  done: bool = False) -> bool:
        """With ``_cv`` held: a wait's count of missing messages (``need``; None: every message
        counts) or, ``done``, its end; recomputes the queue length that starts a drain from
        every wait in progress. True if the queue already holds that many (the waiter drains
        rather than sleep)."""
        with self._inbox_lock:
            if token is not None:
                if done:
                    self._drain_needs.pop(token, None)
                else:
                    self._drain_needs[token] = need
            self._drain_at = min((1 if f is None else max(1, f())
                                  for f in self._drain_needs.values()), default=math.inf)
            return len(self._inbox) >= self._drain_at

    def _dispatch(self, key: str, payload: bytes) -> None:
        try:
            cpu = self.cpu
            if cpu is None:
                self._handle(key, payload)
            else:
                cpu.measure_shared("receive.dispatch", self._handle, key, payload)
        except Exception:  # never into the transport's thread
            log.exception("inbound sample on %s could not be handled", key)
            self._count("malformed", "internal")

    def _handle(self, key: str, payload: bytes) -> None:
        if self._closed:
            return
        if self._pending:
            self._release_pending()
        with self._counter_lock:
            self._counters["received"] += 1  # type: ignore[operator]
            self._counters["received_bytes"] += len(payload)  # type: ignore[operator]
        try:
            parsed = wire.parse_key(key)
            if parsed.swarm_id != self.swarm_id:
                raise DecodeError(f"key {key!r} is of another swarm", reason="key")
            dec = wire.decode(payload, key=self.key, receiver=self._receiver)
        except DecodeError as e:
            if e.reason in wire.AUTH_REASONS:
                self._count("rejected_auth", e.reason)
            else:
                self._count("malformed", e.reason)
            log.debug("dropped sample on %s: %s", key, e)
            return
        msg = dec.msg
        if not wire.key_matches_message(parsed, msg):
            self._count("rejected_auth", "sender_mismatch")
            return
        if (parsed.to and self._receiver is not None and self._receiver not in parsed.to
                and self._receiver != dec.sender):
            self._count("malformed", "not_addressed")  # delivered although not addressed here
            return
        if not self._guard.accept(dec.sender, dec.seq):
            self._count("rejected_auth", "replay")
            return
        link = self.link
        if link is None:
            self._store(msg)
            return
        if isinstance(msg, WorldMsg):
            link.update_world(msg)
        pos = _carried_position(msg)
        if isinstance(msg, AgentState) and msg.step >= 0:
            link.record_state(dec.sender, msg.step, msg.pos_m, msg.t_s)
        elif pos is not None:
            link.observe(dec.sender, pos)
        step = _step_of(msg)
        if not link.ready_for(dec.sender, step):
            with self._pending_lock:
                held = len(self._pending) < MAX_PENDING
                if held:
                    self._pending.append((time.monotonic() + PENDING_MAX_S, dec, msg))
            if held:
                # a caller's predicate is evaluated on every inbound message (wait_for), a held
                # one too; the bus's own predicates look at stored messages only
                with self._cv:
                    if None in self._waiters.values():
                        self._cv.notify_all()
                return
        self._through_link(dec, msg)
        if isinstance(msg, AgentState):
            self._release_pending()

    def _through_link(self, dec: wire.Decoded, msg: object) -> None:
        """Judge one message with the link filter, then store it (after the radio's delay, if
        any, and a duplicate after its own)."""
        assert self.link is not None
        ident = _ident(msg)
        reason = self.link.allows(dec.sender, dec.seq, t_s=dec.t_s, ident=ident, step=_step_of(msg))
        if reason is not None:
            self._count("dropped_link", reason)
            self._note_link_drop(msg)
            return
        radio = dec.sender not in wire.SERVICE_IDS and dec.sender != self.self_id
        if not (radio and self.link.delays):
            self._store(msg)
            return
        delay_s, copy_s = self.link.timing(dec.sender, dec.seq, ident=ident)
        if delay_s > 0.0:
            self._count("radio", "delayed")
        self._deliver_after(delay_s, dec, msg, copy=False)
        if copy_s is not None:
            self._count("radio", "duplicated")
            self._deliver_after(copy_s, dec, msg, copy=True)

    def _deliver_after(self, delay_s: float, dec: wire.Decoded, msg: object, *, copy: bool) -> None:
        """Store ``msg`` (or, for a duplicate, hand the copy to the replay guard) after
        ``delay_s``: in lockstep once this vehicle's simulated time reaches ``t_s + delay_s``
        (held until then, and a wait does not hold out for it), else in wall time."""
        assert self.link is not None
        if delay_s > 0.0 and self.link.lockstep:
            due_s = dec.t_s + delay_s
            with self._pending_lock:
                hold = due_s > self._sim_now_s and len(self._held) < MAX_PENDING
                if hold:
                    key = (due_s, dec.sender, _ident(msg) or (), dec.seq, copy)
                    heapq.heappush(self._held, (*key, next(self._held_count), dec, msg))
            if hold:
                if not copy:
                    self._note_link_drop(msg)  # will not come in this update
                return
        elif delay_s > 0.0 and self._delay is not None:
            self._delay.submit(lambda: self._arrive(dec, msg, copy=copy), delay_s)
            return
        self._arrive(dec, msg, copy=copy)  # no delay (or already due): at once

    def _arrive(self, dec: wire.Decoded, msg: object, *, copy: bool) -> None:
        if not copy:
            self._store(msg)
            return
        # a duplicate from the radio is one more received sample, which the replay guard refuses
        with self._counter_lock:
            self._counters["received"] += 1  # type: ignore[operator]
        if not self._guard.accept(dec.sender, dec.seq):
            self._count("rejected_auth", "replay")
            return
        self._store(msg)

    def _release_due(self) -> None:
        """Lockstep: deliver the held messages whose due time has come, earliest first (ties in
        the order of sender, identity and seq, so the order repeats)."""
        with self._pending_lock:
            due = []
            while self._held and self._held[0][0] <= self._sim_now_s:
                due.append(heapq.heappop(self._held))
        for entry in due:
            try:
                self._arrive(entry[-2], entry[-1], copy=entry[4])
            except Exception:
                log.exception("delayed message could not be handled")

    def _release_pending(self) -> None:
        """Judge the held-back messages whose step's positions are now known, or that waited
        PENDING_MAX_S (then judged on the newest positions), in arrival order."""
        if not self._pending or self.link is None:
            return
        now = time.monotonic()
        with self._pending_lock:
            ready, keep = [], []
            for entry in self._pending:
                deadline, dec, msg = entry
                if now >= deadline or self.link.ready_for(dec.sender, _step_of(msg)):
                    ready.append(entry)
                else:
                    keep.append(entry)
            self._pending = keep
        for _, dec, msg in ready:
            try:
                self._through_link(dec, msg)
            except Exception:
                log.exception("held-back message could not be handled")

    def _store(self, msg: object) -> None:
        with self._cv:
            if isinstance(msg, AgentState):
                _put_newest(self._states, msg)
                # the sender's report of its previous update (a vehicle takes the reports from
                # the states; GroupReport callbacks are for the reports sent alone, to the
                # ground tools)
                if msg.report is not None:
                    _put_newest(self._groups, msg.report)
            elif isinstance(msg, AdmmX):
                self._put_round(self._x, msg)
            elif isinstance(msg, AdmmDuals):
                self._put_round(self._dual, msg)
            elif isinstance(msg, GroupReport):
                _put_newest(self._groups, msg)
            elif isinstance(msg, Telemetry):
                _put_newest(self._telemetry, msg)
            elif isinstance(msg, WorldMsg):
                if self._world is None or msg.t_s >= self._world.t_s:
                    self._world = msg
            elif isinstance(msg, Assignment):
                self._store_assignment(msg)
            self._wake()
        with self._counter_lock:
            self._counters["consumed"] += 1  # type: ignore[operator]
        for cb in list(self._callbacks.get(type(msg), ())):
            try:
                cb(msg)
            except Exception:
                log.exception("callback for %s raised", type(msg).__name__)

    def _note_link_drop(self, msg: object) -> None:
        step = getattr(msg, "step", -1)
        if not isinstance(msg, (AgentState, GroupReport, AdmmX, AdmmDuals)) or step < 0:
            return
        mark = (int(step), int(getattr(msg, "iteration", 0)))
        with self._cv:
            if isinstance(msg, (AdmmX, AdmmDuals)):
                if mark[0] > self._newest_step:  # the window moves on with drops too
                    self._newest_step = mark[0]
                    self._prune()
                if mark[0] >= self._newest_step - KEEP_STEPS:
                    self._dropped_rounds.add((type(msg), msg.sender, *mark))
            else:  # one key per sender (its states, its reports): in order
                k = (type(msg), msg.sender)
                if mark > self._link_dropped.get(k, (-1, -1)):
                    self._link_dropped[k] = mark
            self._wake()

    def _lost(self, cls: type, j: int, step: int, iteration: int = 0) -> bool:
        """True if ``j``'s message of this (step, iteration) will not come: the link filter
        dropped it, or holds it until it is due (lockstep delay), or (a state or report) did so
        with a later one of the same key, or ``j``'s liveliness token went (its process is
        gone), or (ADMM messages) the emulated radio cuts the link at that step, so that ``j``
        did not address it here or the link filter would drop it."""
        if j in self._gone:
            return True
        if cls is AdmmX or cls is AdmmDuals:
            return (cls, j, step, iteration) in self._dropped_rounds or (
                self.link is not None and self.link.cut(j, step, outbound=False))
        return self._link_dropped.get((cls, j), (-1, -1)) >= (step, iteration)

    def _store_assignment(self, msg: Assignment) -> None:
        mine = msg.receiver == self.self_id or self.self_id in wire.SERVICE_IDS
        newer = self._assignment is None or msg.epoch > self._assignment.epoch
        if mine and newer:
            self._assignment = msg

    def _put_round(self, buf: dict, msg: AdmmX | AdmmDuals) -> None:
        if msg.step > self._newest_step:
            self._newest_step = msg.step
            self._prune()
        if msg.step < self._newest_step - KEEP_STEPS:
            return
        buf.setdefault((msg.step, msg.iteration), {})[msg.sender] = msg
        if len(buf) > MAX_BUFFERED_ROUNDS:
            for k in sorted(buf)[: len(buf) - MAX_BUFFERED_ROUNDS]:
                del buf[k]

    def _prune(self) -> None:
        floor = self._newest_step - KEEP_STEPS
        for buf in (self._x, self._dual):
            for k in [k for k in buf if k[0] < floor]:
                del buf[k]
        self._dropped_rounds = {r for r in self._dropped_rounds if r[2] >= floor}

    def _on_alive(self, key: str, alive: bool) -> None:
        try:
            parsed = wire.parse_key(key)
        except DecodeError:
            return
        if parsed.swarm_id != self.swarm_id:
            return
        ident: int | str = parsed.agent_id if parsed.agent_id is not None else parsed.name
        with self._cv:
            if alive:
                self._alive.add(ident)
                self._gone.discard(ident)
            else:
                self._alive.discard(ident)
                self._gone.add(ident)  # its process went: no wait holds out for it
            self._wake()
        for cb in list(self._alive_callbacks):
            try:
                cb(ident, alive)
            except Exception:
                log.exception("liveliness callback raised")

    # ------------------------------------------------------------ views

    def latest_states(self) -> dict[int, AgentState]:
        with self._cv:
            return dict(self._states)

    def latest_world(self) -> WorldMsg | None:
        with self._cv:
            return self._world

    def latest_group_reports(self) -> dict[int, GroupReport]:
        with self._cv:
            return dict(self._groups)

    def latest_telemetry(self) -> dict[int, Telemetry]:
        with self._cv:
            return dict(self._telemetry)

    def latest_assignment(self) -> Assignment | None:
        with self._cv:
            return self._assignment

    def alive(self) -> set[int]:
        """Agent ids (0 .. MAX_AGENTS-1) whose liveliness token is alive now."""
        with self._cv:
            return {i for i in self._alive if wire.is_agent_id(i)}

    def gone(self) -> set[int | str]:
        """Ids whose liveliness token was seen and then withdrawn (their process went)."""
        with self._cv:
            return set(self._gone)

    def is_gone(self, ident: int | str) -> bool:
        """True if ``ident``'s liveliness token was seen and then withdrawn (no copy)."""
        with self._cv:
            return ident in self._gone

    def alive_all(self) -> set[int | str]:
        """Every live token's id, the ground station's and the simulator's included."""
        with self._cv:
            return set(self._alive)

    def on(self, msg_type: type, callback: Callable[[object], None]) -> None:
        """Call ``callback(msg)`` for every consumed message of ``msg_type`` (on a transport
        thread; exceptions are logged, not raised)."""
        if msg_type not in wire.MESSAGE_TYPES:
            raise TypeError(f"not a wire message type: {msg_type!r}")
        self._callbacks[msg_type].append(callback)

    def on_liveliness(self, callback: Callable[[int | str, bool], None]) -> None:
        """Call ``callback(id, alive)`` on every liveliness change (ids as in alive_all)."""
        self._alive_callbacks.append(callback)

    @property
    def counters(self) -> Counters:
        """A snapshot of the message counters as one flat dict: ``sent``, ``received``,
        ``consumed``, ``sent_bytes`` and ``received_bytes`` (payloads) and one ``<group>.<reason>`` entry per drop reason seen, for the groups
        ``malformed``, ``rejected_auth`` and ``dropped_link`` (e.g. ``"dropped_link.range"``),
        and ``radio.delayed`` / ``radio.duplicated`` for what the emulated radio did to messages
        it let through. Totals are not included, so summing every key with a drop group's
        prefix gives that group's total."""
        out = Counters()
        with self._counter_lock:
            for k, v in self._counters.items():
                if isinstance(v, dict):
                    for r, n in sorted(v.items()):
                        out[f"{k}.{r}"] = int(n)
                else:
                    out[k] = int(v)  # type: ignore[arg-type]
        return out

    def counters_flat(self) -> dict[str, int]:
        """Same as :attr:`counters`."""
        return self.counters

    def drops(self, group: str) -> dict[str, int]:
        """Counts per reason of one group: ``"malformed"``, ``"rejected_auth"``,
        ``"dropped_link"`` or ``"radio"``."""
        if group not in COUNTER_GROUPS:
            raise ValueError(f"unknown counter group {group!r}")
        with self._counter_lock:
            return dict(self._counters[group])  # type: ignore[arg-type]

    # ------------------------------------------------------------ waits

    def _wake(self) -> None:
        """With ``_cv`` held, after a change a wait may be waiting for: wake the waiters if one
        of them waits on a predicate of its own (:meth:`wait_for`) or if a bus predicate now
        holds. The bus's predicates are evaluated here, on the thread that stored the message,
        so that a waiter wakes once its round is complete instead of once per message."""
        for ready in self._waiters.values():
            try:
                done = ready is None or ready()
            except Exception:  # a predicate is the waiter's to judge: let it look
                done = True
            if done:
                self._cv.notify_all()
                return
        # a change outside a drain (a message that is not queued, a peer gone, a held message
        # released) may settle what a wait counted as missing: count again, and if the queue
        # already holds that many, wake the waiter to drain it (a drain counts at its end)
        if (self.burst and self._inbox and not self._draining
                and self._set_need(None, None)):
            self._cv.notify_all()

    def _wait(self, ready: Callable[[], bool], timeout_s: float, *, own: bool = True,
              need: Callable[[], int] | None = None) -> None:
        """Wait until ``ready()`` holds, the bus is closed or ``timeout_s`` passes. ``own``:
        ``ready`` is one of the bus's predicates (reads bus state only, cheap), which inbound
        threads may evaluate (see :meth:`_wake`); a caller's predicate is evaluated here only.
        ``need`` (burst handling): how many messages the wait still misses; the queue is
        drained once it holds that many (without ``need``: at every message)."""
        deadline = time.monotonic() + max(0.0, float(timeout_s))
        token = next(self._waiter_ids)
        with self._cv:
            self._waiters[token] = ready if own else None
        resend = self._resend_after_s is not None
        try:
            while True:
                if self.burst:
                    self._drain()  # what came meanwhile, in one burst on this thread
                self._release_pending()  # held-back messages past their own deadline
                if resend:
                    self.resend_if_stalled()
                with self._cv:
                    if ready() or self._closed:
                        return
                    now = time.monotonic()
                    remaining = deadline - now
                    if remaining <= 0.0:
                        if self.burst and self._set_need(token, None):
                            continue  # at the deadline: what has come, then a last look
                        return
                    if self.burst and self._set_need(token, need):
                        continue  # already queued: drain rather than sleep
                    # while messages are held back, look again soon: they may time out meanwhile
                    wait_s = min(remaining, 0.05) if self._pending else remaining
                    if resend:  # wake for the next resend
                        wait_s = min(wait_s, max(0.001, self._resend_due - now))
                    self._cv.wait(wait_s)
        finally:
            with self._cv:
                self._waiters.pop(token, None)
                if self.burst:
                    self._set_need(token, None, done=True)

    def _wait_latest(self, cls: type, table: dict, step: int, peers: Iterable[int],
                     timeout_s: float) -> tuple[dict, set[int]]:
        """Wait until each peer's message of ``cls`` of ``step`` (or later) has come or cannot
        come; then the newest one of each peer that has any, fresh or older (see
        :meth:`wait_states`)."""
        want = set(peers)

        def fresh(j: int) -> bool:
            return j in table and table[j].step >= step

        def settled(j: int) -> bool:  # come, or will not come
            return fresh(j) or self._lost(cls, j, step)

        self._wait(lambda: all(map(settled, want)), timeout_s,
                   need=lambda: sum(1 for j in want if not settled(j)))
        with self._cv:
            got = {j: table[j] for j in want if j in table}
            missed = {j for j in want if not fresh(j)}
        return got, missed

    def wait_states(
        self, step: int, peers: Iterable[int], timeout_s: float
    ) -> tuple[dict[int, AgentState], set[int]]:
        """The newest state of each of ``peers``; returns (got, missed).

        The wait ends at the deadline at the latest, and earlier once each peer's state of
        ``step`` (or later) has arrived, or had that message dropped or held for later by the
        link emulation, or the peer lost its liveliness token. ``got`` then holds every peer's
        newest state, of this step or, standing in for a late or lost one, older (its
        ``step`` and ``t_s`` say how old); ``missed`` the peers whose state of ``step`` did not
        come. Because a sender's messages arrive in order, the older stand-in is the same
        however loaded the machine is (lockstep: a repeatable choice)."""
        return self._wait_latest(AgentState, self._states, step, peers, timeout_s)

    def wait_group_reports(
        self, step: int, peers: Iterable[int], timeout_s: float
    ) -> tuple[dict[int, GroupReport], set[int]]:
        """Group reports of ``step`` from ``peers`` or, late or lost, each peer's newest older
        one; returns (got, missed) as :meth:`wait_states`."""
        return self._wait_latest(GroupReport, self._groups, step, peers, timeout_s)

    def _wait_round(
        self,
        cls: type,
        buf: dict,
        step: int,
        iteration: int,
        peers: Iterable[int],
        timeout_s: float,
    ) -> tuple[dict, set[int]]:
        want = set(peers)

        def settled(j: int) -> bool:  # come, or will not come
            return j in buf.get((step, iteration), ()) or self._lost(cls, j, step, iteration)

        self._wait(lambda: all(map(settled, want)), timeout_s,
                   need=lambda: sum(1 for j in want if not settled(j)))
        with self._cv:
            have = buf.get((step, iteration), {})
            missed = {j for j in want if j not in have}
            got = {j: have[j] for j in want if j in have}
            if missed:  # the newest older round of each, standing in
                for key in sorted((r for r in buf if r < (step, iteration)), reverse=True):
                    for j in missed - set(got):
                        if j in buf[key]:
                            got[j] = buf[key][j]
        return got, missed

    def wait_admm_x(
        self, step: int, iteration: int, peers: Iterable[int], timeout_s: float
    ) -> tuple[dict[int, AdmmX], set[int]]:
        """AdmmX of (step, iteration) from ``peers``; returns (got, missed).

        The wait ends as :meth:`wait_states` says; a peer whose x of this round did not come
        is given its newest x of an earlier round, if the buffers (KEEP_STEPS) still hold one,
        and is listed in ``missed``."""
        return self._wait_round(AdmmX, self._x, step, iteration, peers, timeout_s)

    def wait_admm_duals(
        self, step: int, iteration: int, peers: Iterable[int], timeout_s: float
    ) -> tuple[dict[int, AdmmDuals], set[int]]:
        """The AdmmDuals bundles of (step, iteration) from ``peers`` (older stand-ins as in
        :meth:`wait_admm_x`)."""
        return self._wait_round(AdmmDuals, self._dual, step, iteration, peers, timeout_s)

    def wait_assignment(self, min_epoch: int, timeout_s: float) -> Assignment | None:
        """The newest assignment if its epoch >= ``min_epoch`` (waiting up to timeout_s)."""

        def ready() -> bool:
            return self._assignment is not None and self._assignment.epoch >= min_epoch

        self._wait(ready, timeout_s)
        with self._cv:
            a = self._assignment
        return a if a is not None and a.epoch >= min_epoch else None

    def wait_alive(self, ids: Iterable[int | str], timeout_s: float) -> bool:
        """True once every id in ``ids`` has a live token (bounded wait)."""
        want = set(ids)
        self._wait(lambda: want.issubset(self._alive), timeout_s)
        with self._cv:
            return want.issubset(self._alive)

    def wait_gone(self, ids: Iterable[int | str], timeout_s: float) -> bool:
        """True once none of ``ids`` has a live token (bounded wait)."""
        want = set(ids)
        self._wait(lambda: not (want & self._alive), timeout_s)
        with self._cv:
            return not (want & self._alive)

    def wait_for(self, predicate: Callable[[], bool], timeout_s: float) -> bool:
        """Wait until ``predicate()`` (evaluated on every inbound message) holds; bounded."""
        self._wait(predicate, timeout_s, own=False)
        with self._cv:
            return bool(predicate())


_QUEUED_KINDS = frozenset((wire.KIND_STATE, wire.KIND_ADMM_X, wire.KIND_ADMM_DUALS))


def _queued_kind(key: str) -> bool:
    """A key whose messages a vehicle waits for in rounds (its states and the ADMM messages),
    which burst handling queues; anything else (world, assignments, commands, a key that does
    not parse) goes at once. ``wire.parse_key`` keeps the keys it parsed, so the dispatch's
    own parse of the same key is a lookup."""
    try:
        parsed = wire.parse_key(key)
    except DecodeError:
        return False
    return parsed.kind in _QUEUED_KINDS and not parsed.between


COUNTER_GROUPS = ("malformed", "rejected_auth", "dropped_link", "radio")


class Counters(dict):
    """A flat ``dict[str, int]`` of counters; indexing a group name (``c["dropped_link"]``)
    returns that group's ``{reason: count}`` (empty if none), for convenience."""

    def __missing__(self, key: str) -> dict[str, int]:
        if key in COUNTER_GROUPS:
            prefix = key + "."
            return {k[len(prefix) :]: v for k, v in self.items() if k.startswith(prefix)}
        raise KeyError(key)


def _order(msg: AgentState | GroupReport | Telemetry) -> tuple[int, float]:
    """How new a latest-per-sender message is: its step, then (AgentState) its time."""
    return (msg.step, msg.t_s if isinstance(msg, AgentState) else 0.0)


def _put_newest(table: dict, msg: AgentState | GroupReport | Telemetry) -> None:
    """``table[msg.sender] = msg`` unless the stored message of that sender is newer: one
    delayed, reordered or duplicated in transit must not bring back the past."""
    old = table.get(msg.sender)
    if old is None or _order(msg) >= _order(old):
        table[msg.sender] = msg


def _carried_position(msg: object) -> np.ndarray | None:
    if isinstance(msg, (AgentState, Telemetry)):
        return msg.pos_m
    if isinstance(msg, AdmmX):
        return msg.positions_m[0]
    return None


def _step_of(msg: object) -> int:
    step = getattr(msg, "step", -1)
    return int(step) if isinstance(step, int) else -1


def _ident(msg: object) -> tuple[int, ...] | None:
    """Identity of a message for the deterministic loss draw, independent of seq."""
    step = getattr(msg, "step", -1)
    if step is None or step < 0:
        return None
    code = wire.TYPE_CODES[type(msg)]
    return (code, int(step), int(getattr(msg, "iteration", 0)))


def _quiet(fn: Callable[[], object]) -> None:
    try:
        fn()
    except Exception as e:
        log.debug("bus cleanup: %s", e)
