"""Wire contract: round trip of every message, key builders/parsers, validation and limits."""

from __future__ import annotations

import dataclasses

import msgpack
import numpy as np
import pytest

from onboard import wire
from onboard.auth import SwarmKey
from onboard.errors import DecodeError
from onboard.world import Obstacle

pytestmark = pytest.mark.unit

KEY = SwarmKey(b"unit-test-swarm-key-0123456789")


INPUTS = wire.UpdateInputs(alive=(1, 2, 3, 5), states=(1, 2, 3), xs=((1, 2, 3), (1, 3), ()),
                           duals=((1, 3), (1,), ()), reports=(2, 3), world_t_s=2.5, epoch=4)


def _rng() -> np.random.Generator:
    return np.random.default_rng(1234)


def sample_messages() -> list[object]:
    rng = _rng()
    h = 20
    return [
        wire.AgentState(
            3, 1.25, rng.normal(size=2), rng.normal(size=2), "flying", health=5, step=7
        ),
        wire.AdmmX(
            2,
            0.4,
            step=2,
            iteration=1,
            positions_m=rng.normal(size=(h, 2)),
            proposed_neighbours=(0, 3),
            group_id=4,
        ),
        wire.AdmmDual(
            1, 4, 0.4, step=2, iteration=0, z_m=rng.normal(size=(h, 2)), lam=rng.normal(size=(h, 2))
        ),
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
        elif isinstance(va, tuple) and va and isinstance(va[0], Obstacle):
            assert len(va) == len(vb)
            for oa, ob in zip(va, vb, strict=True):
                assert_same(oa, ob)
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
    for f in dataclasses.fields(dec.msg):
        v = getattr(dec.msg, f.name)
        if isinstance(v, np.ndarray):
            assert not v.flags.writeable


def test_arrays_are_little_endian_float64_with_shape() -> None:
    pos = np.arange(6, dtype=float).reshape(3, 2)
    payload = wire.encode(wire.AdmmX(1, 0.0, 0, 0, pos), seq=1)
    signed, tag = msgpack.unpackb(payload, raw=False)
    assert tag is None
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
    assert wire.parse_key("swarm/s/agent/12/admm/dual/3") == wire.ParsedKey("s", "admm_dual", 12, 3)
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
        "swarm/s/agent/*/state",
        "swarm/s*/agent/1/state",
        "swarm/s/gs/assign",
        "swarm/s/world",
    ],
)
def test_parse_key_refuses(key: str) -> None:
    with pytest.raises(DecodeError) as e:
        wire.parse_key(key)
    assert e.value.reason == "key"


def test_key_mismatch_is_detected() -> None:
    msg = wire.AgentState(3, 0.0, np.zeros(2), np.zeros(2), "init")
    assert not wire.key_matches_message(wire.parse_key("swarm/s/agent/4/state"), msg)
    assert not wire.key_matches_message(wire.parse_key("swarm/s/agent/3/group"), msg)
    dual = sample_messages()[2]
    assert not wire.key_matches_message(wire.parse_key("swarm/s/agent/1/admm/dual/5"), dual)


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
        (wire.AdmmDual(1, 2, 0.0, 0, 0, np.zeros((3, 2)), np.zeros((4, 2))), "differ"),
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
    signed, tag = msgpack.unpackb(payload, raw=False)
    header = msgpack.unpackb(signed, raw=False)
    mutate(header)
    return msgpack.packb([msgpack.packb(header, use_bin_type=True), tag], use_bin_type=True)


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


def _telemetry() -> wire.Telemetry:
    return next(m for m in sample_messages() if isinstance(m, wire.Telemetry))


@pytest.mark.parametrize("dropped", [1, 2], ids=["without inputs", "without members"])
def test_old_telemetry_without_optional_fields_still_decodes(dropped: int) -> None:
    payload = wire.encode(_telemetry(), seq=1)

    def drop(h: list) -> None:
        assert len(h[5]) == 14
        del h[5][14 - dropped:]

    dec = wire.decode(_repack(payload, drop))
    assert dec.msg.inputs is None
    assert dec.msg.members == (() if dropped == 2 else (1, 2, 6))


@pytest.mark.parametrize(
    "inputs",
    [
        wire.UpdateInputs(),  # nothing used: no peer heard, no world, the initial mission
        dataclasses.replace(INPUTS, world_t_s=0.0, epoch=0),
    ],
)
def test_telemetry_inputs_round_trip(inputs: wire.UpdateInputs) -> None:
    tel = dataclasses.replace(_telemetry(), inputs=inputs)
    assert wire.decode(wire.encode(tel, seq=3)).msg.inputs == inputs


@pytest.mark.parametrize(
    ("inputs", "match"),
    [
        (dataclasses.replace(INPUTS, states=(-1,)), "inputs.states"),
        (dataclasses.replace(INPUTS, xs=((wire.MAX_AGENTS,),)), "inputs.xs"),
        (dataclasses.replace(INPUTS, world_t_s=float("nan")), "inputs.world_t_s"),
        (dataclasses.replace(INPUTS, epoch=-1), "inputs.epoch"),
        (dataclasses.replace(INPUTS, duals=((),) * (wire.MAX_LIST + 1)), "inputs.duals"),
    ],
)
def test_encode_refuses_bad_inputs(inputs: wire.UpdateInputs, match: str) -> None:
    with pytest.raises(wire.EncodeError, match=match):
        wire.encode(dataclasses.replace(_telemetry(), inputs=inputs), seq=1)


@pytest.mark.parametrize(
    ("mutate", "reason"),
    [
        (_set((5, 13), [[], [], [], []]), "schema"),  # too few fields
        (_set((5, 13, 2), [[1], "x"]), "schema"),  # an iteration that is not a list of ids
        (_set((5, 13, 1), [2, wire.MAX_AGENTS]), "range"),
        (_set((5, 13, 5), float("inf")), "nonfinite"),
        (_set((5, 13, 6), -2), "range"),
    ],
)
def test_decode_refuses_bad_inputs(mutate, reason: str) -> None:
    with pytest.raises(DecodeError) as e:
        wire.decode(_repack(wire.encode(_telemetry(), seq=1), mutate))
    assert e.value.reason == reason


def test_peek_header() -> None:
    assert wire.peek_header(_state_payload()) == (wire.TYPE_CODES[wire.AgentState], 1, 5, 0.0)
    assert wire.peek_header(b"junk") is None
