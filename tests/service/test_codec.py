"""The wire codec: openpi-compatible msgpack numpy maps, JSON nested lists, and refusals that name the
offending field."""

from __future__ import annotations

import functools
import json

import msgpack
import numpy as np
import pytest
from forewarn_wire import codec
from forewarn_wire.codec import CodecError


# openpi's msgpack_numpy, as published (openpi/src/openpi_client/msgpack_numpy.py): the reference
# that a robot client already speaking openpi uses on its side of the wire
def openpi_pack_array(obj):
    if isinstance(obj, np.ndarray | np.generic) and obj.dtype.kind in ("V", "O", "c"):
        raise ValueError(f"Unsupported dtype: {obj.dtype}")
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": obj.shape}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    return obj


def openpi_unpack_array(obj):
    if b"__ndarray__" in obj:
        return np.ndarray(buffer=obj[b"data"], dtype=np.dtype(obj[b"dtype"]), shape=obj[b"shape"])
    if b"__npgeneric__" in obj:
        return np.dtype(obj[b"dtype"]).type(obj[b"data"])
    return obj


openpi_packb = functools.partial(msgpack.packb, default=openpi_pack_array)
openpi_unpackb = functools.partial(msgpack.unpackb, object_hook=openpi_unpack_array)


ARRAYS = [np.arange(24, dtype=np.float32).reshape(2, 3, 4), np.arange(12, dtype=np.uint8).reshape(2, 2, 3),
          np.array([True, False]), np.array([-1, 2**40], dtype=np.int64), np.zeros((0, 64, 8), np.float32),
          np.array(3.5, dtype=np.float64)]


@pytest.mark.parametrize("arr", ARRAYS, ids=lambda a: f"{a.dtype}{list(a.shape)}")
def test_msgpack_round_trip_keeps_dtype_shape_and_values(arr):
    out = codec.decode_msgpack(codec.encode_msgpack({"x": arr, "nested": [{"y": arr}]}))
    for got in (out["x"], out["nested"][0]["y"]):
        assert got.dtype == arr.dtype and got.shape == arr.shape
        np.testing.assert_array_equal(got, arr)


def test_encoded_arrays_are_openpi_maps_that_openpi_decodes():
    arr = np.linspace(0, 1, 12, dtype=np.float32).reshape(3, 4)
    raw = msgpack.unpackb(codec.encode_msgpack({"plan": arr}))
    assert raw["plan"] == {b"__ndarray__": True, b"data": arr.tobytes(), b"dtype": "<f4", b"shape": [3, 4]}
    np.testing.assert_array_equal(openpi_unpackb(codec.encode_msgpack({"plan": arr}))["plan"], arr)


def test_decodes_what_openpi_packs_including_scalars():
    images = np.random.default_rng(0).integers(0, 256, (4, 4, 3), dtype=np.uint8)
    out = codec.decode_msgpack(openpi_packb({"images": {"front": images}, "k": np.int64(6)}))
    np.testing.assert_array_equal(out["images"]["front"], images)
    assert out["k"] == 6


def test_str_keyed_maps_are_read_too():
    arr = np.arange(6, dtype="<i4").reshape(2, 3)
    data = msgpack.packb({"a": {"__ndarray__": True, "data": arr.tobytes(), "dtype": "<i4", "shape": [2, 3]}})
    np.testing.assert_array_equal(codec.decode_msgpack(data)["a"], arr)


def test_object_arrays_are_refused_both_ways():
    with pytest.raises(TypeError, match="dtype object"):
        codec.encode_msgpack({"x": np.array([{}, None], dtype=object)})
    evil = msgpack.packb({"plans": {b"__ndarray__": True, b"data": b"\x80\x04K\x01.", b"dtype": "|O", b"shape": [1]}})
    with pytest.raises(CodecError, match="not allowed") as err:
        codec.decode_msgpack(evil)
    assert err.value.loc == ("plans",)


@pytest.mark.parametrize("dtype", ["|V8", "<c8", "[('a', '<f4')]", "U5", "not-a-dtype"])
def test_non_numeric_dtypes_are_refused(dtype):
    data = msgpack.packb({"x": {b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": dtype, b"shape": [1]}})
    with pytest.raises(CodecError) as err:
        codec.decode_msgpack(data)
    assert err.value.loc == ("x",)


def test_a_shape_that_claims_more_data_than_sent_is_refused_naming_the_field():
    data = msgpack.packb({"observation": {"proprio": {b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": "<f4",
                                                      b"shape": [8]}}})
    with pytest.raises(CodecError, match="needs 32 bytes, got 8") as err:
        codec.decode_msgpack(data)
    assert err.value.loc == ("observation", "proprio")


@pytest.mark.parametrize("payload, match", [
    (codec.encode_msgpack({"plans": np.zeros((4, 4), np.float32)})[:-7], "invalid msgpack"),
    (msgpack.packb({"a": msgpack.ExtType(42, b"x")}), "extension"),
    (b"\x82\xa1a\x01\xa1a\x02", "duplicate key 'a'"),  # {"a": 1, "a": 2}
    (b"\x81\xa1a\xa2\xff\xfe", "UTF-8"),  # a str holding invalid UTF-8
    (msgpack.packb({"x": {b"__ndarray__": True, b"data": b"", b"dtype": "<f4", b"shape": [-1]}}), "non-negative"),
])
def test_malformed_msgpack_raises_codec_error(payload, match):
    with pytest.raises(CodecError, match=match):
        codec.decode_msgpack(payload)


def test_json_carries_arrays_as_nested_lists_and_refuses_duplicates():
    arr = np.arange(6, dtype=np.float32).reshape(2, 3)
    assert json.loads(codec.encode_json({"plan": arr})) == {"plan": [[0, 1, 2], [3, 4, 5]]}
    with pytest.raises(CodecError, match="duplicate key 'task'"):
        codec.decode_json(b'{"task": "a", "task": "b"}')
    with pytest.raises(CodecError, match="invalid JSON at line 1"):
        codec.decode_json(b'{"task": ')


def test_content_type_selects_the_codec():
    assert codec.media_type("application/x-msgpack; charset=binary") == codec.MSGPACK
    assert codec.decode(codec.encode({"a": 1}, "application/msgpack"), "application/vnd.msgpack") == {"a": 1}
    assert codec.decode(codec.encode({"a": 1}, "application/json"), None) == {"a": 1}


@pytest.mark.parametrize("name", ["episode.msgpack", "episode.json"])
def test_request_files_round_trip(tmp_path, name):
    requests = [{"task": "t", "plans": np.ones((2, 3, 4), np.float32)}, {"task": "u", "plans": np.zeros((1, 3, 4))}]
    endpoint, back = codec.read_request_file(codec.write_request_file(tmp_path / name, requests))
    assert endpoint == "steer" and [r["task"] for r in back] == ["t", "u"]
    np.testing.assert_array_equal(np.asarray(back[0]["plans"]), requests[0]["plans"])


def test_request_file_of_another_format_is_refused(tmp_path):
    path = tmp_path / "x.json"
    path.write_text(json.dumps({"format": "something-else/9", "requests": []}))
    with pytest.raises(CodecError, match="unsupported request file format"):
        codec.read_request_file(path)
