"""Property-based fuzz of the decoder: only DecodeError, bounded time, bounded memory."""

from __future__ import annotations

import tracemalloc

import msgpack
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

try:  # same folder: on sys.path when tests/unit is not a package
    from test_wire import sample_messages
except ImportError:  # pragma: no cover - tests/unit became a package
    from tests.unit.test_wire import sample_messages

from onboard import wire
from onboard.auth import SwarmKey
from onboard.errors import DecodeError

pytestmark = pytest.mark.unit

KEY = SwarmKey(b"fuzz-swarm-key-0123456789abcdef")
VALID = [wire.encode(m, seq=i + 1) for i, m in enumerate(sample_messages())]
VALID_SIGNED = [wire.encode(m, seq=i + 1, key=KEY) for i, m in enumerate(sample_messages())]
# decoding may copy the payload a few times (outer, inner, arrays); never more than this
MEMORY_LIMIT_BYTES = 8 * wire.MAX_PAYLOAD_BYTES

FUZZ = settings(
    max_examples=300,
    deadline=500,  # ms per example: a hang or a quadratic blow-up fails here
    suppress_health_check=[HealthCheck.too_slow],
    derandomize=True,
)


def decode_or_error(payload: bytes, key: SwarmKey | None = None) -> wire.Decoded | None:
    """Decode under memory tracing; only DecodeError may escape as a refusal."""
    tracemalloc.start()
    try:
        try:
            return wire.decode(payload, key=key)
        except DecodeError as e:
            assert isinstance(e.reason, str) and e.reason
            assert str(e)
            return None
    finally:
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        assert peak < MEMORY_LIMIT_BYTES, f"decode allocated {peak} bytes"


@FUZZ
@given(st.binary(max_size=2048))
def test_random_bytes(data: bytes) -> None:
    decode_or_error(data)
    decode_or_error(data, KEY)


@st.composite
def mutated(draw: st.DrawFn, pool: list[bytes]) -> bytes:
    data = bytearray(draw(st.sampled_from(pool)))
    for _ in range(draw(st.integers(1, 8))):
        op = draw(st.sampled_from(["flip", "set", "insert", "delete", "truncate"]))
        if not data:
            break
        i = draw(st.integers(0, len(data) - 1))
        if op == "flip":
            data[i] ^= 1 << draw(st.integers(0, 7))
        elif op == "set":
            data[i] = draw(st.integers(0, 255))
        elif op == "insert":
            data[i:i] = draw(st.binary(min_size=1, max_size=16))
        elif op == "delete":
            del data[i : i + draw(st.integers(1, 16))]
        else:
            del data[i:]
    return bytes(data)


@FUZZ
@given(mutated(VALID))
def test_mutated_valid_messages(data: bytes) -> None:
    decode_or_error(data)


@FUZZ
@given(mutated(VALID_SIGNED))
def test_mutated_signed_messages_never_authenticate_altered_content(data: bytes) -> None:
    dec = decode_or_error(data, KEY)
    if dec is not None:
        # only a mutation that leaves the signed bytes and the tag intact may still verify
        signed, tag = msgpack.unpackb(data, raw=False)
        assert any(msgpack.unpackb(v, raw=False) == [signed, tag] for v in VALID_SIGNED)


msgpack_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(min_value=-(2**63), max_value=2**64 - 1)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=80)
    | st.binary(max_size=80),
    lambda inner: (
        st.lists(inner, max_size=8) | st.dictionaries(st.text(max_size=8), inner, max_size=4)
    ),
    max_leaves=40,
)


@FUZZ
@given(
    code=st.integers(0, 9),
    sender=st.integers(-2, 70000),
    seq=st.integers(-2, 2**64 - 1),
    t_s=st.floats(allow_nan=True),
    body=msgpack_values,
)
def test_structured_garbage_in_a_valid_envelope(code, sender, seq, t_s, body) -> None:
    signed = msgpack.packb([wire.SCHEMA_VERSION, code, sender, seq, t_s, body], use_bin_type=True)
    decode_or_error(wire.seal(signed))  # with its checksum, as a sender without a key sends
    decode_or_error(msgpack.packb([signed, None], use_bin_type=True))  # an older sender's nil
    decode_or_error(wire.seal(signed, KEY), KEY)


@FUZZ
@given(
    st.sampled_from(VALID),
    st.integers(0, 40),
    msgpack_values,
)
def test_one_field_replaced_by_garbage(payload: bytes, which: int, value: object) -> None:
    signed, _tag = msgpack.unpackb(payload, raw=False)
    header = msgpack.unpackb(signed, raw=False)
    body = header[5]
    leaves = [(body, i) for i in range(len(body))]
    leaves += [(v, j) for v in body if isinstance(v, list) for j in range(len(v))]
    target, idx = leaves[which % len(leaves)]
    target[idx] = value
    inner = msgpack.packb(header, use_bin_type=True)
    decode_or_error(wire.seal(inner))  # a valid checksum: the body's validation is what is fuzzed


@FUZZ
@given(st.sampled_from(VALID), st.data())
def test_no_single_bit_flip_of_an_unsigned_payload_is_taken(payload: bytes, data) -> None:
    """Without a key a bit flipped in transit anywhere (a seq, a body, the tag, the framing) is
    refused: the checksum, or the envelope, no longer fits."""
    bit = data.draw(st.integers(0, 8 * len(payload) - 1))
    flipped = bytearray(payload)
    flipped[bit // 8] ^= 1 << (bit % 8)
    assert decode_or_error(bytes(flipped)) is None


def test_deep_nesting_is_refused_quickly() -> None:
    deep = b"\x91" * 100_000 + b"\xc0"  # 100k nested one-element arrays
    assert decode_or_error(deep) is None


@pytest.mark.parametrize(
    "payload",
    [
        b"\xc6\x7f\xff\xff\xff" + b"x" * 16,  # bin32 claiming 2 GiB
        b"\xdb\x7f\xff\xff\xff" + b"x" * 16,  # str32 claiming 2 GiB
        b"\xdd\xff\xff\xff\xff" + b"\xc0" * 16,  # array32 claiming 4 G elements
        b"\xdf\xff\xff\xff\xff" + b"\xc0" * 16,  # map32 claiming 4 G entries
        b"\x92\xc6\x00\x10\x00\x00" + b"\x00" * 64 + b"\xc0",  # inner message claiming 1 MiB
    ],
)
def test_declared_sizes_beyond_the_limits_allocate_nothing_big(payload: bytes) -> None:
    assert decode_or_error(payload) is None
    assert decode_or_error(payload, KEY) is None


def test_inner_header_claiming_huge_array_allocates_nothing_big() -> None:
    inner = b"\x96\x01\x02\x01\x01\xcb" + b"\x00" * 8 + b"\xdd\xff\xff\xff\xff"
    payload = msgpack.packb([inner, None], use_bin_type=True)
    assert decode_or_error(payload) is None
