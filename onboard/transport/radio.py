"""The emulated radio of one directed link: loss (independent and in bursts), delay, duplicates.

Pure and deterministic: every verdict of :class:`RadioModel` is a function of (seed, sender,
receiver, message identity) alone, so a message meets the same fate in every run, whatever the
order in which messages arrive or are asked about. No I/O, no clock; the bus applies the verdict
(:mod:`onboard.transport.bus`).

**Message identity.** A message of the control loop is identified by (type code, control step,
ADMM iteration) (``bus._ident``); a message without a step by its sequence number alone (which
differs between runs). Two messages with the same identity (the AgentState of a control update
and the ~10 Hz states between updates of the same step, where a link filter sees both: the
vehicles themselves no longer take the latter) meet the same fate.

**Independent loss.** A message is lost ("loss") if ``loss_draw(seed, sender, receiver, ident)
< loss_probability`` (the draw the link filter has always used, so runs that only set
``loss_probability`` lose the same messages as before).

**Burst loss** is a two-state Gilbert-Elliott channel per directed link: in the bad state every
message is lost ("burst"), in the good state a message is lost with ``loss_probability``. The
share of time in the bad state is ``burst_loss_probability`` (pi) and a bad period lasts
``mean_burst_length`` (L) messages on average: P(bad -> good) = b = 1 / L and P(good -> bad) =
a = pi b / (1 - pi). The chain runs over the link's *ordinals*: a control step has
``K = 2 m + 3`` slots (m = ADMM iterations of a control update)::

    slot 0: AgentState   1 + 2 it: AdmmX of iteration it   2 + 2 it: AdmmDuals of iteration it
    2 m + 1: GroupReport   2 m + 2: Telemetry              ordinal = step * K + slot

so the slots follow the order in which a control update sends. The chain steps once per slot
whether or not the link carries a message in it (the channel evolves with time, not with
traffic): "a message" of the burst length is one slot, which on a link between neighbours (who
exchange every kind) is exactly one message; on a link that carries fewer kinds a burst covers
fewer real messages. Iterations from m on (the initial iterations of the first update) and
messages without a step have no slot: their state is an independent draw, bad with probability
pi. Altogether a share pi + (1 - pi) ``loss_probability`` of the messages is lost.

The chain is realised by coupled draws, one uniform u_n per ordinal: u_n < a sends either state
to bad, u_n >= 1 - b sends either state to good, anything between keeps the state. For a <= 1 - b
(L >= 1 / (1 - pi): bad periods no shorter than independent losses would give them; checked at
load) this is exactly the chain's transition from either state, so the state at ordinal n is the
verdict of the last such "decisive" draw at or before n, found without running the chain from a
start. The draws come in blocks of ``BLOCK`` ordinals from a numpy Generator seeded with (seed,
sender, receiver, block); the states of a block are cached per link. The search goes back to
the start of the previous epoch of ``EPOCH_BLOCKS`` blocks (at least 16384 ordinals); should no
decisive draw lie there, the state is the epoch's draw from the stationary distribution
(probability below 1e-7 for L <= 1000).

**Delay** of a message [s]: ``latency_s + jitter_s * E`` with E ~ Exp(1) drawn per message: the
latency is the floor, the jitter the mean (and standard deviation) of a queueing delay on top;
never negative. Messages of one link overtake each other when their delays differ (reordering
follows from the jitter).

**Kernel mode** (``radio.mode = "kernel"``): the model applies nothing (a perfect channel,
:func:`application_radio`); the kernel's ``tc netem`` on each vehicle's network interface
loses, delays and duplicates packets instead, below Zenoh's transport.

**Duplicates**: with ``duplicate_probability`` a copy of a message arrives as well, after
``delay + jitter_s * E'`` (queued anew: after the original, at the same time when jitter is 0).
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import struct
import threading
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from onboard import wire
from onboard.scenario import PlannerConfig, RadioConfig

BLOCK = 1024  # ordinals per block of Gilbert-Elliott draws
EPOCH_BLOCKS = 16  # the last decisive draw is searched back to the start of the previous epoch
KEEP_BLOCKS = 32  # cached blocks per link (32 KiB)
DEFAULT_ITERATIONS = PlannerConfig.admm_iterations
MAX_MEAN_BURST_LENGTH = 1000.0

_CODE_STATE = wire.TYPE_CODES[wire.AgentState]
_CODE_X = wire.TYPE_CODES[wire.AdmmX]
_CODE_DUAL = wire.TYPE_CODES[wire.AdmmDuals]
_CODE_GROUP = wire.TYPE_CODES[wire.GroupReport]
_CODE_TELEMETRY = wire.TYPE_CODES[wire.Telemetry]

# streams of per-message draws, one hash domain each ("" is the independent loss draw)
_STREAM_BURST = b"radio/burst"  # state of a message without an ordinal
_STREAM_DELAY = b"radio/delay"
_STREAM_DUPLICATE = b"radio/duplicate"
_STREAM_COPY_DELAY = b"radio/copy-delay"
_SEED_TAG_BLOCK = 0x4745  # "GE": numpy seed words of the Gilbert-Elliott blocks
_SEED_TAG_START = 0x4746  # the stationary draw where no decisive draw was found


def loss_draw(
    seed: int, sender: int, receiver: int, ident: Iterable[int], stream: bytes = b""
) -> float:
    """A uniform number in [0, 1) fixed by its arguments (SHA-256 based); ``stream`` names an
    independent sequence of draws (the default one is the independent loss draw)."""
    h = hashlib.sha256(stream)
    h.update(struct.pack("<qqq", int(seed), int(sender), int(receiver)))
    for v in ident:
        h.update(struct.pack("<q", int(v) & 0x7FFFFFFFFFFFFFFF))
    return int.from_bytes(h.digest()[:8], "little") / 2.0**64


def slots_per_step(iterations: int) -> int:
    """K: slots of the link ordinals per control step with ``iterations`` ADMM iterations."""
    return 2 * int(iterations) + 3


def link_ordinal(ident: tuple[int, ...], iterations: int) -> int | None:
    """The ordinal of a message (type code, step, iteration) on its link, or None if it has no
    slot (no step, an unknown kind, or an iteration >= ``iterations``)."""
    if len(ident) != 3:
        return None
    code, step, it = (int(v) for v in ident)
    if step < 0 or it < 0:
        return None
    k = slots_per_step(iterations)
    if code == _CODE_STATE:
        slot = 0
    elif code in (_CODE_X, _CODE_DUAL) and it < iterations:
        slot = 1 + 2 * it + (code == _CODE_DUAL)
    elif code == _CODE_GROUP:
        slot = k - 2
    elif code == _CODE_TELEMETRY:
        slot = k - 1
    else:
        return None
    return step * k + slot


def burst_transitions(burst_loss_probability: float, mean_burst_length: float) -> tuple[float, float]:
    """(P(good -> bad), P(bad -> good)) per message of the Gilbert-Elliott chain."""
    pi = float(burst_loss_probability)
    b = 1.0 / float(mean_burst_length)
    return pi * b / (1.0 - pi), b


def check_radio(radio: RadioConfig) -> None:
    """Raise ValueError naming the field if ``radio``'s loss, delay or duplicate parameters are out
    of range (the scenario loader checks the same with its own messages)."""
    for name in ("loss_probability", "duplicate_probability"):
        value = getattr(radio, name)
        if not 0.0 <= value <= 1.0:
            raise ValueError(f"radio.{name} must be in [0, 1], got {value}")
    if not 0.0 <= radio.burst_loss_probability < 1.0:
        raise ValueError(
            f"radio.burst_loss_probability must be in [0, 1), got {radio.burst_loss_probability}"
        )
    for name in ("latency_s", "jitter_s"):
        value = getattr(radio, name)
        if not (math.isfinite(value) and value >= 0.0):
            raise ValueError(f"radio.{name} must be >= 0, got {value}")
    low = 1.0 / (1.0 - radio.burst_loss_probability)
    if not low - 1e-12 <= radio.mean_burst_length <= MAX_MEAN_BURST_LENGTH:
        raise ValueError(
            f"radio.mean_burst_length must be in [{low:.4g}, {MAX_MEAN_BURST_LENGTH:g}] "
            f"(1 / (1 - burst_loss_probability) at least), got {radio.mean_burst_length}"
        )


def application_radio(radio: RadioConfig) -> RadioConfig:
    """What the application's radio applies of ``radio``: all of it in ``mode = "app"``;
    in ``mode = "kernel"`` nothing (no loss, delay or duplicates: ``tc netem`` does them on the
    vehicles' interfaces, :mod:`sim_bridge.netns`), the link filter still judging geometry."""
    if getattr(radio, "mode", "app") != "kernel":
        return radio
    return dataclasses.replace(radio, loss_probability=0.0, latency_s=0.0, jitter_s=0.0,
                               burst_loss_probability=0.0, duplicate_probability=0.0)


@dataclass(frozen=True)
class RadioVerdict:
    """What the radio does with one message on one link."""

    lost: str | None  # None, "loss" (good state) or "burst" (bad state of the channel)
    delay_s: float  # delay of the message [s], >= 0
    copy_delay_s: float | None  # delay of its duplicate [s] (>= delay_s); None: no duplicate


class RadioModel:
    """Loss, delay and duplicates of every directed link for one seed (see the module docstring).

    ``iterations`` is the number of ADMM iterations of a control update (it lays out the link
    ordinals of the burst channel). Thread-safe; verdicts do not depend on the order of calls.
    """

    def __init__(
        self, radio: RadioConfig, seed: int, *, iterations: int = DEFAULT_ITERATIONS
    ) -> None:
        check_radio(radio)
        radio = application_radio(radio)
        if iterations < 1:
            raise ValueError(f"iterations must be >= 1, got {iterations}")
        self.radio = radio
        self.seed = int(seed)
        self.iterations = int(iterations)
        self._to_bad, self._to_good = burst_transitions(
            radio.burst_loss_probability, radio.mean_burst_length
        )
        self._lock = threading.Lock()
        self._blocks: dict[tuple[int, int], dict[int, np.ndarray]] = {}

    @property
    def delays(self) -> bool:
        """True if some message may be delivered later than at once (delay or duplicate)."""
        r = self.radio
        return r.latency_s > 0.0 or r.jitter_s > 0.0 or r.duplicate_probability > 0.0

    # ------------------------------------------------------------ verdicts

    def lost(self, sender: int, receiver: int, ident: tuple[int, ...]) -> str | None:
        """None if the message gets through, else "burst" or "loss"."""
        r = self.radio
        if r.burst_loss_probability > 0.0 and self._bad(sender, receiver, ident):
            return "burst"
        if r.loss_probability > 0.0 and loss_draw(self.seed, sender, receiver, ident) < r.loss_probability:
            return "loss"
        return None

    def timing(
        self, sender: int, receiver: int, ident: tuple[int, ...]
    ) -> tuple[float, float | None]:
        """(delay [s], delay of the duplicate [s] or None) of a message that gets through."""
        r = self.radio
        delay_s = r.latency_s + self._jitter(sender, receiver, ident, _STREAM_DELAY)
        copy_s = None
        if r.duplicate_probability > 0.0:
            u = loss_draw(self.seed, sender, receiver, ident, _STREAM_DUPLICATE)
            if u < r.duplicate_probability:
                copy_s = delay_s + self._jitter(sender, receiver, ident, _STREAM_COPY_DELAY)
        return delay_s, copy_s

    def verdict(self, sender: int, receiver: int, ident: tuple[int, ...]) -> RadioVerdict:
        """The whole verdict on one message (timing as if it got through)."""
        delay_s, copy_s = self.timing(sender, receiver, ident)
        return RadioVerdict(self.lost(sender, receiver, ident), delay_s, copy_s)

    def in_burst(self, sender: int, receiver: int, ordinal: int) -> bool:
        """The Gilbert-Elliott state of the link at ``ordinal`` >= 0: True in the bad state."""
        block, k = divmod(int(ordinal), BLOCK)
        return bool(self._block(sender, receiver, block)[k])

    def _jitter(self, sender: int, receiver: int, ident: tuple[int, ...], stream: bytes) -> float:
        if self.radio.jitter_s <= 0.0:
            return 0.0
        u = loss_draw(self.seed, sender, receiver, ident, stream)
        return self.radio.jitter_s * -math.log1p(-u)

    def _bad(self, sender: int, receiver: int, ident: tuple[int, ...]) -> bool:
        ordinal = link_ordinal(ident, self.iterations)
        if ordinal is None:
            u = loss_draw(self.seed, sender, receiver, ident, _STREAM_BURST)
            return u < self.radio.burst_loss_probability
        return self.in_burst(sender, receiver, ordinal)

    # ------------------------------------------------------------ the chain

    def _decisions(self, sender: int, receiver: int, block: int) -> np.ndarray:
        """Per ordinal of ``block``: 1 (to bad), 0 (to good) or -1 (keep the state)."""
        rng = np.random.default_rng([self.seed, sender, receiver, block, _SEED_TAG_BLOCK])
        u = rng.random(BLOCK)
        return np.where(u < self._to_bad, 1, np.where(u >= 1.0 - self._to_good, 0, -1))

    def _entry_state(self, sender: int, receiver: int, block: int) -> int:
        """The state just before the first ordinal of ``block``: the last decisive draw from the
        start of the previous epoch on, else the stationary draw of the block's epoch (a fixed
        function of the draws, so cached and fresh evaluations agree)."""
        epoch = block // EPOCH_BLOCKS
        if block % EPOCH_BLOCKS:  # same epoch, same search window: the cached state is valid
            with self._lock:
                before = self._blocks.get((sender, receiver), {}).get(block - 1)
            if before is not None:
                return int(before[-1])
        for earlier in range(block - 1, max(0, (epoch - 1) * EPOCH_BLOCKS) - 1, -1):
            d = self._decisions(sender, receiver, earlier)
            decisive = np.flatnonzero(d >= 0)
            if decisive.size:
                return int(d[decisive[-1]])
        rng = np.random.default_rng([self.seed, sender, receiver, epoch, _SEED_TAG_START])
        return int(rng.random() < self.radio.burst_loss_probability)

    def _block(self, sender: int, receiver: int, block: int) -> np.ndarray:
        link = (int(sender), int(receiver))
        with self._lock:
            cached = self._blocks.get(link, {}).get(block)
        if cached is not None:
            return cached
        d = self._decisions(*link, block)
        last = np.maximum.accumulate(np.where(d >= 0, np.arange(BLOCK), -1))
        # the ordinals before the block's first decisive draw keep the state it was entered in
        entry = self._entry_state(*link, block) if last[0] < 0 else 0
        states = np.where(last >= 0, d[np.maximum(last, 0)], entry).astype(bool)
        with self._lock:
            blocks = self._blocks.setdefault(link, {})
            blocks[block] = states
            if len(blocks) > KEEP_BLOCKS:
                del blocks[max(blocks, key=lambda b: (abs(b - block), b))]  # the farthest
        return states
