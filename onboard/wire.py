"""The wire contract: every message that crosses Zenoh, its key expression and its codec.

This is the only module that defines message schemas. Everything else imports it.
Positions are [m; local NED x north, y east]; times are seconds of simulated or flight time.

Codec. A payload is a msgpack array ``[signed, tag]`` (:func:`seal`): ``signed`` is the msgpack
encoding of ``[SCHEMA_VERSION, type_code, sender, seq, t_s, body]`` as bytes. ``tag`` is binary:

- sent with the swarm key: the HMAC-SHA256 of ``signed`` under it (32 bytes);
- sent without a key: a keyless checksum of ``signed``, BLAKE2b with an 8-byte digest and the
  personalisation ``swarm-wire-v1`` (:func:`checksum`, 8 bytes), so that a payload corrupted in
  transit (a flipped bit in its seq, say) is dropped instead of being taken for a real message.
  It protects integrity only: anyone can compute it.

``decode`` with a key requires an HMAC tag that verifies (reasons ``unsigned``, ``bad_tag``).
Without a key it checks a checksum (a mismatch has reason ``checksum``, counted as malformed),
takes an HMAC tag unchecked (it cannot verify one; ``authenticated`` is False) and takes the
nil tag of payloads made before the checksum existed (older recordings) unchecked too; a bit
flip cannot turn a tag into nil (the payload would no longer be one msgpack array of two).
Arrays travel as ``[shape, little-endian float64 bytes]``. ``decode`` checks everything (type,
shape, finiteness, ranges, sizes) and raises only :class:`~onboard.errors.DecodeError` whose
``reason`` names what was wrong, for drop counters.

A body is a msgpack array of the message's fields in a fixed order (sender and t_s travel in
the envelope). A field added later, with a default, is appended at the end and the decoder also
accepts the shorter body of an older sender (AdmmX neighbour proposal and group, Telemetry
members, the inputs of the update and the members of its assignment, and of the inputs the
operator command flown, the recipients of AdmmX and AdmmDuals, the group report and the duals
an AgentState carries). Operator commands (:class:`Command` on ``gs/cmd``, answered by
:class:`CommandAck` on ``agent/<i>/cmd_ack``) are judged by :mod:`onboard.commands`. ``encode`` refuses (EncodeError) anything ``decode`` would refuse: nothing non-finite
or mis-shaped is ever sent.

Addressed messages. The x of the later ADMM iterations and the duals bundles name their
``recipients`` (the vehicles that may count the sender as a neighbour, chosen by
:class:`onboard.core.AgentCore`) in the key, as a chunk ``_3_7_12_`` after ``/to/``, and,
signed, in the body; an empty list (the plain key) is every vehicle. A vehicle subscribes to
the plain keys and to the keys that name it (:func:`vehicle_admm_keys`, with Zenoh's in-chunk
wildcard ``$*``), so Zenoh hands an addressed message to its recipients only; ground tools
take every key (:func:`sub_keys`). The key must agree with the body (:func:`key_matches_message`).
"""

from __future__ import annotations

import hashlib
import itertools
import math
import re
import struct
import sys
from dataclasses import dataclass, field

import msgpack
import numpy as np

from onboard.auth import TAG_BYTES, SwarmKey
from onboard.errors import DecodeError, SwarmError
from onboard.world import Obstacle

SCHEMA_VERSION = 1
GROUND_ID = 65535  # sender id of the ground station
SIM_ID = 65534  # sender id of the simulator (world publisher)


# ---------------------------------------------------------------- messages


@dataclass(frozen=True)
class AgentState:
    """``agent/<i>/state``: i -> all, at every control update; ``agent/<i>/state/between``
    at 10 Hz between updates (for the ground tools).

    The state of a control update carries ``report``, the sender's :class:`GroupReport` of its
    previous update (its class and group view; None at the first update and between updates):
    the vehicles take the reports from the states, so a vehicle receives one message and waits
    one round less per update and vehicle heard (the report alone goes to the ground tools,
    on time for their assignments). A report older than the state only (``step``
    below the state's): it is refused otherwise.

    It carries ``duals`` too, the sender's :class:`AdmmDuals` of the last ADMM iteration of its
    previous update (None at the first update and between updates). Those duals are consumed
    only by the next update's warm start (:meth:`onboard.core.AgentCore.states_arrived`), so
    they need no message and no wait of their own (with ``planner.duals_in_state``).
    Of the same sender and a step before the state's; refused otherwise. A receiver decodes
    only its own entry (see :func:`decode`)."""

    sender: int
    t_s: float
    pos_m: np.ndarray  # (2,)
    vel_mps: np.ndarray  # (2,)
    mode: str  # "init" | "flying" | "holding" | "arrived" | "landing" | "no_autopilot" | "stopping"
    health: int = 0  # bit flags, see HEALTH_*
    step: int = -1  # control step this state belongs to (lockstep), -1 if none
    report: GroupReport | None = None  # the sender's group report of its previous update
    duals: AdmmDuals | None = None  # its duals of the last iteration of its previous update


HEALTH_OK = 0
HEALTH_NO_WORLD = 1
HEALTH_NO_NEIGHBOURS = 2
HEALTH_SOLVER_FALLBACK = 4
HEALTH_AUTOPILOT_LOST = 8
# the autopilot left the mode that takes the companion's setpoints (offboard / guided) in flight:
# a failsafe or the pilot; the vehicle no longer flies its plans, the others avoid it as lost
HEALTH_NOT_IN_CONTROL = 16
# the radio hold: it heard too few of the vehicles in radio reach lately, and brakes to a hold
# until it hears them again (onboard.core.HeardShare)
HEALTH_RADIO_HOLD = 32


@dataclass(frozen=True)
class AdmmX:
    """``agent/<i>/admm/x[/to/_<j>_<k>_]``: planned positions x_i over the horizon (H, 2); at
    iteration 0 to every vehicle (the neighbour relation is settled from it), later to the
    vehicles that may count i as a neighbour (``recipients``)."""

    sender: int
    t_s: float
    step: int
    iteration: int
    positions_m: np.ndarray  # (H, 2)
    # the neighbours it proposes for this step (its nearest audible group members); receivers make
    # the neighbour relation symmetric: j in N_i iff j proposes i or i proposes j
    proposed_neighbours: tuple[int, ...] = ()
    group_id: int = -1  # the group it flies in
    # the vehicles it is addressed to (sorted; empty: every vehicle), see :func:`key_for`
    recipients: tuple[int, ...] = ()


@dataclass(frozen=True)
class AdmmDual:
    """z_{i->j} and lambda_{i->j} over the horizon: what i computed for its neighbour j at one
    ADMM iteration. Not a message of its own: it travels in i's :class:`AdmmDuals`."""

    sender: int
    receiver: int
    t_s: float
    step: int
    iteration: int
    z_m: np.ndarray  # (H, 2)
    lam: np.ndarray  # (H, 2)


@dataclass(frozen=True)
class AdmmDuals:
    """``agent/<i>/admm/duals[/to/_<j>_<k>_]``: one per vehicle and ADMM iteration, carrying
    the :class:`AdmmDual` for every vehicle i counts as its neighbour (possibly none).

    Sent to every vehicle that may count i as its neighbour (``recipients``, chosen by the
    sender's :class:`~onboard.core.AgentCore`), not only to those i counts: the two may
    disagree about being neighbours when one of them lost the other's x, and a vehicle waiting
    for i's duals learns from the bundle that i has none for it (a wait ends as soon as every
    message that can come has come). Every entry has i's ``sender``, ``t_s``, ``step`` and
    ``iteration``.
    """

    sender: int
    t_s: float
    step: int
    iteration: int
    duals: tuple[AdmmDual, ...] = ()
    # the vehicles it is addressed to (sorted, every entry's receiver among them; empty: every
    # vehicle), see :func:`key_for`
    recipients: tuple[int, ...] = ()

    def for_receiver(self, j: int) -> AdmmDual | None:
        """The entry addressed to ``j``, if any."""
        for d in self.duals:
            if d.receiver == j:
                return d
        return None


@dataclass(frozen=True)
class GroupReport:
    """The homology class of a vehicle's plan and its group view, of one control update.

    ``agent/<i>/group``: i -> the ground tools (ground station, recorder, monitor), at the
    end of the update. The vehicles do not subscribe to it: each takes the others' reports
    from their next :class:`AgentState` (``report``), which carries the same report. A
    :class:`~onboard.transport.bus.SwarmBus` keeps either in :meth:`latest_group_reports`;
    its GroupReport callbacks see the reports sent alone."""

    sender: int
    t_s: float
    step: int
    hclass: tuple[tuple[int, int], ...]  # sparse winding numbers: ((obstacle_id, winding), ...)
    visible: tuple[int, ...]  # agents it can hear
    members: tuple[int, ...]  # its view of its group (sorted, includes itself)
    group_id: int
    epoch: int  # assignment epoch it is flying
    h_scalar: tuple[float, float] = (float("nan"), float("nan"))  # paper's H (re, im), report only


@dataclass(frozen=True)
class UpdateInputs:
    """What one control update consumed, so that a replay can feed exactly those inputs.

    Each message is named by its sender and what identifies it among that sender's messages,
    because a late or lost message is replaced by an older one of the same sender: the live
    vehicles it counted (``alive``), the AgentStates it used (``states``: (sender, t_s)), per
    ADMM iteration the AdmmX (``xs[it]``: (sender, step, iteration)) and the AdmmDuals
    (``duals[it]``: the same), and the GroupReports (``reports``: (sender, step)); the ``t_s``
    of the world message it planned with (None: none, it used the scenario's obstacles) and
    the assignment epoch it flew (0: the scenario's initial mission).
    """

    alive: tuple[int, ...] = ()
    states: tuple[tuple[int, float], ...] = ()
    xs: tuple[tuple[tuple[int, int, int], ...], ...] = ()
    duals: tuple[tuple[tuple[int, int, int], ...], ...] = ()
    reports: tuple[tuple[int, int], ...] = ()
    world_t_s: float | None = None
    epoch: int = 0
    command_seq: int = 0  # the operator command it flew (0: none); appended in a later version


@dataclass(frozen=True)
class Telemetry:
    """``agent/<i>/telemetry``: i -> ground."""

    sender: int
    t_s: float
    step: int
    mode: str
    pos_m: np.ndarray  # (2,)
    vel_mps: np.ndarray  # (2,)
    plan_m: np.ndarray  # (H, 2)
    neighbours: tuple[int, ...]
    group_id: int
    epoch: int
    prediction_ms: float
    coordination_ms: float
    waiting_ms: float
    update_ms: float
    primal_residual: float
    dual_residual: float
    fitness_deg: float
    solver_status: str
    slack: float
    arrived: bool
    counters: dict[str, int] = field(default_factory=dict)  # link-filter and decode counters
    # its group view after this step's update (sorted, includes itself); empty if not reported.
    # The ground station answers a confirmed split/merge from this before the next step starts.
    members: tuple[int, ...] = ()
    # the inputs this step's update used (None: not reported, an older sender)
    inputs: UpdateInputs | None = None
    # the members of the group of the assignment it flies (its epoch's); empty if not reported.
    # A restarted ground station rebuilds the current epoch's partition from these.
    mission_members: tuple[int, ...] = ()


@dataclass(frozen=True)
class Assignment:
    """``gs/assign/<i>``: ground -> i; its group, destination and formation."""

    sender: int
    t_s: float
    receiver: int
    epoch: int
    group_id: int
    members: tuple[int, ...]
    destination_m: np.ndarray  # (2,) its own slot position at the destination
    group_center_m: np.ndarray  # (2,) the group's formation centre at the destination
    offsets_m: dict[int, np.ndarray]  # neighbour j -> desired (p_i - p_j) (2,) for every member j
    # the control step from which the vehicle flies it (-1: at once). Every vehicle of a split or
    # merge switches at the same step, which keeps lockstep runs repeatable.
    apply_step: int = -1


@dataclass(frozen=True)
class WorldMsg:
    """``world/obstacles``: sim -> all; static and moving obstacles at time ``t_s``."""

    sender: int
    t_s: float
    bottom_left_m: np.ndarray  # (2,)
    top_right_m: np.ndarray  # (2,)
    obstacles: tuple[Obstacle, ...]


COMMAND_KINDS = ("takeoff", "hold", "resume", "goto", "return", "land")
MAX_COMMAND_SEQ = 2**62  # command sequence numbers are 1 .. MAX_COMMAND_SEQ


@dataclass(frozen=True)
class Command:
    """``gs/cmd``: ground -> all; an operator command (see :mod:`onboard.commands`).

    ``cmd_seq`` names the command and orders it: a vehicle flies the newest command it accepted
    and refuses one not newer than the newest (``stale``) or a payload it has seen (``replay``);
    the same ``cmd_seq`` sent again (a re-send, another envelope seq) is acknowledged again and
    changes nothing. ``targets`` empty: every vehicle. ``goal_m`` is the new formation centre of
    ``goto`` (zeros otherwise), ``formation`` the formation it names ("" : the scenario's).
    ``apply_step``: the control step from which the vehicles fly it (-1: at once), so that a
    lockstep run is repeatable.
    """

    sender: int
    t_s: float
    cmd_seq: int
    kind: str
    targets: tuple[int, ...] = ()
    goal_m: np.ndarray = field(default_factory=lambda: np.zeros(2))
    formation: str = ""
    apply_step: int = -1


@dataclass(frozen=True)
class CommandAck:
    """``agent/<i>/cmd_ack``: i -> ground; vehicle i's answer to command ``cmd_seq``:
    ``accepted`` (it flies it from ``apply_step``, or flies it already) or refused with
    ``reason`` (``stale``: not newer than the newest it accepted)."""

    sender: int
    t_s: float
    cmd_seq: int
    accepted: bool
    reason: str = ""
    step: int = -1  # its newest control step when it answered


MESSAGE_TYPES = (AgentState, AdmmX, AdmmDuals, GroupReport, Telemetry, Assignment, WorldMsg,
                 Command, CommandAck)


# ---------------------------------------------------------------- key expressions


def key_root(swarm_id: str) -> str:
    return f"swarm/{swarm_id}"


def key_state(swarm_id: str, i: int, *, between: bool = False) -> str:
    """``agent/<i>/state``: the state of a control update (and before the mission, and while the
    autopilot link is lost); ``between``: ``agent/<i>/state/between``, the states a vehicle
    publishes between its control updates for the ground tools, which no vehicle subscribes to
    (see :func:`vehicle_state_key`)."""
    base = f"swarm/{swarm_id}/agent/{i}/state"
    return f"{base}/between" if between else base


def _to_chunk(recipients: tuple[int, ...]) -> str:
    """The recipients chunk of an addressed key: ``_3_7_12_`` (ids in order)."""
    return "_" + "_".join(str(int(r)) for r in recipients) + "_"


def key_admm_x(swarm_id: str, i: int, recipients: tuple[int, ...] = ()) -> str:
    base = f"swarm/{swarm_id}/agent/{i}/admm/x"
    return f"{base}/to/{_to_chunk(recipients)}" if recipients else base


def key_admm_duals(swarm_id: str, i: int, recipients: tuple[int, ...] = ()) -> str:
    base = f"swarm/{swarm_id}/agent/{i}/admm/duals"
    return f"{base}/to/{_to_chunk(recipients)}" if recipients else base


def key_group(swarm_id: str, i: int) -> str:
    return f"swarm/{swarm_id}/agent/{i}/group"


def key_telemetry(swarm_id: str, i: int) -> str:
    return f"swarm/{swarm_id}/agent/{i}/telemetry"


def key_assign(swarm_id: str, i: int) -> str:
    return f"swarm/{swarm_id}/gs/assign/{i}"


def key_world(swarm_id: str) -> str:
    return f"swarm/{swarm_id}/world/obstacles"


def key_command(swarm_id: str) -> str:
    return f"swarm/{swarm_id}/gs/cmd"


def key_command_ack(swarm_id: str, i: int | str) -> str:
    """Vehicle ``i``'s command acknowledgements (``"*"``: every vehicle's)."""
    return f"swarm/{swarm_id}/agent/{i}/cmd_ack"


def key_alive(swarm_id: str, i: int | str) -> str:
    return f"swarm/{swarm_id}/alive/{i}"


def key_alive_any(swarm_id: str | None = None) -> str:
    """Every liveliness token of ``swarm_id``, or of every swarm (None): for discovery."""
    return f"swarm/{swarm_id or '*'}/alive/*"


# ---------------------------------------------------------------- limits and identifiers

MAX_PAYLOAD_BYTES = 512 * 1024  # no payload, encoded or received, is larger
MAX_KEY_CHARS = 256  # no key, made or parsed, is longer
MAX_HORIZON = 256  # rows of any (H, 2) array
MAX_AGENTS = 1000  # agent ids are 0 .. MAX_AGENTS - 1
MAX_OBSTACLES = 2000
MAX_LIST = 1024  # members, visible, neighbours, offsets, hclass entries
MAX_COUNTERS = 256
MAX_STR = 64
MAX_SEQ = 2**63 - 1
CHECKSUM_BYTES = 8  # the keyless tag of an unsigned payload
_CHECKSUM_PERSON = b"swarm-wire-v1"
_INT64 = (-(2**63), 2**63 - 1)
_LITTLE_ENDIAN = sys.byteorder == "little"  # arrays decode as views of the payload
_VEC2 = struct.Struct("<2d")

SERVICE_IDS = (GROUND_ID, SIM_ID)

# code 3 was the per-receiver AdmmDual of the first wire version; it is not reused
TYPE_CODES: dict[type, int] = {AgentState: 1, AdmmX: 2, GroupReport: 4, Telemetry: 5,
                               Assignment: 6, WorldMsg: 7, AdmmDuals: 8, Command: 9,
                               CommandAck: 10}
TYPES_BY_CODE: dict[int, type] = {k: t for t, k in TYPE_CODES.items()}

# kinds returned by parse_key
KIND_STATE = "state"
KIND_ADMM_X = "admm_x"
KIND_ADMM_DUALS = "admm_duals"
KIND_GROUP = "group"
KIND_TELEMETRY = "telemetry"
KIND_ASSIGN = "assign"
KIND_WORLD = "world"
KIND_ALIVE = "alive"
KIND_COMMAND = "command"
KIND_COMMAND_ACK = "command_ack"

KIND_OF_TYPE: dict[type, str] = {
    AgentState: KIND_STATE,
    AdmmX: KIND_ADMM_X,
    AdmmDuals: KIND_ADMM_DUALS,
    GroupReport: KIND_GROUP,
    Telemetry: KIND_TELEMETRY,
    Assignment: KIND_ASSIGN,
    WorldMsg: KIND_WORLD,
    Command: KIND_COMMAND,
    CommandAck: KIND_COMMAND_ACK,
}

AUTH_REASONS = ("bad_tag", "unsigned", "sender_mismatch", "replay")


class EncodeError(SwarmError, ValueError):
    """A message cannot be put on the wire (non-finite array, wrong shape, out of range)."""


def is_agent_id(i: object) -> bool:
    return isinstance(i, int) and not isinstance(i, bool) and 0 <= i < MAX_AGENTS


def check_swarm_id(swarm_id: str) -> str:
    """Return ``swarm_id`` if usable as one key chunk; raise ValueError naming it otherwise."""
    if not isinstance(swarm_id, str) or not _SWARM_ID_RE.fullmatch(swarm_id):
        raise ValueError(
            f"swarm id {swarm_id!r}: expected 1-64 characters of letters, digits, '_', '-' or '.'"
        )
    return swarm_id


_SWARM_ID_RE = re.compile(r"[A-Za-z0-9_.\-]{1,64}")


# ---------------------------------------------------------------- key expressions (parse)


@dataclass(frozen=True)
class ParsedKey:
    """A key of the wire contract split into its parts. ``agent_id`` is the publishing agent
    (for ``assign``: the receiving agent; for ``alive``: the token's id, None if not a number).
    ``peer_id`` is unused (None) by the keys of this version. ``to``: the recipients of an
    addressed ``admm/x`` or ``admm/duals`` key (empty: sent to every vehicle)."""

    swarm_id: str
    kind: str
    agent_id: int | None = None
    peer_id: int | None = None
    name: str = ""  # the raw last chunk of an ``alive`` key
    to: tuple[int, ...] = ()
    between: bool = False  # ``agent/<i>/state/between``: a state between control updates


def _parse_id(chunk: str, key_expr: str) -> int:
    if not chunk.isdigit() or len(chunk) > 6 or (len(chunk) > 1 and chunk[0] == "0"):
        raise DecodeError(f"key {key_expr!r}: {chunk!r} is not an id", reason="key")
    return int(chunk)


#: keys parsed before (a swarm's few hundred keys recur on every message); bounded
_PARSED: dict[str, ParsedKey] = {}
_PARSED_MAX = 4096


def parse_key(key_expr: str) -> ParsedKey:
    """Split a concrete key of ``swarm/<swarm-id>/...``; DecodeError(reason="key") otherwise."""
    hit = _PARSED.get(key_expr) if type(key_expr) is str else None
    if hit is not None:
        return hit
    parsed = _parse_key(key_expr)
    if len(_PARSED) >= _PARSED_MAX:
        _PARSED.clear()
    _PARSED[key_expr] = parsed
    return parsed


def _increasing(ids: tuple[int, ...] | list[int]) -> bool:
    return all(a < b for a, b in itertools.pairwise(ids))


_TO_CHUNK_RE = re.compile(r"_(?:(?:0|[1-9][0-9]{0,5})_)+")


def _parse_to(chunk: str, key_expr: str) -> tuple[int, ...]:
    """The recipients of an addressed key's last chunk (ids strictly increasing)."""
    if not _TO_CHUNK_RE.fullmatch(chunk):
        raise DecodeError(f"key {key_expr!r}: {chunk!r} is not a list of recipients",
                          reason="key")
    ids = tuple(int(c) for c in chunk[1:-1].split("_"))
    if not _increasing(ids) or ids[-1] >= MAX_AGENTS:
        raise DecodeError(f"key {key_expr!r}: recipients {chunk!r} not increasing ids below "
                          f"{MAX_AGENTS}", reason="key")
    return ids


def _parse_key(key_expr: str) -> ParsedKey:
    if not isinstance(key_expr, str) or len(key_expr) > MAX_KEY_CHARS:
        raise DecodeError(f"key is not a string of at most {MAX_KEY_CHARS} characters",
                          reason="key")
    parts = key_expr.split("/")
    if len(parts) < 3 or parts[0] != "swarm" or not _SWARM_ID_RE.fullmatch(parts[1]):
        raise DecodeError(f"key {key_expr!r}: expected swarm/<swarm-id>/...", reason="key")
    sid, rest = parts[1], parts[2:]
    if rest[0] == "agent" and len(rest) >= 3:
        i = _parse_id(rest[1], key_expr)
        tail = rest[2:]
        if tail == ["state"]:
            return ParsedKey(sid, KIND_STATE, i)
        if tail == ["state", "between"]:
            return ParsedKey(sid, KIND_STATE, i, between=True)
        if tail == ["admm", "x"]:
            return ParsedKey(sid, KIND_ADMM_X, i)
        if tail == ["admm", "duals"]:
            return ParsedKey(sid, KIND_ADMM_DUALS, i)
        if len(tail) == 4 and tail[0] == "admm" and tail[2] == "to" and tail[1] in ("x", "duals"):
            kind = KIND_ADMM_X if tail[1] == "x" else KIND_ADMM_DUALS
            return ParsedKey(sid, kind, i, to=_parse_to(tail[3], key_expr))
        if tail == ["group"]:
            return ParsedKey(sid, KIND_GROUP, i)
        if tail == ["telemetry"]:
            return ParsedKey(sid, KIND_TELEMETRY, i)
        if tail == ["cmd_ack"]:
            return ParsedKey(sid, KIND_COMMAND_ACK, i)
    elif rest[:2] == ["gs", "assign"] and len(rest) == 3:
        return ParsedKey(sid, KIND_ASSIGN, _parse_id(rest[2], key_expr))
    elif rest == ["world", "obstacles"]:
        return ParsedKey(sid, KIND_WORLD)
    elif rest == ["gs", "cmd"]:
        return ParsedKey(sid, KIND_COMMAND)
    elif rest[0] == "alive" and len(rest) == 2 and rest[1]:
        agent = int(rest[1]) if rest[1].isdigit() and len(rest[1]) <= 6 else None
        return ParsedKey(sid, KIND_ALIVE, agent, name=rest[1])
    raise DecodeError(f"key {key_expr!r}: not a key of the wire contract", reason="key")


def key_for(swarm_id: str, msg: object, *, between: bool = False) -> str:
    """The key ``msg`` is published on; ``between``: an AgentState between control updates
    (:func:`key_state`)."""
    check_swarm_id(swarm_id)
    if isinstance(msg, AgentState):
        return key_state(swarm_id, msg.sender, between=between)
    if isinstance(msg, (AdmmX, AdmmDuals)):
        make = key_admm_x if isinstance(msg, AdmmX) else key_admm_duals
        key = make(swarm_id, msg.sender, tuple(msg.recipients))
        if len(key) > MAX_KEY_CHARS:
            raise EncodeError(f"key of {len(key)} characters, at most {MAX_KEY_CHARS}: too "
                              "many recipients (fit_recipients)")
        return key
    if isinstance(msg, GroupReport):
        return key_group(swarm_id, msg.sender)
    if isinstance(msg, Telemetry):
        return key_telemetry(swarm_id, msg.sender)
    if isinstance(msg, Assignment):
        return key_assign(swarm_id, msg.receiver)
    if isinstance(msg, WorldMsg):
        return key_world(swarm_id)
    if isinstance(msg, Command):
        return key_command(swarm_id)
    if isinstance(msg, CommandAck):
        return key_command_ack(swarm_id, msg.sender)
    raise TypeError(f"not a wire message: {type(msg).__name__}")


def key_matches_message(parsed: ParsedKey, msg: object) -> bool:
    """True iff the ids in the key agree with the message (sender, receiver, kind)."""
    if KIND_OF_TYPE.get(type(msg)) != parsed.kind:
        return False
    if isinstance(msg, Assignment):
        return msg.receiver == parsed.agent_id
    if isinstance(msg, (WorldMsg, Command)):
        return True
    if isinstance(msg, (AdmmX, AdmmDuals)) and not _addressed_within(parsed.to, msg):
        return False
    return getattr(msg, "sender", None) == parsed.agent_id


def _addressed_within(to: tuple[int, ...], msg: AdmmX | AdmmDuals) -> bool:
    """True iff a key addressing ``to`` may carry ``msg``: its own recipients, or (a sender
    leaving out whom the emulated radio cuts off, see :meth:`SwarmBus._key_of`) some of them,
    or of every vehicle if it names none, or the sender alone when none is left. A key never
    addresses a vehicle that the signed message does not."""
    if to == msg.recipients:
        return True
    if not to:
        return False  # an addressed message on the key of every vehicle
    return not msg.recipients or set(to) <= {*msg.recipients, msg.sender}


def sub_keys(swarm_id: str) -> dict[str, str]:
    """Key expressions to subscribe to, by kind (wildcards over agents; the states of control
    updates and between them; the ``admm`` kinds addressed to any vehicle or to all)."""
    r = key_root(check_swarm_id(swarm_id))
    return {
        KIND_STATE: f"{r}/agent/*/state/**",
        KIND_ADMM_X: f"{r}/agent/*/admm/x/**",
        KIND_ADMM_DUALS: f"{r}/agent/*/admm/duals/**",
        KIND_GROUP: f"{r}/agent/*/group",
        KIND_TELEMETRY: f"{r}/agent/*/telemetry",
        KIND_ASSIGN: f"{r}/gs/assign/*",
        KIND_WORLD: f"{r}/world/obstacles",
        KIND_ALIVE: f"{r}/alive/*",
        KIND_COMMAND: f"{r}/gs/cmd",
        KIND_COMMAND_ACK: f"{r}/agent/*/cmd_ack",
        "all": f"{r}/**",
    }


def vehicle_state_key(swarm_id: str) -> str:
    """What a vehicle subscribes to of the states: those of control updates only.

    The states between updates (10 Hz, for the ground tools) were a third of what each vehicle
    received and decoded per update. A wait for step k takes a state of step k, the link
    emulation positions a step by its first state, and the separation rows use the other
    vehicles' plans (x), so they decided nothing there. Their one use was as the stand-in for a
    peer whose state of the update was lost or blocked (where the vehicle believes that peer
    is: neighbour choice, group view, its reported fitness term); that stand-in is now the
    peer's state of its previous update, 0.2 s old instead of 0.1 s."""
    return f"{key_root(check_swarm_id(swarm_id))}/agent/*/state"


def vehicle_admm_keys(swarm_id: str, i: int) -> tuple[str, ...]:
    """What vehicle ``i`` subscribes to of the ADMM exchange: the x and duals sent to every
    vehicle, and those addressed to it (``$*`` matches within the recipients chunk, so Zenoh
    delivers an addressed message to its recipients only and no other vehicle spends anything
    on it)."""
    r = key_root(check_swarm_id(swarm_id))
    me = f"to/$*_{int(i)}_$*"
    return (f"{r}/agent/*/admm/x", f"{r}/agent/*/admm/x/{me}",
            f"{r}/agent/*/admm/duals", f"{r}/agent/*/admm/duals/{me}")


_LONGEST_SWARM_ID = "s" * 64


def fit_recipients(sender: int, recipients: object) -> tuple[int, ...]:
    """``recipients`` as a message's field: sorted distinct ids without ``sender``, or ``()``
    (every vehicle) when they could make a key longer than ``MAX_KEY_CHARS`` (with the longest
    swarm id)."""
    ids = tuple(sorted({int(r) for r in recipients} - {int(sender)}))  # type: ignore[attr-defined]
    if not ids or len(key_admm_duals(_LONGEST_SWARM_ID, sender, ids)) > MAX_KEY_CHARS:
        return ()
    return ids


# ---------------------------------------------------------------- encoding


def _enc_arr(arr: object, name: str, rows: tuple[int, int] | None) -> list:
    """``[shape, bytes]`` of a finite float64 array: (2,) when rows is None, else (H, 2)."""
    try:
        a = np.asarray(arr, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise EncodeError(f"{name}: not a numeric array") from e
    if rows is None:
        if a.shape != (2,):
            raise EncodeError(f"{name}: shape {a.shape}, expected (2,)")
    elif a.ndim != 2 or a.shape[1] != 2 or not rows[0] <= a.shape[0] <= rows[1]:
        raise EncodeError(
            f"{name}: shape {a.shape}, expected (H, 2) with {rows[0]} <= H <= {rows[1]}"
        )
    # as in _d_arr: a finite sum proves every element finite
    if not math.isfinite(float(np.add.reduce(a, axis=None))) and not np.isfinite(a).all():
        raise EncodeError(f"{name}: contains NaN or infinite values")
    # tobytes is C order whatever the strides; float64 is "<f8" on a little-endian machine
    data = a.tobytes() if _LITTLE_ENDIAN else a.astype("<f8").tobytes()
    return [list(a.shape), data]


def _enc_int(v: object, name: str, lo: int = _INT64[0], hi: int = _INT64[1]) -> int:
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)):
        raise EncodeError(f"{name}: {v!r} is not an integer")
    v = int(v)
    if not lo <= v <= hi:
        raise EncodeError(f"{name}: {v} outside [{lo}, {hi}]")
    return v


def _enc_float(v: object, name: str, finite: bool = True) -> float:
    try:
        f = float(v)  # type: ignore[arg-type]
    except (TypeError, ValueError) as e:
        raise EncodeError(f"{name}: {v!r} is not a number") from e
    if finite and not math.isfinite(f):
        raise EncodeError(f"{name}: {f} is not finite")
    return f


def _enc_str(v: object, name: str) -> str:
    if not isinstance(v, str) or len(v) > MAX_STR:
        raise EncodeError(f"{name}: expected a string of at most {MAX_STR} characters")
    return v


def _enc_ids(v: object, name: str) -> list[int]:
    try:
        ids = [_enc_int(i, name, 0, MAX_AGENTS - 1) for i in v]  # type: ignore[union-attr]
    except TypeError as e:
        raise EncodeError(f"{name}: not a sequence of agent ids") from e
    if len(ids) > MAX_LIST:
        raise EncodeError(f"{name}: {len(ids)} entries, at most {MAX_LIST}")
    return ids


def _enc_recipients(v: object, sender: int) -> list[int]:
    ids = _enc_ids(v, "recipients")
    if not _increasing(ids) or sender in ids:
        raise EncodeError(f"recipients {ids}: expected increasing ids without the sender "
                          f"{sender}")
    return ids


def _enc_obstacle(o: Obstacle) -> list:
    return [
        _enc_int(o.obstacle_id, "obstacle_id"),
        *(float(x) for x in o.center_m),
        *(float(x) for x in o.size_m),
        _enc_float(o.rotation_rad, "rotation_rad"),
        *(float(x) for x in o.velocity_mps),
        bool(o.blocks_radio),
        _enc_str(o.name, "obstacle name"),
        _enc_float(o.t_ref_s, "t_ref_s"),
    ]


def _enc_carried(state: AgentState, inner: object, cls: type, name: str) -> list | None:
    """``[t_s, body]`` of a message an AgentState carries (its sender's, of an earlier step)."""
    if inner is None:
        return None
    if not isinstance(inner, cls):
        raise EncodeError(f"{name}: {type(inner).__name__}, expected {cls.__name__} or None")
    if inner.sender != state.sender or not inner.step < state.step:  # type: ignore[attr-defined]
        raise EncodeError(f"{name}: of sender {inner.sender} step {inner.step}, expected the "  # type: ignore[attr-defined]
                          f"state's sender {state.sender} and a step before {state.step}")
    return [_enc_float(inner.t_s, f"{name} t_s"), _body(inner)]  # type: ignore[attr-defined]


def _body(msg: object) -> list:
    H = (1, MAX_HORIZON)
    H0 = (0, MAX_HORIZON)
    if isinstance(msg, AgentState):
        body = [
            _enc_arr(msg.pos_m, "pos_m", None),
            _enc_arr(msg.vel_mps, "vel_mps", None),
            _enc_str(msg.mode, "mode"),
            _enc_int(msg.health, "health", 0, 2**32 - 1),
            _enc_int(msg.step, "step", -1),
        ]
        carried = [_enc_carried(msg, msg.report, GroupReport, "report"),
                   _enc_carried(msg, msg.duals, AdmmDuals, "duals")]
        while carried and carried[-1] is None:  # the shorter body of an older sender
            carried.pop()
        return body + carried
    if isinstance(msg, AdmmX):
        return [
            _enc_int(msg.step, "step", 0),
            _enc_int(msg.iteration, "iteration", 0, 2**31 - 1),
            _enc_arr(msg.positions_m, "positions_m", H),
            _enc_ids(msg.proposed_neighbours, "proposed_neighbours"),
            _enc_int(msg.group_id, "group_id"),
            _enc_recipients(msg.recipients, msg.sender),
        ]
    if isinstance(msg, AdmmDuals):
        if len(msg.duals) > MAX_LIST:
            raise EncodeError(f"duals: {len(msg.duals)} entries, at most {MAX_LIST}")
        entries = []
        for d in msg.duals:
            if (d.sender, d.t_s, d.step, d.iteration) != (msg.sender, msg.t_s, msg.step,
                                                          msg.iteration):
                raise EncodeError(f"duals: the entry for {d.receiver} is of sender {d.sender} "
                                  f"t_s {d.t_s} step {d.step} iteration {d.iteration}, not the "
                                  "bundle's")
            z = _enc_arr(d.z_m, "z_m", H)
            lam = _enc_arr(d.lam, "lam", H)
            if z[0] != lam[0]:
                raise EncodeError(f"z_m shape {z[0]} and lam shape {lam[0]} differ")
            entries.append([_enc_int(d.receiver, "receiver", 0, MAX_AGENTS - 1), z, lam])
        if len({e[0] for e in entries}) != len(entries):
            raise EncodeError("duals: two entries for one receiver")
        recipients = _enc_recipients(msg.recipients, msg.sender)
        if recipients and not {e[0] for e in entries} <= set(recipients):
            raise EncodeError(f"duals: entries for {sorted(e[0] for e in entries)}, not all "
                              f"among the recipients {recipients}")
        return [
            _enc_int(msg.step, "step", 0),
            _enc_int(msg.iteration, "iteration", 0, 2**31 - 1),
            entries,
            recipients,
        ]
    if isinstance(msg, GroupReport):
        hclass = [
            [_enc_int(o, "hclass obstacle"), _enc_int(w, "hclass winding")] for o, w in msg.hclass
        ]
        if len(hclass) > MAX_LIST:
            raise EncodeError(f"hclass: {len(hclass)} entries, at most {MAX_LIST}")
        return [
            _enc_int(msg.step, "step", -1),
            hclass,
            _enc_ids(msg.visible, "visible"),
            _enc_ids(msg.members, "members"),
            _enc_int(msg.group_id, "group_id"),
            _enc_int(msg.epoch, "epoch"),
            [_enc_float(x, "h_scalar", finite=False) for x in msg.h_scalar][:2],
        ]
    if isinstance(msg, Telemetry):
        counters = {
            _enc_str(k, "counter name"): _enc_int(v, f"counter {k}")
            for k, v in msg.counters.items()
        }
        if len(counters) > MAX_COUNTERS:
            raise EncodeError(f"counters: {len(counters)} entries, at most {MAX_COUNTERS}")
        return [
            _enc_int(msg.step, "step", -1),
            _enc_str(msg.mode, "mode"),
            _enc_arr(msg.pos_m, "pos_m", None),
            _enc_arr(msg.vel_mps, "vel_mps", None),
            _enc_arr(msg.plan_m, "plan_m", H0),
            _enc_ids(msg.neighbours, "neighbours"),
            _enc_int(msg.group_id, "group_id"),
            _enc_int(msg.epoch, "epoch"),
            [_enc_float(getattr(msg, f), f, finite=False) for f in _TELEMETRY_FLOATS],
            _enc_str(msg.solver_status, "solver_status"),
            bool(msg.arrived),
            counters,
            _enc_ids(msg.members, "members"),
            None if msg.inputs is None else _enc_inputs(msg.inputs),
            _enc_ids(msg.mission_members, "mission_members"),
        ]
    if isinstance(msg, Assignment):
        ids = _enc_ids(list(msg.offsets_m.keys()), "offsets_m keys")
        offs = np.array([np.asarray(msg.offsets_m[j], dtype=np.float64) for j in msg.offsets_m])
        offs = offs.reshape(len(ids), 2) if len(ids) else np.zeros((0, 2))
        return [
            _enc_int(msg.receiver, "receiver", 0, MAX_AGENTS - 1),
            _enc_int(msg.epoch, "epoch", 0),
            _enc_int(msg.group_id, "group_id"),
            _enc_ids(msg.members, "members"),
            _enc_arr(msg.destination_m, "destination_m", None),
            _enc_arr(msg.group_center_m, "group_center_m", None),
            ids,
            _enc_arr(offs, "offsets_m", (0, MAX_LIST)),
            _enc_int(msg.apply_step, "apply_step", -1),
        ]
    if isinstance(msg, WorldMsg):
        if len(msg.obstacles) > MAX_OBSTACLES:
            raise EncodeError(f"obstacles: {len(msg.obstacles)}, at most {MAX_OBSTACLES}")
        return [
            _enc_arr(msg.bottom_left_m, "bottom_left_m", None),
            _enc_arr(msg.top_right_m, "top_right_m", None),
            [_enc_obstacle(o) for o in msg.obstacles],
        ]
    if isinstance(msg, Command):
        if msg.kind not in COMMAND_KINDS:
            raise EncodeError(f"kind: {msg.kind!r}, expected one of {', '.join(COMMAND_KINDS)}")
        return [
            _enc_int(msg.cmd_seq, "cmd_seq", 1, MAX_COMMAND_SEQ),
            msg.kind,
            _enc_ids(msg.targets, "targets"),
            _enc_arr(msg.goal_m, "goal_m", None),
            _enc_str(msg.formation, "formation"),
            _enc_int(msg.apply_step, "apply_step", -1),
        ]
    if isinstance(msg, CommandAck):
        return [
            _enc_int(msg.cmd_seq, "cmd_seq", 1, MAX_COMMAND_SEQ),
            bool(msg.accepted),
            _enc_str(msg.reason, "reason"),
            _enc_int(msg.step, "step", -1),
        ]
    raise EncodeError(f"not a wire message: {type(msg).__name__}")


def _enc_refs(refs: object, name: str, width: int) -> list:
    """Message references (tuples of ``width`` ints) as one flat list of ints."""
    if not isinstance(refs, tuple) or len(refs) > MAX_LIST:
        raise EncodeError(f"{name}: expected a tuple of at most {MAX_LIST} references")
    out: list[int] = []
    for r in refs:
        if not isinstance(r, tuple) or len(r) != width:
            raise EncodeError(f"{name}: {r!r} is not a tuple of {width} integers")
        out += [_enc_int(r[0], f"{name} sender", 0, MAX_AGENTS - 1),
                *(_enc_int(v, name, -1) for v in r[1:])]
    return out


def _enc_inputs(u: UpdateInputs) -> list:
    rounds = []
    for name, per_it in (("xs", u.xs), ("duals", u.duals)):
        if len(per_it) > MAX_LIST:
            raise EncodeError(f"inputs.{name}: {len(per_it)} iterations, at most {MAX_LIST}")
        rounds.append([_enc_refs(refs, f"inputs.{name}", 3) for refs in per_it])
    if not isinstance(u.states, tuple) or len(u.states) > MAX_LIST:
        raise EncodeError(f"inputs.states: expected a tuple of at most {MAX_LIST} references")
    states = []
    for r in u.states:
        if not isinstance(r, tuple) or len(r) != 2:
            raise EncodeError(f"inputs.states: {r!r} is not a (sender, t_s) pair")
        states.append([_enc_int(r[0], "inputs.states sender", 0, MAX_AGENTS - 1),
                       _enc_float(r[1], "inputs.states t_s")])
    return [
        _enc_ids(u.alive, "inputs.alive"),
        states,
        *rounds,
        _enc_refs(u.reports, "inputs.reports", 2),
        None if u.world_t_s is None else _enc_float(u.world_t_s, "inputs.world_t_s"),
        _enc_int(u.epoch, "inputs.epoch", 0),
        _enc_int(u.command_seq, "inputs.command_seq", 0, MAX_COMMAND_SEQ),
    ]


_TELEMETRY_FLOATS = (
    "prediction_ms",
    "coordination_ms",
    "waiting_ms",
    "update_ms",
    "primal_residual",
    "dual_residual",
    "fitness_deg",
    "slack",
)


def encode(msg: object, *, seq: int, key: SwarmKey | None = None) -> bytes:
    """Encode ``msg`` with sender sequence number ``seq``; sign it when ``key`` is given.

    Raises :class:`EncodeError` (a ValueError) for a message that would not pass ``decode``:
    nothing non-finite or mis-shaped is ever sent.
    """
    code = TYPE_CODES.get(type(msg))
    if code is None:
        raise EncodeError(f"not a wire message: {type(msg).__name__}")
    sender = _enc_int(msg.sender, "sender", 0, 65535)  # type: ignore[attr-defined]
    _check_sender_kind(type(msg), sender, EncodeError)
    header = [
        SCHEMA_VERSION,
        code,
        sender,
        _enc_int(seq, "seq", 0, MAX_SEQ),
        _enc_float(msg.t_s, "t_s"),  # type: ignore[attr-defined]
        _body(msg),
    ]
    out = seal(msgpack.packb(header, use_bin_type=True), key)
    if len(out) > MAX_PAYLOAD_BYTES:
        raise EncodeError(f"{type(msg).__name__}: {len(out)} bytes, at most {MAX_PAYLOAD_BYTES}")
    return out


def checksum(signed: bytes) -> bytes:
    """The keyless tag of an unsigned payload: BLAKE2b (8-byte digest) of its signed bytes."""
    return hashlib.blake2b(signed, digest_size=CHECKSUM_BYTES, person=_CHECKSUM_PERSON).digest()


def seal(signed: bytes, key: SwarmKey | None = None) -> bytes:
    """The payload ``[signed, tag]`` of the message bytes ``signed``: tagged with the HMAC under
    ``key``, or with the :func:`checksum` without one."""
    tag = key.sign(signed) if key is not None else checksum(signed)
    return msgpack.packb([signed, tag], use_bin_type=True)


def _check_sender_kind(cls: type, sender: int, err: type[Exception]) -> None:
    if cls in (Assignment, Command):
        ok = sender == GROUND_ID
    elif cls is WorldMsg:
        ok = sender in SERVICE_IDS
    else:
        ok = 0 <= sender < MAX_AGENTS
    if not ok:
        if err is DecodeError:
            raise DecodeError(f"{cls.__name__}: sender {sender} not allowed", reason="sender")
        raise err(f"{cls.__name__}: sender {sender} not allowed for this message type")


# ---------------------------------------------------------------- decoding


@dataclass(frozen=True)
class Decoded:
    """A validated inbound message and its envelope."""

    msg: object
    seq: int
    sender: int
    t_s: float
    authenticated: bool


def _bad(msg: str, reason: str = "schema") -> DecodeError:
    return DecodeError(msg, reason=reason)


def _d_list(v: object, name: str, n: int | None = None, max_len: int = MAX_LIST) -> list:
    if not isinstance(v, list):
        raise _bad(f"{name}: expected a list")
    if n is not None and len(v) != n:
        raise _bad(f"{name}: {len(v)} fields, expected {n}")
    if len(v) > max_len:
        raise _bad(f"{name}: {len(v)} entries, at most {max_len}", "size")
    return v


def _d_int(v: object, name: str, lo: int = _INT64[0], hi: int = _INT64[1]) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise _bad(f"{name}: expected an integer")
    if not lo <= v <= hi:
        raise _bad(f"{name}: {v} outside [{lo}, {hi}]", "range")
    return v


def _d_float(v: object, name: str, finite: bool = True) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise _bad(f"{name}: expected a number")
    f = float(v)
    if finite and not math.isfinite(f):
        raise _bad(f"{name}: not finite", "nonfinite")
    return f


def _d_str(v: object, name: str) -> str:
    if not isinstance(v, str):
        raise _bad(f"{name}: expected a string")
    if len(v) > MAX_STR:
        raise _bad(f"{name}: longer than {MAX_STR}", "size")
    return v


def _d_bool(v: object, name: str) -> bool:
    if not isinstance(v, bool):
        raise _bad(f"{name}: expected true or false")
    return v


def _d_ids(v: object, name: str) -> tuple[int, ...]:
    ids = _d_list(v, name)
    # the common case in one pass of C loops: plain ints (no bools) within the id range
    if all(type(i) is int for i in ids) and (not ids or (min(ids) >= 0 and max(ids) < MAX_AGENTS)):
        return tuple(ids)
    return tuple(_d_int(i, name, 0, MAX_AGENTS - 1) for i in ids)  # names what is wrong


def _d_recipients(v: object, sender: int) -> tuple[int, ...]:
    ids = _d_ids(v, "recipients")
    if not _increasing(ids) or sender in ids:
        raise _bad(f"recipients {list(ids)}: expected increasing ids without the sender", "schema")
    return ids


def _arr_parts(v: object, name: str, rows: tuple[int, int] | None) -> tuple[tuple, bytes]:
    """(shape, bytes) of a ``[shape, bytes]`` array, checked for shape and size: (2,) when
    ``rows`` is None, else (H, 2) with H in ``rows``."""
    shape_l, data = _d_list(v, name, 2)
    shape = _d_list(shape_l, f"{name} shape", max_len=2)
    if rows is None:
        if len(shape) != 1 or shape[0] != 2:
            raise _bad(f"{name}: shape {shape}, expected [2]", "shape")
    elif (
        len(shape) != 2
        or shape[1] != 2
        or isinstance(shape[0], bool)
        or not isinstance(shape[0], int)
        or not rows[0] <= shape[0] <= rows[1]
    ):
        raise _bad(
            f"{name}: shape {shape}, expected [H, 2] with {rows[0]} <= H <= {rows[1]}", "shape"
        )
    count = 2 if rows is None else shape[0] * 2
    if not isinstance(data, bytes) or len(data) != 8 * count:
        raise _bad(f"{name}: expected {8 * count} bytes of float64", "shape")
    return tuple(shape), data


def _d_arr(v: object, name: str, rows: tuple[int, int] | None) -> np.ndarray:
    """A read-only float64 array from ``[shape, bytes]``; checked before any allocation."""
    shape, data = _arr_parts(v, name, rows)
    if rows is None:  # a 2-vector: checked on its two floats, cheaper than a numpy reduction
        x, y = _VEC2.unpack(data)
        if not (math.isfinite(x) and math.isfinite(y)):
            raise _bad(f"{name}: contains NaN or infinite values", "nonfinite")
    # a read-only view of the payload's bytes (no copy on a little-endian machine)
    a = np.frombuffer(data, dtype="<f8")
    if not _LITTLE_ENDIAN:
        a = a.astype(np.float64)
    if rows is not None:
        a = a.reshape(shape)
        # a finite sum proves every element finite (NaN and inf propagate); only a sum that is
        # not finite (a bad element, or finite ones overflowing) needs the element-wise look
        if not math.isfinite(float(np.add.reduce(a, axis=None))) and not np.isfinite(a).all():
            raise _bad(f"{name}: contains NaN or infinite values", "nonfinite")
    a.setflags(write=False)
    return a


def _d_obstacle(v: object, t_name: str) -> Obstacle:
    f = _d_list(v, t_name, 11)
    try:
        return Obstacle(
            obstacle_id=_d_int(f[0], "obstacle_id"),
            center_m=np.array([_d_float(f[1], "center"), _d_float(f[2], "center")]),
            size_m=np.array([_d_float(f[3], "size"), _d_float(f[4], "size")]),
            rotation_rad=_d_float(f[5], "rotation_rad"),
            velocity_mps=np.array([_d_float(f[6], "velocity"), _d_float(f[7], "velocity")]),
            blocks_radio=_d_bool(f[8], "blocks_radio"),
            name=_d_str(f[9], "obstacle name"),
            t_ref_s=_d_float(f[10], "t_ref_s"),
        )
    except DecodeError:
        raise
    except ValueError as e:
        raise _bad(f"{t_name}: {e}", "range") from e


def _d_refs(v: object, name: str, width: int) -> tuple[tuple[int, ...], ...]:
    flat = _d_list(v, name, max_len=MAX_LIST * width)
    if len(flat) % width:
        raise _bad(f"{name}: {len(flat)} integers, not references of {width}", "schema")
    vals = [_d_int(x, f"{name} sender", 0, MAX_AGENTS - 1) if k % width == 0
            else _d_int(x, name, -1) for k, x in enumerate(flat)]
    return tuple(tuple(vals[k:k + width]) for k in range(0, len(vals), width))


def _old_inputs(v: object) -> bool:
    """True for the inputs of the first wire version (senders only, no message references):
    such telemetry decodes with ``inputs=None``, as from a sender that reports none."""
    return isinstance(v, list) and len(v) == 7 and isinstance(v[1], list) and any(
        isinstance(e, int) and not isinstance(e, bool) for e in v[1])


def _d_inputs(v: object) -> UpdateInputs:
    if isinstance(v, list) and len(v) == 7:
        v = [*v, 0]  # before the operator command it flew
    b = _d_list(v, "inputs", 8)
    xs, duals = (
        tuple(_d_refs(refs, f"inputs.{name}", 3) for refs in _d_list(b[k], f"inputs.{name}"))
        for k, name in ((2, "xs"), (3, "duals"))
    )
    states = tuple(
        (_d_int(p[0], "inputs.states sender", 0, MAX_AGENTS - 1),
         _d_float(p[1], "inputs.states t_s"))
        for p in (_d_list(e, "inputs.states entry", 2) for e in _d_list(b[1], "inputs.states")))
    return UpdateInputs(
        alive=_d_ids(b[0], "inputs.alive"),
        states=states,
        xs=xs,
        duals=duals,
        reports=_d_refs(b[4], "inputs.reports", 2),  # type: ignore[arg-type]
        world_t_s=None if b[5] is None else _d_float(b[5], "inputs.world_t_s"),
        epoch=_d_int(b[6], "inputs.epoch", 0),
        command_seq=_d_int(b[7], "inputs.command_seq", 0, MAX_COMMAND_SEQ),
    )


def _d_carried(v: object, cls: type, name: str, sender: int, step: int,
               receiver: int | None = None) -> object:
    """The message an AgentState of ``step`` carries (``[t_s, body]`` or nil), of an earlier
    step; the twin of :func:`_enc_carried`."""
    if v is None:
        return None
    f = _d_list(v, name, 2)
    inner = _decode_body(cls, sender, _d_float(f[0], f"{name} t_s"), f[1], receiver)
    if not inner.step < step:  # type: ignore[attr-defined]
        raise _bad(f"{name} of step {inner.step}, not before the state's step {step}")  # type: ignore[attr-defined]
    return inner


def _decode_body(cls: type, sender: int, t_s: float, body: object,
                 receiver: int | None = None) -> object:
    H = (1, MAX_HORIZON)
    H0 = (0, MAX_HORIZON)
    name = cls.__name__
    if cls is AgentState:
        if isinstance(body, list) and len(body) in (5, 6):
            body = [*body, *[None] * (7 - len(body))]  # without a group report, or duals
        b = _d_list(body, name, 7)
        step = _d_int(b[4], "step", -1)
        report = _d_carried(b[5], GroupReport, "report", sender, step)
        duals = _d_carried(b[6], AdmmDuals, "duals", sender, step, receiver)
        return AgentState(
            sender=sender,
            t_s=t_s,
            pos_m=_d_arr(b[0], "pos_m", None),
            vel_mps=_d_arr(b[1], "vel_mps", None),
            mode=_d_str(b[2], "mode"),
            health=_d_int(b[3], "health", 0, 2**32 - 1),
            step=step,
            report=report,
            duals=duals,
        )
    if cls is AdmmX:
        if isinstance(body, list) and len(body) == 3:
            body = [*body, [], -1]  # without the optional neighbour proposal and group
        if isinstance(body, list) and len(body) == 5:
            body = [*body, []]  # without the recipients: to every vehicle
        b = _d_list(body, name, 6)
        return AdmmX(
            sender=sender,
            t_s=t_s,
            step=_d_int(b[0], "step", 0),
            iteration=_d_int(b[1], "iteration", 0, 2**31 - 1),
            positions_m=_d_arr(b[2], "positions_m", H),
            proposed_neighbours=_d_ids(b[3], "proposed_neighbours"),
            group_id=_d_int(b[4], "group_id"),
            recipients=_d_recipients(b[5], sender),
        )
    if cls is AdmmDuals:
        if isinstance(body, list) and len(body) == 3:
            body = [*body, []]  # without the recipients: to every vehicle
        b = _d_list(body, name, 4)
        step = _d_int(b[0], "step", 0)
        iteration = _d_int(b[1], "iteration", 0, 2**31 - 1)
        recipients = _d_recipients(b[3], sender)
        duals = []
        receivers = set()
        for e in _d_list(b[2], "duals"):
            f = _d_list(e, "duals entry", 3)
            r = _d_int(f[0], "receiver", 0, MAX_AGENTS - 1)
            if r in receivers:
                raise _bad("duals: two entries for one receiver", "schema")
            if recipients and r not in recipients:
                raise _bad(f"duals: an entry for {r}, not among the recipients", "schema")
            receivers.add(r)
            if receiver is not None and r != receiver:  # another vehicle's: shapes only
                z_shape, lam_shape = _arr_parts(f[1], "z_m", H)[0], _arr_parts(f[2], "lam", H)[0]
                if z_shape != lam_shape:
                    raise _bad(f"z_m shape {z_shape} and lam shape {lam_shape} differ", "shape")
                continue
            z = _d_arr(f[1], "z_m", H)
            lam = _d_arr(f[2], "lam", H)
            if z.shape != lam.shape:
                raise _bad(f"z_m shape {z.shape} and lam shape {lam.shape} differ", "shape")
            duals.append(AdmmDual(sender=sender, receiver=r, t_s=t_s, step=step,
                                  iteration=iteration, z_m=z, lam=lam))
        return AdmmDuals(sender=sender, t_s=t_s, step=step, iteration=iteration,
                         duals=tuple(duals), recipients=recipients)
    if cls is GroupReport:
        b = _d_list(body, name, 7)
        hclass = tuple(
            (_d_int(p[0], "hclass obstacle"), _d_int(p[1], "hclass winding"))
            for p in (_d_list(e, "hclass entry", 2) for e in _d_list(b[1], "hclass"))
        )
        hs = _d_list(b[6], "h_scalar", 2)
        return GroupReport(
            sender=sender,
            t_s=t_s,
            step=_d_int(b[0], "step", -1),
            hclass=hclass,
            visible=_d_ids(b[2], "visible"),
            members=_d_ids(b[3], "members"),
            group_id=_d_int(b[4], "group_id"),
            epoch=_d_int(b[5], "epoch"),
            h_scalar=(_d_float(hs[0], "h_scalar", False), _d_float(hs[1], "h_scalar", False)),
        )
    if cls is Telemetry:
        if isinstance(body, list) and len(body) == 12:
            body = [*body, []]  # without the optional members view
        if isinstance(body, list) and len(body) == 13:
            body = [*body, None]  # without the optional inputs of the update
        if isinstance(body, list) and len(body) == 14:
            body = [*body, []]  # without the optional members of its assignment
        b = _d_list(body, name, 15)
        fl = _d_list(b[8], "telemetry floats", len(_TELEMETRY_FLOATS))
        counters_raw = b[11]
        if not isinstance(counters_raw, dict):
            raise _bad("counters: expected a map")
        if len(counters_raw) > MAX_COUNTERS:
            raise _bad(f"counters: more than {MAX_COUNTERS}", "size")
        counters = {
            _d_str(k, "counter name"): _d_int(v, "counter") for k, v in counters_raw.items()
        }
        return Telemetry(
            sender=sender,
            t_s=t_s,
            step=_d_int(b[0], "step", -1),
            mode=_d_str(b[1], "mode"),
            pos_m=_d_arr(b[2], "pos_m", None),
            vel_mps=_d_arr(b[3], "vel_mps", None),
            plan_m=_d_arr(b[4], "plan_m", H0),
            neighbours=_d_ids(b[5], "neighbours"),
            group_id=_d_int(b[6], "group_id"),
            epoch=_d_int(b[7], "epoch"),
            solver_status=_d_str(b[9], "solver_status"),
            arrived=_d_bool(b[10], "arrived"),
            counters=counters,
            members=_d_ids(b[12], "members"),
            inputs=None if b[13] is None or _old_inputs(b[13]) else _d_inputs(b[13]),
            mission_members=_d_ids(b[14], "mission_members"),
            **{f: _d_float(x, f, finite=False) for f, x in zip(_TELEMETRY_FLOATS, fl, strict=True)},
        )
    if cls is Assignment:
        if isinstance(body, list) and len(body) == 8:  # before apply_step
            body = [*body, -1]
        b = _d_list(body, name, 9)
        ids = _d_ids(b[6], "offsets_m keys")
        offs = _d_arr(b[7], "offsets_m", (0, MAX_LIST))
        if offs.shape[0] != len(ids) or len(set(ids)) != len(ids):
            raise _bad("offsets_m: ids and rows differ or ids repeat", "shape")
        offsets = {}
        for j, row in zip(ids, offs, strict=True):
            r = row.copy()
            r.setflags(write=False)
            offsets[j] = r
        return Assignment(
            sender=sender,
            t_s=t_s,
            receiver=_d_int(b[0], "receiver", 0, MAX_AGENTS - 1),
            epoch=_d_int(b[1], "epoch", 0),
            group_id=_d_int(b[2], "group_id"),
            members=_d_ids(b[3], "members"),
            destination_m=_d_arr(b[4], "destination_m", None),
            group_center_m=_d_arr(b[5], "group_center_m", None),
            offsets_m=offsets,
            apply_step=_d_int(b[8], "apply_step", -1),
        )
    if cls is WorldMsg:
        b = _d_list(body, name, 3)
        obs = _d_list(b[2], "obstacles", max_len=MAX_OBSTACLES)
        return WorldMsg(
            sender=sender,
            t_s=t_s,
            bottom_left_m=_d_arr(b[0], "bottom_left_m", None),
            top_right_m=_d_arr(b[1], "top_right_m", None),
            obstacles=tuple(_d_obstacle(o, f"obstacle[{k}]") for k, o in enumerate(obs)),
        )
    if cls is Command:
        b = _d_list(body, name, 6)
        kind = _d_str(b[1], "kind")
        if kind not in COMMAND_KINDS:
            raise _bad(f"kind: {kind!r}, expected one of {', '.join(COMMAND_KINDS)}", "range")
        return Command(
            sender=sender,
            t_s=t_s,
            cmd_seq=_d_int(b[0], "cmd_seq", 1, MAX_COMMAND_SEQ),
            kind=kind,
            targets=_d_ids(b[2], "targets"),
            goal_m=_d_arr(b[3], "goal_m", None),
            formation=_d_str(b[4], "formation"),
            apply_step=_d_int(b[5], "apply_step", -1),
        )
    if cls is CommandAck:
        b = _d_list(body, name, 4)
        return CommandAck(
            sender=sender,
            t_s=t_s,
            cmd_seq=_d_int(b[0], "cmd_seq", 1, MAX_COMMAND_SEQ),
            accepted=_d_bool(b[1], "accepted"),
            reason=_d_str(b[2], "reason"),
            step=_d_int(b[3], "step", -1),
        )
    raise _bad(f"no decoder for {name}")  # pragma: no cover


_UNPACK_LIMITS = {
    "max_bin_len": MAX_PAYLOAD_BYTES,
    "max_str_len": 4 * MAX_STR,
    "max_array_len": MAX_OBSTACLES + 16,
    "max_map_len": MAX_COUNTERS,
    "max_ext_len": 0,
}


def _unpack(data: bytes, what: str) -> object:
    try:
        return msgpack.unpackb(
            data, raw=False, use_list=True, strict_map_key=True, **_UNPACK_LIMITS
        )
    except Exception as e:  # msgpack raises many types (ExtraData, FormatError, ValueError...)
        raise DecodeError(
            f"{what}: not valid msgpack ({type(e).__name__})", reason="msgpack"
        ) from e


def peek_header(payload: bytes) -> tuple[int, int, int, float] | None:
    """(type_code, sender, seq, t_s) of a payload without validating it, or None."""
    try:
        outer = _unpack(payload, "payload")
        inner = _unpack(outer[0], "message")  # type: ignore[index]
        return int(inner[1]), int(inner[2]), int(inner[3]), float(inner[4])  # type: ignore[index]
    except Exception:
        return None


def decode(payload: bytes, *, key: SwarmKey | None = None, receiver: int | None = None
           ) -> Decoded:
    """Validate and decode one payload; raise only DecodeError (see ``reason``).

    With ``key`` the HMAC tag must be present and correct (reasons ``"unsigned"``,
    ``"bad_tag"``); without a key a checksum must match (reason ``"checksum"``), an HMAC tag is
    not checked and ``authenticated`` is False (see the module docstring).

    ``receiver`` (a vehicle's id): an :class:`AdmmDuals` (alone, or carried by an AgentState)
    keeps only the entry addressed to it; the other entries are checked for their receiver,
    shape and size but not decoded (nor checked finite), as a vehicle uses its own entry only
    (a bundle carries two arrays per neighbour of its sender).
    """
    try:
        return _decode(payload, key, receiver)
    except DecodeError:
        raise
    except Exception as e:  # a validation path missed above; still only DecodeError escapes
        raise DecodeError(f"malformed message ({type(e).__name__}: {e})", reason="schema") from e


_TAG_SIZES = (TAG_BYTES, CHECKSUM_BYTES)


def _decode(payload: bytes, key: SwarmKey | None, receiver: int | None = None) -> Decoded:
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise _bad(f"payload is {type(payload).__name__}, expected bytes", "type")
    payload = bytes(payload)
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise _bad(f"payload of {len(payload)} bytes, at most {MAX_PAYLOAD_BYTES}", "size")
    outer = _unpack(payload, "payload")
    if not isinstance(outer, list) or len(outer) != 2 or not isinstance(outer[0], bytes):
        raise _bad("payload: expected [message bytes, tag]", "envelope")
    signed, tag = outer
    if tag is not None and (not isinstance(tag, bytes) or len(tag) not in _TAG_SIZES):
        raise _bad(f"payload: tag is not {TAG_BYTES} or {CHECKSUM_BYTES} bytes", "envelope")
    authenticated = False
    if key is not None:
        if tag is None or len(tag) != TAG_BYTES:
            raise _bad("message is not signed", "unsigned")
        if not key.verify(signed, tag):
            raise _bad("message tag does not verify under the swarm key", "bad_tag")
        authenticated = True
    elif tag is not None and len(tag) == CHECKSUM_BYTES and tag != checksum(signed):
        raise _bad("message checksum does not match: corrupted in transit", "checksum")
    header = _unpack(signed, "message")
    if not isinstance(header, list) or len(header) != 6:
        raise _bad("message: expected [version, type, sender, seq, t_s, body]", "envelope")
    version, code, sender, seq, t_s, body = header
    if version != SCHEMA_VERSION:
        raise _bad(f"schema version {version!r}, expected {SCHEMA_VERSION}", "version")
    if isinstance(code, bool) or not isinstance(code, int) or code not in TYPES_BY_CODE:
        raise _bad(f"unknown message type {code!r}", "type")
    cls = TYPES_BY_CODE[code]
    sender = _d_int(sender, "sender", 0, 65535)
    _check_sender_kind(cls, sender, DecodeError)
    seq = _d_int(seq, "seq", 0, MAX_SEQ)
    t_s = _d_float(t_s, "t_s")
    msg = _decode_body(cls, sender, t_s, body, receiver)
    return Decoded(msg=msg, seq=seq, sender=sender, t_s=t_s, authenticated=authenticated)
