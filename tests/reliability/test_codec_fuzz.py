"""A bounded hypothesis fuzz run of the wire codec (forewarn_wire.codec) and of the whole request
parser behind it: values round-trip through msgpack and JSON; arbitrary or mutated bytes either decode
or raise CodecError, and through service.contract.parse_request they end as a Problem (a 4xx), never as
any other exception (which the service would answer with a 500)."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
from forewarn_wire import codec
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from service.contract import ModelSpec, parse_request
from service.errors import Problem
from service.settings import Settings
from tests.reliability.conftest import SERVER_SETTINGS

pytestmark = pytest.mark.timeout(120)
FUZZ = settings(max_examples=400, deadline=None, database=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
WIRE_DTYPES = ("<f4", "<f8", "<f2", "<i1", "<i4", "<i8", "<u1", "<u2", "<u8", "|b1", ">f4", ">i2")

arrays = st.sampled_from(WIRE_DTYPES).flatmap(
    lambda dt: hnp.arrays(np.dtype(dt), hnp.array_shapes(min_dims=0, max_dims=4, min_side=0, max_side=4)))
scalars = (st.none() | st.booleans() | st.integers(-2**63, 2**64 - 1) | st.floats(allow_nan=False)
           | st.text(max_size=20) | st.binary(max_size=20))
keys = st.text(max_size=8).filter(lambda k: not k.startswith("__n"))
values = st.recursive(scalars | arrays, lambda inner: st.lists(inner, max_size=4)
                      | st.dictionaries(keys, inner, max_size=4), max_leaves=12)
json_values = st.recursive(st.none() | st.booleans() | st.integers(-2**80, 2**80) | st.floats(allow_nan=False)
                           | st.text(max_size=20), lambda inner: st.lists(inner, max_size=4)
                           | st.dictionaries(st.text(max_size=8), inner, max_size=4), max_leaves=12)

# hand-made wire fragments that no encoder writes but an attacker can: ndarray maps whose dtype, shape and
# data disagree (or have 70 dimensions), str entries with invalid UTF-8, nesting thousands deep, JSON
# with huge integers, escaped lone surrogates and duplicate keys
DTYPE_TEXT = st.sampled_from(["<f4", "|b1", "<i8", "|O", "<U3", "V4", "<c8", "M8", "f4,f4", "(2)f4", "float99", ""])


@st.composite
def ndarray_maps(draw) -> bytes:
    dtype = draw(DTYPE_TEXT | st.text(max_size=6))
    shape = draw(st.lists(st.integers(0, 3) | st.integers(-2, 2**40), max_size=70))
    try:
        size = int(np.prod(shape, dtype=object)) * np.dtype(dtype).itemsize
    except Exception:  # a dtype numpy does not know: any data will do
        size = 4
    data = b"\0" * size if 0 <= size <= 4096 and draw(st.booleans()) else draw(st.binary(max_size=16))
    return msgpack.packb({"__ndarray__": True, "data": data, "dtype": dtype, "shape": shape})


def raw_str(b: bytes) -> bytes:
    return b"\xd9" + bytes([len(b)]) + b  # msgpack str8 holding any bytes


msgpack_fragments = st.recursive(
    ndarray_maps() | st.binary(max_size=12).map(raw_str) | st.integers(1, 3000).map(lambda n: b"\x91" * n + b"\xc0"),
    lambda inner: st.lists(inner, max_size=3).map(lambda xs: bytes([0x90 | len(xs)]) + b"".join(xs))
    | st.lists(st.tuples(st.sampled_from([b"\xa4task", b"\xa5plans", b"\xa1k", b"\xa4task"]), inner), max_size=3)
    .map(lambda kv: bytes([0x80 | len(kv)]) + b"".join(k + v for k, v in kv)), max_leaves=6)
json_fragments = st.recursive(
    st.sampled_from(['"\\ud800"', '"\\udfff x"', '"\\ud83d\\ude00"', "NaN", "-Infinity", "1e999", '"\xff"', "null"])
    | st.integers(1, 6000).map(lambda n: "9" * n) | st.integers(1, 3000).map(lambda n: "[" * n + "]" * n),
    lambda inner: st.lists(inner, max_size=3).map(lambda xs: "[" + ",".join(xs) + "]")
    | st.lists(st.tuples(st.sampled_from(['"task"', '"plans"', '"k"', '"\\udc80"']), inner), max_size=3)
    .map(lambda kv: "{" + ",".join(f"{k}:{v}" for k, v in kv) + "}"), max_leaves=6)

SPEC = ModelSpec(bundle_id="fuzz", cameras=("front", "wrist"), image_size=8, proprio_dim=8, action_dim=8,
                 horizon=4, n_latents=16, latent_dim=40)
LIMITS = Settings(**{k: v for k, v in SERVER_SETTINGS.items() if k.startswith("max_")}, zenoh=False)
rng = np.random.default_rng(0)
GOOD = {"task": "pick up the cup", "k": 2, "plans": rng.uniform(-1, 1, (3, 4, 8)).astype(np.float32),
        "observation": {"images": {c: rng.integers(0, 256, (8, 8, 3), dtype=np.uint8) for c in ("front", "wrist")},
                        "proprio": np.zeros(8, np.float32)}}
GOOD_BYTES = {codec.MSGPACK: codec.encode_msgpack(GOOD), codec.JSON: codec.encode_json(GOOD)}


def same(a, b) -> bool:
    if isinstance(a, np.ndarray):
        # bit for bit: NaN arrays must round-trip too (np.array_equal calls NaN unequal to itself)
        return isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, list | tuple):
        return isinstance(b, list) and len(a) == len(b) and all(map(same, a, b))
    return type(a) is type(b) and a == b


def decodes_or_refuses(decode, data: bytes) -> None:
    try:
        decode(data)
    except codec.CodecError as e:
        assert isinstance(e.loc, tuple) and e.msg


def parses_or_problem(data: bytes, content_type: str) -> None:
    try:
        parse_request("steer", data, content_type, SPEC, LIMITS)
    except Problem as p:
        assert 400 <= p.status < 500 and p.errors, p.to_dict()


@FUZZ
@given(values)
def test_msgpack_round_trips_any_wire_value(value):
    assert same(value, codec.decode_msgpack(codec.encode_msgpack(value)))


@FUZZ
@given(json_values)
def test_json_round_trips_any_json_value(value):
    assert same(value, codec.decode_json(codec.encode_json(value)))


@FUZZ
@given(st.binary(max_size=256))
def test_arbitrary_bytes_decode_or_raise_codec_error(data):
    decodes_or_refuses(codec.decode_msgpack, data)
    decodes_or_refuses(codec.decode_json, data)


@FUZZ
@given(msgpack_fragments)
def test_hand_made_msgpack_ends_as_a_4xx(data):
    decodes_or_refuses(codec.decode_msgpack, data)
    parses_or_problem(data, codec.MSGPACK)


@FUZZ
@given(json_fragments)
def test_hand_made_json_ends_as_a_4xx(text):
    data = text.encode("utf-8", "surrogateescape")
    decodes_or_refuses(codec.decode_json, data)
    parses_or_problem(data, codec.JSON)


@FUZZ
@given(st.sampled_from(sorted(GOOD_BYTES)), st.data())
def test_mutated_requests_end_as_a_4xx(content_type, data):
    """Truncate, flip bytes in, or splice random bytes into a well-formed steer request."""
    raw = bytearray(GOOD_BYTES[content_type])
    for _ in range(data.draw(st.integers(1, 4), label="mutations")):
        at = data.draw(st.integers(0, len(raw) - 1), label="at")
        kind = data.draw(st.sampled_from(["truncate", "flip", "splice"]), label="kind")
        if kind == "truncate":
            del raw[at:]
        elif kind == "flip":
            raw[at] ^= data.draw(st.integers(1, 255), label="bits")
        else:
            raw[at:at] = data.draw(st.binary(min_size=1, max_size=8), label="bytes")
        if not raw:
            break
    parses_or_problem(bytes(raw), content_type)


@FUZZ
@given(values)
def test_any_decodable_value_as_a_request_ends_as_a_4xx(value):
    """Whatever a well-encoded msgpack body holds (wrong types anywhere), validation answers a 4xx."""
    parses_or_problem(codec.encode_msgpack(value), codec.MSGPACK)
    body = {**GOOD, "observation": value} if isinstance(value, dict) else {**GOOD, "plans": value}
    parses_or_problem(codec.encode_msgpack(body), codec.MSGPACK)
