"""Radio-link emulation for simulation: which inbound messages a vehicle may consume.

A message from vehicle j is consumed by vehicle i only if j is within ``radio.range_m`` of i,
the straight segment between them crosses no obstacle with ``blocks_radio`` (at the time the
message refers to, moving obstacles included; :func:`onboard.planner.geometry.line_of_sight`),
and a seeded pseudo-random draw does not lose it. Positions are those the messages carry (AgentState and Telemetry ``pos_m``, AdmmX
``positions_m[0]``), the receiver's own position is set by its control loop. Messages from the
ground station or the simulator are never filtered: they do not travel over vehicle radios.

A message of control step k is judged on the two vehicles' positions in their AgentStates of
step k (``record_own_state`` / ``record_state``), so both ends of a link reach the same verdict
and a run repeats whatever order the messages arrive in; the bus holds a message back
(:meth:`LinkFilter.ready_for`) until those states, or at least some position of each vehicle,
are known, and judges it on the newest positions after a short deadline.

What the radio itself does to a message that geometry lets through (independent and burst
loss, delay with jitter, duplicates) is decided by :class:`onboard.transport.radio.RadioModel`
from (seed, sender, receiver, message identity) alone, so the same message meets the same fate
in every run whatever the arrival order: :meth:`LinkFilter.allows` adds its losses ("loss",
"burst") to the geometric verdict, :meth:`LinkFilter.timing` gives the delay and a duplicate's
delay, which the bus applies: in simulated time in lockstep (``lockstep=True``: a message is
consumed once the receiver's own newest AgentState is at least as late as the message's ``t_s``
plus its delay), else in wall time through a :class:`DelayLine`. On a real vehicle the radio
does all this and the filter is off.
"""

from __future__ import annotations

import heapq
import itertools
import logging
import math
import threading
import time
from collections.abc import Callable, Iterable

import numpy as np

from onboard.planner import geometry
from onboard.scenario import RadioConfig
from onboard.transport.radio import DEFAULT_ITERATIONS, RadioModel
from onboard.transport.radio import loss_draw as loss_draw  # re-exported
from onboard.wire import SERVICE_IDS, WorldMsg
from onboard.world import Obstacle

log = logging.getLogger(__name__)

DROP_REASONS = ("range", "blocked", "loss", "burst", "unknown_position")
KEEP_STEP_POSITIONS = 32  # per vehicle, the AgentState positions of this many recent steps
LOS_CACHE_MAX = 4096  # line-of-sight verdicts kept (the cache starts afresh when full)
CUT_CACHE_MAX = 8192  # cut links kept, by (peer, step, direction), as LOS_CACHE_MAX


class LinkFilter:
    """Decides, per inbound message, whether vehicle ``self_id`` hears it. Thread-safe."""

    def __init__(
        self,
        self_id: int,
        radio: RadioConfig,
        *,
        seed: int,
        lockstep: bool = False,
        iterations: int = DEFAULT_ITERATIONS,
    ) -> None:
        """``lockstep``: delays count in simulated time (see the module docstring);
        ``iterations``: ADMM iterations of a control update (the burst channel's slots)."""
        if radio.range_m <= 0.0:
            raise ValueError(f"radio.range_m must be positive, got {radio.range_m}")
        self.self_id = int(self_id)
        self.radio = radio
        self.seed = int(seed)
        self.lockstep = bool(lockstep)
        self.model = RadioModel(radio, self.seed, iterations=iterations)
        self._lock = threading.Lock()
        self._own_pos: np.ndarray | None = None
        self._positions: dict[int, np.ndarray] = {}
        self._blockers: tuple[Obstacle, ...] = ()
        self._static_blockers = True  # no blocker moves: a line of sight holds at any time
        # line-of-sight verdicts by (own position, other position, t_s or None if static),
        # for the blockers of the newest world
        self._los: dict[tuple[bytes, bytes, float | None], bool] = {}
        # positions from AgentStates by control step: a message of step k is judged on the two
        # vehicles' positions at step k, whatever the order the messages arrived in
        self._own_steps: dict[int, np.ndarray] = {}
        self._peer_steps: dict[int, dict[int, np.ndarray]] = {}
        # the t_s of those AgentStates (a moving blocker is judged at a message's t_s, which is
        # its sender's t_s of the step), and the links found cut, by (peer, step, outbound)
        self._own_step_t: dict[int, float] = {}
        self._peer_step_t: dict[int, dict[int, float]] = {}
        self._cuts: dict[tuple[int, int, bool], bool] = {}
        self.counters: dict[str, int] = dict.fromkeys(("consumed", *DROP_REASONS), 0)

    @property
    def latency_s(self) -> float:
        return float(self.radio.latency_s)

    @property
    def delays(self) -> bool:
        """True if the radio may deliver a message later than at once (delay or duplicate)."""
        return self.model.delays

    def timing(
        self, sender: int, seq: int, *, ident: Iterable[int] | None = None
    ) -> tuple[float, float | None]:
        """(delay [s], delay of a duplicate [s] or None) of a consumed message from ``sender``
        (``ident`` as for :meth:`allows`); no delay for the ground station, simulator and self."""
        if sender in SERVICE_IDS or sender == self.self_id:
            return 0.0, None
        key = tuple(ident) if ident is not None else (seq,)
        return self.model.timing(sender, self.self_id, key)

    def set_own_position(self, pos_m: np.ndarray) -> None:
        p = _point(pos_m)
        if p is not None:
            with self._lock:
                self._own_pos = p

    def update_world(self, world: WorldMsg) -> None:
        with self._lock:
            self._blockers = tuple(o for o in world.obstacles if o.blocks_radio)
            self._static_blockers = all(not np.any(o.velocity_mps) for o in self._blockers)
            self._los = {}
            self._cuts = {}

    def observe(self, sender: int, pos_m: np.ndarray) -> None:
        p = _point(pos_m)
        if p is not None:
            with self._lock:
                self._positions[int(sender)] = p

    def record_own_state(self, step: int, pos_m: np.ndarray, t_s: float | None = None) -> None:
        """Own position [m] at control step ``step`` (from the AgentState it publishes, whose
        ``t_s`` [s] it was)."""
        p = _point(pos_m)
        if p is None:
            return
        with self._lock:
            self._record(self._own_steps, step, p)
            if t_s is not None:
                self._record(self._own_step_t, step, float(t_s))
            self._own_pos = p

    def record_state(
        self, sender: int, step: int, pos_m: np.ndarray, t_s: float | None = None
    ) -> None:
        """``sender``'s position [m] at control step ``step`` (from its AgentState, of ``t_s``)."""
        p = _point(pos_m)
        if p is None:
            return
        with self._lock:
            self._record(self._peer_steps.setdefault(int(sender), {}), step, p)
            if t_s is not None:
                self._record(self._peer_step_t.setdefault(int(sender), {}), step, float(t_s))
            self._positions[int(sender)] = p

    @staticmethod
    def _record(table: dict, step: int, value: object) -> None:
        """Keep ``value`` (a checked position, or a t_s; never changed) as that of ``step``
        (``_lock`` held)."""
        if step < 0:
            return
        table.setdefault(int(step), value)  # the first state of a step counts
        if len(table) > KEEP_STEP_POSITIONS:
            for k in sorted(table)[: len(table) - KEEP_STEP_POSITIONS]:
                del table[k]

    def ready_for(self, sender: int, step: int) -> bool:
        """False while a message from ``sender`` should wait: a position of either vehicle is
        not known yet, or (``step`` >= 0) the AgentState of that step of either vehicle is due
        (it has sent step-stamped states, not yet this one)."""
        if sender in SERVICE_IDS or sender == self.self_id:
            return True
        with self._lock:
            if self._own_pos is None or sender not in self._positions:
                return False
            if step < 0:
                return True
            for table in (self._own_steps, self._peer_steps.get(sender)):
                if table and step not in table and step > max(table):
                    return False
        return True

    @staticmethod
    def _at(table: dict[int, np.ndarray] | None, step: int, fallback: np.ndarray | None):
        if not table or step < 0:
            return fallback
        if step in table:
            return table[step]
        earlier = [k for k in table if k <= step]
        return table[max(earlier)] if earlier else fallback

    def position_of(self, sender: int) -> np.ndarray | None:
        with self._lock:
            p = self._positions.get(sender)
            return None if p is None else p.copy()

    def judge(self, sender: int, t_s: float = 0.0, step: int = -1) -> str | None:
        """The geometric verdict alone (no loss, no counting): None, "range", "blocked", ...

        With ``step`` >= 0 the positions are those of the two vehicles' AgentStates of that
        step when known (else of the newest earlier step, else the newest seen at all)."""
        if sender in SERVICE_IDS or sender == self.self_id:
            return None
        with self._lock:
            own = self._at(self._own_steps, step, self._own_pos)
            other = self._at(self._peer_steps.get(sender), step, self._positions.get(sender))
            blockers, static, los = self._blockers, self._static_blockers, self._los
        if own is None or other is None:
            return "unknown_position"
        return self._geometry(sender, own, other, t_s, blockers, static, los)

    def _geometry(self, peer: int, own: np.ndarray, other: np.ndarray, t_s: float,
                  blockers: tuple[Obstacle, ...], static: bool, los: dict) -> str | None:
        """None, "range" or "blocked" for the link between this vehicle at ``own`` and ``peer``
        at ``other`` [m] at ``t_s``: the same verdict at both ends of the link."""
        # numpy's hypot, not math.dist: they differ in the last bit, which decides a message at
        # the range's edge, and lockstep flights of two versions are compared flight for flight
        if float(np.hypot(*(other - own))) > self.radio.range_m:
            return "range"
        if not blockers:
            return None
        # the segment from the lower id to the higher, so that both vehicles of a link compute
        # the same floating-point verdict (a sender leaves out whom its radio cannot reach,
        # :meth:`cut`, and the receiver must agree); the messages of one step of a sender are
        # judged on the same two positions: the line of sight is looked at once (per time too,
        # when a blocker moves)
        a, b = (own, other) if self.self_id < peer else (other, own)
        key = (a.tobytes(), b.tobytes(), None if static else float(t_s))
        clear = los.get(key)
        if clear is None:
            clear = geometry.line_of_sight(a, b, blockers, t_s)
            with self._lock:
                if los is self._los:  # not a verdict on an older world
                    if len(los) >= LOS_CACHE_MAX:
                        los.clear()
                    los[key] = clear
        return None if clear else "blocked"

    def own_step_t_is(self, step: int, t_s: float) -> bool:
        """True iff this vehicle's AgentState of ``step`` had ``t_s`` (that of its messages of
        the step, which the receivers judge at it)."""
        with self._lock:
            return self._own_step_t.get(step) == float(t_s)

    def cut(self, peer: int, step: int, *, outbound: bool) -> bool:
        """True iff range or line of sight certainly cut the link with ``peer`` for the
        messages of control step ``step``: both vehicles' AgentStates of that step are known
        and their positions give "range" or "blocked", at the t_s of the sender's state of the
        step (``outbound``: this vehicle sends). Both ends of the link reach the same answer,
        so a sender may leave such a peer out of a message's addressees
        (:meth:`onboard.transport.bus.SwarmBus.publish`) and the peer counts that message as
        not coming instead of waiting for it. False while anything is unknown."""
        if peer in SERVICE_IDS or peer == self.self_id or step < 0:
            return False
        key = (int(peer), int(step), bool(outbound))
        with self._lock:
            known = self._cuts.get(key)
            if known is not None:
                return known
            own = self._own_steps.get(step)
            other = self._peer_steps.get(peer, {}).get(step)
            t_s = (self._own_step_t if outbound else self._peer_step_t.get(peer, {})).get(step)
            blockers, static, los = self._blockers, self._static_blockers, self._los
        if own is None or other is None or t_s is None:
            return False  # not yet known: not kept
        verdict = self._geometry(peer, own, other, t_s, blockers, static, los) is not None
        with self._lock:
            if los is self._los:
                if len(self._cuts) >= CUT_CACHE_MAX:
                    self._cuts.clear()
                self._cuts[key] = verdict
        return verdict

    def allows(
        self,
        sender: int,
        seq: int,
        *,
        t_s: float = 0.0,
        ident: Iterable[int] | None = None,
        step: int = -1,
    ) -> str | None:
        """None if the message is consumed, else the drop reason (and it is counted).

        ``ident`` identifies the message for the radio's draws independently of ``seq`` (the
        bus passes (type, step, iteration) when the message has a step, so that runs repeat).
        """
        if sender in SERVICE_IDS or sender == self.self_id:
            return None
        reason = self.judge(sender, t_s, step)
        if reason is None:
            key = tuple(ident) if ident is not None else (seq,)
            reason = self.model.lost(sender, self.self_id, key)
        with self._lock:
            self.counters["consumed" if reason is None else reason] += 1
        return reason


def _point(pos_m: np.ndarray) -> np.ndarray | None:
    """A copy of the position ``pos_m`` as a float (2,) array [m], or None if not finite."""
    p = np.array(pos_m, dtype=float).reshape(2)
    x, y = p.tolist()
    return p if math.isfinite(x) and math.isfinite(y) else None


class DelayLine:
    """Runs callbacks after a wall-clock delay (``delay_s``, or one per callback), in the order
    they fall due, on one daemon thread."""

    def __init__(self, delay_s: float, name: str = "link-delay") -> None:
        self.delay_s = float(delay_s)
        self._heap: list[tuple[float, int, Callable[[], None]]] = []
        self._cv = threading.Condition()
        self._count = itertools.count()
        self._closed = False
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def submit(self, fn: Callable[[], None], delay_s: float | None = None) -> None:
        due = time.monotonic() + (self.delay_s if delay_s is None else max(0.0, delay_s))
        with self._cv:
            if self._closed:
                return
            heapq.heappush(self._heap, (due, next(self._count), fn))
            self._cv.notify()

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._closed and (not self._heap or self._heap[0][0] > time.monotonic()):
                    timeout = self._heap[0][0] - time.monotonic() if self._heap else None
                    self._cv.wait(timeout)
                if self._closed:
                    return
                _, _, fn = heapq.heappop(self._heap)
            try:
                fn()
            except Exception:
                log.exception("delayed delivery raised")

    def close(self) -> None:
        with self._cv:
            self._closed = True
            self._heap.clear()
            self._cv.notify_all()
        self._thread.join(timeout=1.0)
