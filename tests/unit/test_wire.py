"""Wire contract: round trip of every message, key builders/parsers, validation and limits."""

from __future__ import annotations

import dataclasses
from dataclasses import replace

import msgpack
import numpy as np
import pytest
import zenoh

from onboard import wire
from onboard.auth import SwarmKey
from onboard.errors import DecodeError
from onboard.wire import EncodeError
from onboard.world import Obstacle

pytestmark = pytest.mark.unit

KEY = SwarmKey(b"unit-test-swarm-key-0123456789")


# messages named by reference; vehicle 3's x and duals of iteration 0 and its group report
# are older ones standing in for late or lost ones
INPUTS = wire.UpdateInputs(
    alive=(1, 2, 3, 5),
    states=((1, 1.4), (2, 1.4), (3, 1.2)),
    xs=(((1, 7, 0), (2, 7, 0), (3, 6, 1)), ((1, 7, 1), (3, 7, 1)), ()),
    duals=(((1, 7, 0), (3, 6, 1)), ((1, 7, 1),), ()),
    reports=((2, 7), (3, 6)),
    world_t_s=2.5,
    epoch=4,
    command_seq=17,
)


def _rng() -> np.random.Generator:
    return np.random.default_rng(1234)


def sample_messages() -> list[object]:
    rng = _rng()
    h = 20
    return [
        wire.AgentState(
            3, 1.25, rng.normal(size=2), rng.normal(size=2), "flying", health=5, step=7
        ),
        wire.AgentState(  # with its group report of the update before
            3, 1.45, rng.normal(size=2), rng.normal(size=2), "flying", step=8,
            report=wire.GroupReport(3, 1.25, 7, ((2, -1),), (0, 4), (3, 4), 3, 1,
                                    h_scalar=(0.5, 2.0)),
        ),
        wire.AgentState(  # with the last duals of the update before, without a report
            3, 1.45, rng.normal(size=2), rng.normal(size=2), "flying", step=8,
            duals=wire.AdmmDuals(3, 1.25, 7, 1, tuple(
                wire.AdmmDual(3, j, 1.25, 7, 1, z_m=rng.normal(size=(h, 2)),
                              lam=rng.normal(size=(h, 2))) for j in (0, 4)),
                recipients=(0, 4, 5)),
        ),
        wire.AgentState(  # with both
            3, 1.45, rng.normal(size=2), rng.normal(size=2), "flying", step=8,
            report=wire.GroupReport(3, 1.25, 7, (), (4,), (3, 4), 3, 1),
            duals=wire.AdmmDuals(3, 1.25, 7, 1),  # it had no neighbour
        ),
        wire.AdmmX(
            2,
            0.4,
            step=2,
            iteration=1,
            positions_m=rng.normal(size=(h, 2)),
            proposed_neighbours=(0, 3),
            group_id=4,
            recipients=(0, 3, 7),
        ),
        wire.AdmmDuals(
            1,
            0.4,
            step=2,
            iteration=1,
            duals=tuple(
                wire.AdmmDual(
                    1, j, 0.4, 2, 1, z_m=rng.normal(size=(h, 2)), lam=rng.normal(size=(h, 2))
                )
                for j in (4, 0)  # in the sender's order, not sorted
            ),
            recipients=(0, 4, 6),  # 6 may count 1 as its neighbour: it learns there is none
        ),
        wire.AdmmDuals(5, 0.6, step=3, iteration=0),  # no neighbour: an empty bundle
        wire.GroupReport(
            0,
            2.0,
            step=10,
            hclass=((0, 1), (3, -2)),
            visible=(1, 2),
            members=(0, 1, 2),
            group_id=0,
            epoch=2,
            h_scalar=(1.5, -0.25),
        ),
        wire.GroupReport(5, 2.0, 10, (), (), (5,), 5, 0),  # default h_scalar is NaN: allowed
        wire.Telemetry(
            sender=6,
            t_s=3.0,
            step=15,
            mode="flying",
            pos_m=rng.normal(size=2),
            vel_mps=rng.normal(size=2),
            plan_m=rng.normal(size=(h, 2)),
            neighbours=(1, 2, 3),
            group_id=1,
            epoch=1,
            prediction_ms=12.5,
            coordination_ms=0.3,
            waiting_ms=4.0,
            update_ms=20.0,
            primal_residual=0.01,
            dual_residual=float("nan"),
            fitness_deg=3.5,
            solver_status="solved",
            slack=0.0,
            arrived=False,
            counters={"dropped_link.range": 3, "malformed.msgpack": 1},
            members=(1, 2, 6),
            inputs=INPUTS,
            mission_members=(2, 6),
        ),
        wire.Assignment(
            sender=wire.GROUND_ID,
            t_s=4.0,
            receiver=2,
            epoch=3,
            group_id=1,
            members=(1, 2, 3),
            destination_m=np.array([10.0, -2.0]),
            group_center_m=np.array([10.0, 0.0]),
            offsets_m={1: np.array([0.5, 1.0]), 3: np.array([-1.0, 0.0])},
            apply_step=41,
        ),
        wire.Command(sender=wire.GROUND_ID, t_s=8.0, cmd_seq=17, kind="goto", targets=(1, 4),
                     goal_m=np.array([40.0, 10.0]), formation="line", apply_step=40),
        wire.Command(wire.GROUND_ID, 0.0, 18, "hold"),
        wire.CommandAck(sender=4, t_s=7.6, cmd_seq=17, accepted=False, reason="stale", step=38),
        wire.WorldMsg(
            sender=wire.SIM_ID,
            t_s=0.5,
            bottom_left_m=np.array([-10.0, -10.0]),
            top_right_m=np.array([30.0, 10.0]),
            obstacles=(
                Obstacle(
                    0,
                    np.array([5.0, 0.0]),
                    np.array([2.0, 3.0]),
                    0.3,
                    name="tower",
                    blocks_radio=True,
                ),
                Obstacle(
                    1,
                    np.array([8.0, 2.0]),
                    np.array([1.0, 1.0]),
                    velocity_mps=np.array([0.0, -0.5]),
                    t_ref_s=0.5,
                ),
            ),
        ),
    ]


def assert_same(a: object, b: object) -> None:
    assert type(a) is type(b)
    for f in dataclasses.fields(a):
        va, vb = getattr(a, f.name), getattr(b, f.name)
        if isinstance(va, np.ndarray):
            assert va.shape == vb.shape and np.array_equal(va, vb), f.name
        elif isinstance(va, dict) and va and isinstance(next(iter(va.values())), np.ndarray):
            assert va.keys() == vb.keys()
            for k in va:
                assert np.array_equal(va[k], vb[k]), f"{f.name}[{k}]"
        elif isinstance(va, tuple) and va and dataclasses.is_dataclass(va[0]):
            assert len(va) == len(vb), f.name  # obstacles, the entries of AdmmDuals
            for oa, ob in zip(va, vb, strict=True):
                assert_same(oa, ob)
        elif dataclasses.is_dataclass(va):  # a state's report and duals
            assert_same(va, vb)
        elif isinstance(va, float) and np.isnan(va):
            assert np.isnan(vb), f.name
        elif isinstance(va, tuple) and va and isinstance(va[0], float):
            np.testing.assert_array_equal(np.array(va), np.array(vb))
        else:
            assert va == vb, f.name


def test_samples_exercise_every_field() -> None:
    """A field added to a message must reach the codec: the samples give every field with a
    default a non-default value somewhere, so a field the codec forgets fails the round trip."""
    samples = sample_messages()
    for cls in wire.MESSAGE_TYPES:
        mine = [m for m in samples if type(m) is cls]
        assert mine, f"no sample of {cls.__name__}"
        for f in dataclasses.fields(cls):
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                continue
            default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
            assert any(repr(getattr(m, f.name)) != repr(default) for m in mine), (
                f"{cls.__name__}.{f.name}: give it a non-default value in sample_messages()"
            )


def test_messages_of_an_older_peer_without_optional_fields_decode() -> None:
    x = next(m for m in sample_messages() if isinstance(m, wire.AdmmX))

    def old_x(h: list) -> None:
        del h[5][3:]

    dec = wire.decode(_repack(wire.encode(x, seq=1), old_x))
    assert dec.msg.proposed_neighbours == () and dec.msg.group_id == -1
    assert dec.msg.recipients == ()


def test_x_and_duals_of_a_sender_before_addressing_decode_as_sent_to_every_vehicle() -> None:
    for cls, n in ((wire.AdmmX, 5), (wire.AdmmDuals, 3)):
        msg = next(m for m in sample_messages() if isinstance(m, cls) and m.recipients)

        def older(h: list, n: int = n) -> None:
            del h[5][n:]

        dec = wire.decode(_repack(wire.encode(msg, seq=1), older))
        assert dec.msg.recipients == ()
        assert wire.key_for("s", dec.msg) == wire.key_for("s", replace(msg, recipients=()))


def test_addressed_keys_round_trip_and_match_only_their_message() -> None:
    x = next(m for m in sample_messages() if isinstance(m, wire.AdmmX) and m.recipients)
    d = next(m for m in sample_messages() if isinstance(m, wire.AdmmDuals) and m.recipients)
    assert wire.key_for("s", x) == "swarm/s/agent/2/admm/x/to/_0_3_7_"
    assert wire.key_for("s", d) == "swarm/s/agent/1/admm/duals/to/_0_4_6_"
    for msg in (x, d):
        parsed = wire.parse_key(wire.key_for("s", msg))
        assert parsed.agent_id == msg.sender and parsed.to == msg.recipients
        assert wire.key_matches_message(parsed, msg)
        # the same message under its broadcast key, or a list naming another vehicle: not its
        # key
        assert not wire.key_matches_message(wire.parse_key(wire.key_for("s", replace(
            msg, recipients=()))), msg)
        other = max(msg.recipients) + 1
        assert not wire.key_matches_message(wire.parse_key(wire.key_for("s", replace(
            msg, recipients=(*msg.recipients[:-1], other)))), msg)
        # some of its recipients (those the emulated radio does not cut off), or its sender
        # alone when none is left: its key
        for fewer in (msg.recipients[:-1], (msg.sender,)):
            assert wire.key_matches_message(wire.parse_key(wire.key_for("s", replace(
                msg, recipients=fewer))), msg)
        # a message to every vehicle may be addressed to any of them
        to_all = replace(msg, recipients=())
        assert wire.key_matches_message(wire.parse_key(wire.key_for("s", msg)), to_all)


@pytest.mark.parametrize("chunk", ["_", "__", "_3_3_", "_4_2_", "_01_", "3_4", "_3_x_",
                                   "_1000_", "_-1_"])
def test_a_malformed_recipients_chunk_is_refused(chunk: str) -> None:
    with pytest.raises(DecodeError) as e:
        wire.parse_key(f"swarm/s/agent/2/admm/x/to/{chunk}")
    assert e.value.reason == "key"


def test_recipients_are_checked_on_both_sides() -> None:
    x = next(m for m in sample_messages() if isinstance(m, wire.AdmmX) and m.recipients)
    d = next(m for m in sample_messages() if isinstance(m, wire.AdmmDuals) and m.recipients)
    for bad in ((3, 0), (0, 0), (x.sender, 5)):
        with pytest.raises(EncodeError):
            wire.encode(replace(x, recipients=bad), seq=1)
    with pytest.raises(EncodeError):  # an entry for 4, which is not a recipient
        wire.encode(replace(d, recipients=(0, 6)), seq=1)

    def unsorted(h: list) -> None:
        h[5][5] = [7, 3]

    def entry_outside(h: list) -> None:
        h[5][3] = [0, 6]

    for msg, edit in ((x, unsorted), (d, entry_outside)):
        with pytest.raises(DecodeError) as e:
            wire.decode(_repack(wire.encode(msg, seq=1), edit))
        assert e.value.reason == "schema"


def test_fit_recipients_sorts_drops_the_sender_and_falls_back_to_everyone() -> None:
    assert wire.fit_recipients(3, [7, 1, 3, 1]) == (1, 7)
    assert wire.fit_recipients(3, [3]) == ()
    many = wire.fit_recipients(47, range(48))
    assert len(many) == 47  # 48 vehicles fit a key with any swarm id
    assert len(wire.key_admm_duals("s" * 64, 47, many)) <= wire.MAX_KEY_CHARS
    assert wire.fit_recipients(99, range(100)) == ()  # too long a key: sent to every vehicle
    keys = wire.vehicle_admm_keys("s", 4)
    assert "swarm/s/agent/*/admm/x" in keys and "swarm/s/agent/*/admm/duals/to/$*_4_$*" in keys


@pytest.mark.parametrize("msg", sample_messages(), ids=lambda m: type(m).__name__)
@pytest.mark.parametrize("signed", [False, True])
def test_round_trip_every_message(msg: object, signed: bool) -> None:
    key = KEY if signed else None
    payload = wire.encode(msg, seq=42, key=key)
    assert len(payload) <= wire.MAX_PAYLOAD_BYTES
    dec = wire.decode(payload, key=key)
    assert dec.seq == 42
    assert dec.sender == msg.sender  # type: ignore[attr-defined]
    assert dec.t_s == msg.t_s  # type: ignore[attr-defined]
    assert dec.authenticated is signed
    assert_same(msg, dec.msg)
    # decoded arrays are read-only so that a consumer cannot alter shared buffers
    parts = [dec.msg, *(dec.msg.duals if isinstance(dec.msg, wire.AdmmDuals) else ())]
    for part in parts:
        for f in dataclasses.fields(part):
            v = getattr(part, f.name)
            if isinstance(v, np.ndarray):
                assert not v.flags.writeable, f.name


def test_arrays_are_little_endian_float64_with_shape() -> None:
    pos = np.arange(6, dtype=float).reshape(3, 2)
    payload = wire.encode(wire.AdmmX(1, 0.0, 0, 0, pos), seq=1)
    signed, tag = msgpack.unpackb(payload, raw=False)
    assert tag == wire.checksum(signed) and len(tag) == wire.CHECKSUM_BYTES
    version, code, sender, seq, _t_s, body = msgpack.unpackb(signed, raw=False)
    assert (version, code, sender, seq) == (wire.SCHEMA_VERSION, wire.TYPE_CODES[wire.AdmmX], 1, 1)
    shape, data = body[2]
    assert shape == [3, 2]
    assert data == pos.astype("<f8").tobytes()


@pytest.mark.parametrize("msg", sample_messages(), ids=lambda m: type(m).__name__)
def test_key_for_and_parse_key_agree(msg: object) -> None:
    key = wire.key_for("alpha-1", msg)
    parsed = wire.parse_key(key)
    assert parsed.swarm_id == "alpha-1"
    assert parsed.kind == wire.KIND_OF_TYPE[type(msg)]
    assert wire.key_matches_message(parsed, msg)


def test_parse_key_parts() -> None:
    assert wire.parse_key("swarm/s/agent/12/admm/duals") == wire.ParsedKey("s", "admm_duals", 12)
    assert wire.parse_key("swarm/s/agent/12/admm/duals").peer_id is None  # unused by this version
    assert wire.parse_key("swarm/s/gs/assign/4") == wire.ParsedKey("s", "assign", 4)
    assert wire.parse_key("swarm/s/world/obstacles") == wire.ParsedKey("s", "world")
    assert wire.parse_key("swarm/s/alive/65535").agent_id == wire.GROUND_ID
    assert wire.parse_key("swarm/s/alive/recorder").agent_id is None


@pytest.mark.parametrize(
    "key",
    [
        "",
        "swarm",
        "swarm/s",
        "other/s/agent/1/state",
        "swarm/s/agent/x/state",
        "swarm/s/agent/01/state",
        "swarm/s/agent/1/status",
        "swarm/s/agent/1/admm/dual/",
        "swarm/s/agent/1/admm/dual/3",  # the per-receiver dual key of the first wire version
        "swarm/s/agent/1/admm/duals/3",
        "swarm/s/agent/*/state",
        "swarm/s*/agent/1/state",
        "swarm/s/gs/assign",
        "swarm/s/world",
    ],
)
def test_parse_key_refuses(key: str) -> None:
    for _ in range(2):  # and again: a refused key is never remembered as parsed
        with pytest.raises(DecodeError) as e:
            wire.parse_key(key)
        assert e.value.reason == "key"


def test_parsed_keys_are_remembered_within_a_bound() -> None:
    key = "swarm/s/agent/7/state"
    first = wire.parse_key(key)
    assert wire.parse_key(key) is first  # parsed once
    for i in range(wire._PARSED_MAX + 10):  # a flood of distinct keys stays bounded
        wire.parse_key(f"swarm/f{i}/world/obstacles")
    assert len(wire._PARSED) <= wire._PARSED_MAX
    assert wire.parse_key(key) == wire.ParsedKey("s", wire.KIND_STATE, 7)
    with pytest.raises(DecodeError):
        wire.parse_key(123)  # type: ignore[arg-type]


def test_state_between_updates_has_its_own_key() -> None:
    msg = wire.AgentState(3, 0.5, np.zeros(2), np.zeros(2), "flying", step=2)
    key = wire.key_for("s", msg, between=True)
    assert key == "swarm/s/agent/3/state/between" == wire.key_state("s", 3, between=True)
    parsed = wire.parse_key(key)
    assert parsed == wire.ParsedKey("s", wire.KIND_STATE, 3, between=True)
    assert wire.key_matches_message(parsed, msg)
    assert not wire.parse_key(wire.key_for("s", msg)).between
    for bad in ("swarm/s/agent/3/state/later", "swarm/s/agent/3/state/between/x"):
        with pytest.raises(DecodeError):
            wire.parse_key(bad)
    # the ground tools' expression takes both, a vehicle's the update's only
    every, vehicle = zenoh.KeyExpr(wire.sub_keys("s")[wire.KIND_STATE]), zenoh.KeyExpr(
        wire.vehicle_state_key("s"))
    assert every.intersects(zenoh.KeyExpr(key)) and every.intersects(zenoh.KeyExpr(wire.key_state("s", 3)))
    assert vehicle.intersects(zenoh.KeyExpr(wire.key_state("s", 3)))
    assert not vehicle.intersects(zenoh.KeyExpr(key))


def test_key_mismatch_is_detected() -> None:
    msg = wire.AgentState(3, 0.0, np.zeros(2), np.zeros(2), "init")
    assert not wire.key_matches_message(wire.parse_key("swarm/s/agent/4/state"), msg)
    assert not wire.key_matches_message(wire.parse_key("swarm/s/agent/3/group"), msg)
    duals = next(m for m in sample_messages() if isinstance(m, wire.AdmmDuals))
    assert wire.key_matches_message(wire.parse_key("swarm/s/agent/1/admm/duals/to/_0_4_6_"),
                                    duals)
    assert not wire.key_matches_message(wire.parse_key("swarm/s/agent/4/admm/duals/to/_0_4_6_"),
                                        duals)
    assert not wire.key_matches_message(wire.parse_key("swarm/s/agent/1/admm/x/to/_0_4_6_"),
                                        duals)


def test_swarm_id_is_checked() -> None:
    with pytest.raises(ValueError, match="swarm id"):
        wire.key_for("a/b", sample_messages()[0])


@pytest.mark.parametrize(
    ("msg", "match"),
    [
        (wire.AgentState(1, 0.0, np.array([np.nan, 0.0]), np.zeros(2), "x"), "pos_m"),
        (wire.AgentState(1, float("inf"), np.zeros(2), np.zeros(2), "x"), "t_s"),
        (wire.AgentState(1, 0.0, np.zeros(3), np.zeros(2), "x"), "shape"),
        (wire.AdmmX(1, 0.0, 0, 0, np.zeros((wire.MAX_HORIZON + 1, 2))), "positions_m"),
        (wire.AdmmX(1, 0.0, 0, 0, np.zeros((0, 2))), "positions_m"),
        (wire.AdmmDual(1, 2, 0.0, 0, 0, np.zeros((3, 2)), np.zeros((3, 2))), "not a wire message"),
        (wire.AgentState(wire.GROUND_ID, 0.0, np.zeros(2), np.zeros(2), "x"), "sender"),
        (wire.AgentState(1, 0.0, np.zeros(2), np.zeros(2), "m" * 65), "mode"),
        ("not a message", "not a wire message"),
    ],
)
def test_encode_refuses_what_decode_would(msg: object, match: str) -> None:
    with pytest.raises(wire.EncodeError, match=match):
        wire.encode(msg, seq=1)


def test_encode_refuses_negative_seq() -> None:
    with pytest.raises(wire.EncodeError, match="seq"):
        wire.encode(sample_messages()[0], seq=-1)


def _repack(payload: bytes, mutate) -> bytes:
    """``payload`` with its header mutated, sealed again (a valid checksum) as a sender would."""
    signed, _tag = msgpack.unpackb(payload, raw=False)
    header = msgpack.unpackb(signed, raw=False)
    mutate(header)
    return wire.seal(msgpack.packb(header, use_bin_type=True))


def _state_payload() -> bytes:
    return wire.encode(wire.AgentState(1, 0.0, np.ones(2), np.zeros(2), "init"), seq=5)


def _set(path: tuple, value: object):
    def f(h: list) -> None:
        target = h
        for p in path[:-1]:
            target = target[p]
        target[path[-1]] = value

    return f


@pytest.mark.parametrize(
    ("mutate", "reason"),
    [
        (_set((0,), 99), "version"),
        (_set((1,), 77), "type"),
        (_set((2,), -1), "range"),
        (_set((2,), wire.GROUND_ID), "sender"),
        (_set((3,), "x"), "schema"),
        (_set((4,), float("nan")), "nonfinite"),
        (_set((5, 0, 1), np.array([np.inf, 0.0]).tobytes()), "nonfinite"),
        (_set((5, 0, 0), [3]), "shape"),
        (_set((5, 0, 1), b"\x00" * 8), "shape"),
        (_set((5,), [1, 2]), "schema"),
        (_set((5, 2), 5), "schema"),
        (_set((5, 3), True), "schema"),
    ],
)
def test_decode_reasons(mutate, reason: str) -> None:
    with pytest.raises(DecodeError) as e:
        wire.decode(_repack(_state_payload(), mutate))
    assert e.value.reason == reason


def test_decode_refuses_oversize_and_garbage() -> None:
    with pytest.raises(DecodeError) as e:
        wire.decode(b"\x00" * (wire.MAX_PAYLOAD_BYTES + 1))
    assert e.value.reason == "size"
    with pytest.raises(DecodeError) as e:
        wire.decode(b"\xc1")
    assert e.value.reason == "msgpack"
    with pytest.raises(DecodeError) as e:
        wire.decode(msgpack.packb({"a": 1}))
    assert e.value.reason == "envelope"
    with pytest.raises(DecodeError) as e:
        wire.decode("text")  # type: ignore[arg-type]
    assert e.value.reason == "type"


def test_declared_huge_array_is_refused_before_allocation() -> None:
    def huge(h: list) -> None:
        h[1] = wire.TYPE_CODES[wire.AdmmX]
        h[5] = [0, 0, [[10**9, 2], b""]]

    with pytest.raises(DecodeError) as e:
        wire.decode(_repack(_state_payload(), huge))
    assert e.value.reason == "shape"


def test_world_obstacle_validation() -> None:
    world = sample_messages()[-1]
    payload = wire.encode(world, seq=1)

    def negative_size(h: list) -> None:
        h[5][2][0][3] = -1.0

    with pytest.raises(DecodeError) as e:
        wire.decode(_repack(payload, negative_size))
    assert e.value.reason == "range"


# ---------------------------------------------------------------- AdmmDuals


def _entry(receiver: int, *, sender: int = 1, step: int = 2, iteration: int = 1, rows: int = 3,
           lam_rows: int | None = None) -> wire.AdmmDual:
    z = np.arange(2.0 * rows).reshape(rows, 2) + receiver
    lam = np.full((rows if lam_rows is None else lam_rows, 2), -0.5 * receiver)
    return wire.AdmmDual(sender, receiver, 0.4, step, iteration, z, lam)


def _bundle(*duals: wire.AdmmDual) -> wire.AdmmDuals:
    """Vehicle 1's duals of step 2, iteration 1."""
    return wire.AdmmDuals(1, 0.4, 2, 1, duals)


def test_admm_duals_round_trip_and_for_receiver() -> None:
    msg = _bundle(_entry(4), _entry(0), _entry(7))
    dec = wire.decode(wire.encode(msg, seq=3, key=KEY), key=KEY)
    assert dec.authenticated and dec.seq == 3 and dec.sender == 1
    assert_same(msg, dec.msg)
    assert [d.receiver for d in dec.msg.duals] == [4, 0, 7]  # in the sender's order
    for d in dec.msg.duals:  # each entry carries the bundle's sender, t_s, step and iteration
        assert (d.sender, d.t_s, d.step, d.iteration) == (1, 0.4, 2, 1)
    mine = dec.msg.for_receiver(0)
    assert mine is not None and mine.receiver == 0
    assert np.array_equal(mine.z_m, _entry(0).z_m) and np.array_equal(mine.lam, _entry(0).lam)
    assert dec.msg.for_receiver(3) is None  # 3 is not among 1's neighbours
    assert wire.key_for("s", msg) == wire.key_admm_duals("s", 1) == "swarm/s/agent/1/admm/duals"
    # no neighbour: the bundle still goes out (a waiting peer learns that none is for it)
    empty = wire.decode(wire.encode(_bundle(), seq=4)).msg
    assert empty == wire.AdmmDuals(1, 0.4, 2, 1, ()) and empty.for_receiver(0) is None


@pytest.mark.parametrize(
    ("duals", "match"),
    [
        ((_entry(4), _entry(0, step=3)), "entry for 0 is of sender 1 t_s 0.4 step 3 iteration 1"),
        ((_entry(4, iteration=0),), "entry for 4 is of sender 1 t_s 0.4 step 2 iteration 0"),
        ((_entry(4, sender=2),), "entry for 4 is of sender 2 t_s 0.4 step 2 iteration 1"),
        ((dataclasses.replace(_entry(4), t_s=0.6),), "t_s 0.6"),
        ((_entry(4), _entry(0), _entry(4)), "two entries for one receiver"),
        ((_entry(4, lam_rows=4),), "differ"),
        ((_entry(wire.MAX_AGENTS),), "receiver"),
        ((_entry(4, rows=wire.MAX_HORIZON + 1, lam_rows=wire.MAX_HORIZON + 1),), "z_m"),
        (tuple(_entry(j % wire.MAX_AGENTS) for j in range(wire.MAX_LIST + 1)), "at most"),
    ],
    ids=["other step", "other iteration", "other sender", "other t_s", "duplicate receiver",
         "z/lam shapes", "receiver range", "horizon", "too many"],
)
def test_encode_refuses_bad_admm_duals(duals: tuple[wire.AdmmDual, ...], match: str) -> None:
    with pytest.raises(wire.EncodeError, match=match):
        wire.encode(_bundle(*duals), seq=1)


def _lam_of_4_rows(h: list) -> None:
    h[5][2][0][2] = [[4, 2], np.zeros((4, 2)).astype("<f8").tobytes()]


@pytest.mark.parametrize(
    ("mutate", "reason"),
    [
        (lambda h: h[5][2].append(h[5][2][0]), "schema"),  # two entries for one receiver
        (_lam_of_4_rows, "shape"),  # z_m (3, 2), lam (4, 2)
        (lambda h: h[5][2][1].pop(), "schema"),  # an entry without lam
        (_set((5, 2, 0, 0), wire.MAX_AGENTS), "range"),
        (_set((5, 2), "x"), "schema"),
        (_set((5,), [2, 1]), "schema"),  # no entries field
        (_set((1,), 3), "type"),  # the code of the retired per-receiver AdmmDual
    ],
    ids=["duplicate receiver", "z/lam shapes", "short entry", "receiver range", "entries",
         "body", "retired code"],
)
@pytest.mark.parametrize("receiver", [None, 0, 4, 9])
def test_decode_refuses_bad_admm_duals(mutate, reason: str, receiver: int | None) -> None:
    """Also when decoded for one receiver: the other entries are checked for shape and size."""
    payload = wire.encode(_bundle(_entry(4), _entry(0)), seq=1)
    with pytest.raises(DecodeError) as e:
        wire.decode(_repack(payload, mutate), receiver=receiver)
    assert e.value.reason == reason


def test_a_vehicle_decodes_only_its_own_entry_of_a_duals_bundle() -> None:
    msg = _bundle(_entry(4), _entry(0), _entry(7))
    payload = wire.encode(msg, seq=3, key=KEY)
    full = wire.decode(payload, key=KEY).msg
    for j in (4, 0, 7):
        mine = wire.decode(payload, key=KEY, receiver=j).msg
        assert [d.receiver for d in mine.duals] == [j]
        assert_same(mine.for_receiver(j), full.for_receiver(j))
        assert (mine.sender, mine.t_s, mine.step, mine.iteration) == (1, 0.4, 2, 1)
    assert wire.decode(payload, key=KEY, receiver=3).msg.duals == ()  # none is for 3

    def nan_in(entry: int):
        def mutate(h: list) -> None:
            h[5][2][entry][1] = [[3, 2], np.full((3, 2), np.nan).astype("<f8").tobytes()]
        return mutate

    # a non-finite entry is refused by the vehicle it is for, and by a full decode; the
    # others, which do not use it, take the bundle
    bad = _repack(wire.encode(_bundle(_entry(4), _entry(0)), seq=1), nan_in(1))  # 0's entry
    for receiver in (None, 0):
        with pytest.raises(DecodeError) as e:
            wire.decode(bad, receiver=receiver)
        assert e.value.reason == "nonfinite"
    assert [d.receiver for d in wire.decode(bad, receiver=4).msg.duals] == [4]


def _state_with(duals: wire.AdmmDuals | None, step: int = 3) -> wire.AgentState:
    return wire.AgentState(1, 0.6, np.ones(2), np.zeros(2), "flying", step=step, duals=duals)


def test_a_state_carries_the_last_duals_and_a_vehicle_decodes_its_own_entry() -> None:
    msg = _state_with(_bundle(_entry(4), _entry(0)))
    payload = wire.encode(msg, seq=3, key=KEY)
    assert_same(wire.decode(payload, key=KEY).msg, msg)
    mine = wire.decode(payload, key=KEY, receiver=0).msg
    assert [d.receiver for d in mine.duals.duals] == [0]
    assert_same(mine.duals.for_receiver(0), msg.duals.for_receiver(0))
    assert wire.decode(payload, key=KEY, receiver=5).msg.duals.duals == ()
    # a body of before (with a report, or without either) decodes without duals
    for body_len in (5, 6):
        def cut(h: list, n: int = body_len) -> None:
            h[5][:] = [*h[5][:5], None][:n]
        assert wire.decode(_repack(payload, cut)).msg.duals is None


@pytest.mark.parametrize(
    ("duals", "match"),
    [
        (dataclasses.replace(_bundle(), sender=2), "sender"),
        (_bundle(), "step before"),  # of the state's own step
        (dataclasses.replace(_bundle(), step=5), "step before"),
    ],
    ids=["other sender", "same step", "later step"],
)
def test_encode_refuses_carried_duals_not_of_the_sender_before_the_state(duals, match) -> None:
    with pytest.raises(wire.EncodeError, match=match):
        wire.encode(_state_with(duals, step=2), seq=1)
    with pytest.raises(wire.EncodeError, match="AdmmDual, expected AdmmDuals or None"):
        wire.encode(dataclasses.replace(_state_with(None), duals=_entry(0)), seq=1)


def test_decode_refuses_carried_duals_of_the_state_step_or_malformed() -> None:
    payload = wire.encode(_state_with(_bundle(_entry(4)), step=3), seq=1)

    def same_step(h: list) -> None:
        h[5][6][1][0] = 3  # the bundle's step: the state's own

    def nan_in(h: list) -> None:
        h[5][6][1][2][0][1] = [[3, 2], np.full((3, 2), np.nan).astype("<f8").tobytes()]

    for mutate, reason in ((same_step, "schema"), (nan_in, "nonfinite"),
                           (_set((5, 6), [0.4]), "schema")):
        with pytest.raises(DecodeError) as e:
            wire.decode(_repack(payload, mutate), receiver=4)
        assert e.value.reason == reason


def test_the_retired_per_receiver_dual_is_not_decoded() -> None:
    """A payload of the first wire version's AdmmDual (type 3, body [receiver, step,
    iteration, z_m, lam]) is refused by its type code; 3 is never given to another type."""
    arr = [[3, 2], np.zeros((3, 2)).astype("<f8").tobytes()]
    signed = msgpack.packb([wire.SCHEMA_VERSION, 3, 1, 7, 0.4, [4, 2, 1, arr, arr]],
                           use_bin_type=True)
    for key in (None, KEY):
        with pytest.raises(DecodeError) as e:
            wire.decode(wire.seal(signed, key), key=key)
        assert e.value.reason == "type"
    assert 3 not in wire.TYPES_BY_CODE
    codes = {wire.AgentState: 1, wire.AdmmX: 2, wire.GroupReport: 4, wire.Telemetry: 5,
             wire.Assignment: 6, wire.WorldMsg: 7, wire.AdmmDuals: 8, wire.Command: 9,
             wire.CommandAck: 10}  # explicit, never reused
    assert codes == wire.TYPE_CODES
    assert set(wire.TYPE_CODES) == set(wire.MESSAGE_TYPES)


def _telemetry() -> wire.Telemetry:
    return next(m for m in sample_messages() if isinstance(m, wire.Telemetry))


@pytest.mark.parametrize("dropped", [1, 2, 3],
                         ids=["without mission members", "without inputs", "without members"])
def test_old_telemetry_without_optional_fields_still_decodes(dropped: int) -> None:
    payload = wire.encode(_telemetry(), seq=1)

    def drop(h: list) -> None:
        assert len(h[5]) == 15
        del h[5][15 - dropped:]

    dec = wire.decode(_repack(payload, drop))
    assert dec.msg.mission_members == ()
    assert (dec.msg.inputs is None) == (dropped >= 2)
    assert dec.msg.members == (() if dropped == 3 else (1, 2, 6))


def test_inputs_of_the_first_wire_version_decode_as_not_reported() -> None:
    # senders only, before the message references: the telemetry is kept, its inputs dropped
    payload = wire.encode(_telemetry(), seq=1)

    def old(h: list) -> None:
        h[5][13] = [[1, 2], [1, 2], [[1, 2], [1]], [[1, 2], [1]], [1, 2], 0.0, 1]

    dec = wire.decode(_repack(payload, old))
    assert dec.msg.inputs is None and dec.msg.members == (1, 2, 6)


@pytest.mark.parametrize(
    "inputs",
    [
        wire.UpdateInputs(),  # nothing used: no peer heard, no world, the initial mission
        dataclasses.replace(INPUTS, world_t_s=0.0, epoch=0),
        INPUTS,
    ],
)
def test_telemetry_inputs_round_trip(inputs: wire.UpdateInputs) -> None:
    tel = dataclasses.replace(_telemetry(), inputs=inputs)
    got = wire.decode(wire.encode(tel, seq=3)).msg.inputs
    assert got == inputs  # tuples of tuples again: a list would not compare equal


def test_inputs_name_messages_by_reference() -> None:
    """The references travel flat: a state as [sender, t_s], an x or duals bundle as sender,
    step, iteration and a report as sender, step, each kind one list of integers."""
    tel = dataclasses.replace(_telemetry(), inputs=INPUTS)
    signed, _tag = msgpack.unpackb(wire.encode(tel, seq=1), raw=False)
    body = msgpack.unpackb(signed, raw=False)[5]
    alive, states, xs, duals, reports, world_t_s, epoch, command_seq = body[13]
    assert alive == [1, 2, 3, 5]
    assert states == [[1, 1.4], [2, 1.4], [3, 1.2]]
    assert xs == [[1, 7, 0, 2, 7, 0, 3, 6, 1], [1, 7, 1, 3, 7, 1], []]
    assert duals == [[1, 7, 0, 3, 6, 1], [1, 7, 1], []]
    assert reports == [2, 7, 3, 6]
    assert (world_t_s, epoch, command_seq) == (2.5, 4, 17)
    got = wire.decode(wire.seal(signed)).msg.inputs
    assert got.states[2] == (3, 1.2) and isinstance(got.states[2][1], float)
    assert got.xs[0][2] == (3, 6, 1) and got.duals[0][1] == (3, 6, 1)  # older stand-ins
    assert got.reports == ((2, 7), (3, 6))


# a reference's sender is a vehicle: 0 .. MAX_AGENTS - 1, as the ids were before the references


@pytest.mark.parametrize(
    ("inputs", "match"),
    [
        (dataclasses.replace(INPUTS, states=((-1, 0.0),)), "inputs.states"),
        (dataclasses.replace(INPUTS, states=(1, 2)), "inputs.states"),  # bare ids: not refs
        (dataclasses.replace(INPUTS, states=((1, float("nan")),)), "inputs.states t_s"),
        (dataclasses.replace(INPUTS, states=((1, 0.0, 2),)), "inputs.states"),
        (dataclasses.replace(INPUTS, states=((wire.MAX_AGENTS, 0.0),)),
                     "inputs.states"),
        (dataclasses.replace(INPUTS, xs=(((65536, 0, 0),),)), "inputs.xs"),
        (dataclasses.replace(INPUTS, xs=(((wire.MAX_AGENTS, 0, 0),),)), "inputs.xs"),
        (dataclasses.replace(INPUTS, xs=(((1, 7),),)), "inputs.xs"),  # a ref without iteration
        (dataclasses.replace(INPUTS, xs=((1, 2, 3),)), "inputs.xs"),  # bare ids: not refs
        (dataclasses.replace(INPUTS, duals=(((1, -2, 0),),)), "inputs.duals"),
        (dataclasses.replace(INPUTS, duals=((),) * (wire.MAX_LIST + 1)), "inputs.duals"),
        (dataclasses.replace(INPUTS, reports=((2, 7, 0),)), "inputs.reports"),
        (dataclasses.replace(INPUTS, reports=((-1, 7),)), "inputs.reports"),
        (dataclasses.replace(INPUTS, world_t_s=float("nan")), "inputs.world_t_s"),
        (dataclasses.replace(INPUTS, epoch=-1), "inputs.epoch"),
    ],
)
def test_encode_refuses_bad_inputs(inputs: wire.UpdateInputs, match: str) -> None:
    with pytest.raises(wire.EncodeError, match=match):
        wire.encode(dataclasses.replace(_telemetry(), inputs=inputs), seq=1)


@pytest.mark.parametrize(
    ("mutate", "reason"),
    [
        (_set((5, 13), [[], [], [], []]), "schema"),  # too few fields
        (_set((5, 13, 2), [[1, 7, 0], "x"]), "schema"),  # an iteration that is not a list of ints
        (_set((5, 13, 2), [[1, 7, 0, 2, 7]]), "schema"),  # not a whole number of references
        (_set((5, 13, 4), [2, 7, 3]), "schema"),
        (_set((5, 13, 1), [[2, 1.4], [3]]), "schema"),  # a state without its t_s
        (_set((5, 13, 1), [[2, float("inf")]]), "nonfinite"),
        (_set((5, 13, 1), [[65536, 1.4]]), "range"),
        (_set((5, 13, 1), [[wire.MAX_AGENTS, 1.4]]), "range"),
        (_set((5, 13, 2), [[-1, 7, 0]]), "range"),
        (_set((5, 13, 4), [65536, 7]), "range"),
        (_set((5, 13, 3), [[1, 7, -2]]), "range"),
        (_set((5, 13, 5), float("inf")), "nonfinite"),
        (_set((5, 13, 6), -2), "range"),
    ],
)
def test_decode_refuses_bad_inputs(mutate, reason: str) -> None:
    with pytest.raises(DecodeError) as e:
        wire.decode(_repack(wire.encode(_telemetry(), seq=1), mutate))
    assert e.value.reason == reason


def _flip_seq_bit(payload: bytes, bit: int) -> bytes:
    """``payload`` with one bit of its seq flipped in transit (the tag kept)."""
    signed, tag = msgpack.unpackb(payload, raw=False)
    header = msgpack.unpackb(signed, raw=False)
    header[3] ^= 1 << bit
    return msgpack.packb([msgpack.packb(header, use_bin_type=True), tag], use_bin_type=True)


@pytest.mark.parametrize("bit", [0, 40, 62])
def test_a_corrupted_unsigned_payload_fails_its_checksum(bit: int) -> None:
    with pytest.raises(DecodeError) as e:
        wire.decode(_flip_seq_bit(_state_payload(), bit))
    assert e.value.reason == "checksum"
    assert e.value.reason not in wire.AUTH_REASONS  # counted as malformed
    # with the key it is refused as unsigned, as before
    with pytest.raises(DecodeError) as e:
        wire.decode(_flip_seq_bit(_state_payload(), bit), key=KEY)
    assert e.value.reason == "unsigned"


def test_tags_without_a_key_checksum_hmac_or_the_old_nil() -> None:
    payload = _state_payload()
    signed, tag = msgpack.unpackb(payload, raw=False)
    assert len(tag) == wire.CHECKSUM_BYTES and wire.checksum(signed) == tag
    assert wire.checksum(signed + b"x") != tag
    # a signed payload: without the key its HMAC cannot be checked, the message is taken
    dec = wire.decode(wire.seal(signed, KEY))
    assert dec.seq == 5 and not dec.authenticated
    assert wire.decode(wire.seal(signed, KEY), key=KEY).authenticated
    # a payload of a sender from before the checksum (a nil tag) still decodes without a key
    old = msgpack.packb([signed, None], use_bin_type=True)
    assert wire.decode(old).seq == 5
    with pytest.raises(DecodeError) as e:
        wire.decode(old, key=KEY)
    assert e.value.reason == "unsigned"
    # any other tag is not of the envelope
    for bad in (b"\x00" * 7, b"\x00" * 16, "text"):
        with pytest.raises(DecodeError) as e:
            wire.decode(msgpack.packb([signed, bad], use_bin_type=True))
        assert e.value.reason == "envelope"


def test_peek_header() -> None:
    assert wire.peek_header(_state_payload()) == (wire.TYPE_CODES[wire.AgentState], 1, 5, 0.0)
    assert wire.peek_header(b"junk") is None


@pytest.mark.parametrize(("ids", "reason"), [
    ([True], "schema"), ([1.0], "schema"), (["2"], "schema"), ([-1], "range"),
    ([wire.MAX_AGENTS], "range"), ([0, 3, wire.MAX_AGENTS - 1], None), ([], None),
])
def test_id_lists_are_checked_element_by_element(ids, reason) -> None:
    x = wire.AdmmX(1, 0.0, 3, 0, np.zeros((4, 2)), proposed_neighbours=(2,))
    payload = _repack(wire.encode(x, seq=5), _set((5, 3), ids))
    if reason is None:
        assert wire.decode(payload).msg.proposed_neighbours == tuple(ids)
        return
    with pytest.raises(DecodeError, match="proposed_neighbours") as e:
        wire.decode(payload)
    assert e.value.reason == reason
