"""The bad-input corpus: named malformed requests, as data. Each case builds its payload bytes from the
well-formed bodies of `bench.load.request_bodies` and says which status must come back and which
field (`loc` prefix) the problem document must name. Limits are those of conftest.SERVER_SETTINGS."""

from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np
from forewarn_wire import codec

JSON, MSGPACK = codec.JSON, codec.MSGPACK
PLANS = ["body", "plans"]
FRONT = ["body", "observation", "images", "front"]
PROPRIO = ["body", "observation", "proprio"]


@dataclass(frozen=True)
class Bad:
    name: str
    build: Callable[[dict], bytes]  # well-formed bodies per endpoint -> payload bytes
    loc: list  # a problem error's loc must start with this
    status: int = 422
    endpoint: str = "steer"
    content_type: str = MSGPACK
    transports: tuple[str, ...] = ("http", "zenoh")


def _with(bodies: dict, endpoint: str, path: tuple, value: Any = None, drop: bool = False) -> dict:
    """A deep copy of the endpoint's good body with the field at `path` replaced (or dropped)."""
    body = copy.deepcopy(bodies[endpoint])
    node = body
    for part in path[:-1]:
        node = node[part]
    if drop:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return body


def _nd(data: Any, dtype: Any, shape: Any, **extra) -> dict:
    """A hand-made openpi ndarray map, to lie about dtype, shape or data."""
    return {"__ndarray__": True, "data": data, "dtype": dtype, "shape": shape, **extra}


def _steer(path: tuple, value: Any = None, drop: bool = False, endpoint: str = "steer", as_json: bool = False):
    encode = codec.encode_json if as_json else codec.encode_msgpack
    return lambda b: encode(_with(b, endpoint, path, value, drop))


def _plans(b: dict) -> np.ndarray:
    return b["steer"]["plans"]


def _replace_task(raw: bytes, task: bytes) -> Callable[[dict], bytes]:
    """Swap the task string's bytes in an encoded body (to smuggle in bytes no encoder would write)."""
    return lambda b: raw(b).replace(b"pick up the cup by the handle", task, 1)


def _nested(depth: int) -> bytes:
    return b"\x81\xa4task" + b"\x91" * depth + b"\xa1x"  # {"task": [[[...["x"]...]]]}


def _duplicate_camera(b: dict) -> bytes:
    """{"images": {"front": .., "front": .., "wrist": ..}}: patch the images map header from 2 to 3 pairs."""
    raw = codec.encode_msgpack(b["steer"])
    front = codec.encode_msgpack(b["steer"]["observation"]["images"]["front"])
    assert raw.count(b"\xa6images\x82") == 1
    return raw.replace(b"\xa6images\x82", b"\xa6images\x83\xa5front" + front)


CASES: list[Bad] = [
    # ---- msgpack framing and the ndarray convention
    Bad("truncated msgpack", lambda b: codec.encode_msgpack(b["steer"])[:-100], ["body"]),
    Bad("trailing bytes after msgpack", lambda b: codec.encode_msgpack(b["steer"]) + b"\x01", ["body"]),
    Bad("not msgpack", lambda b: b"\xc1\xc1\xc1", ["body"]),
    Bad("empty body", lambda b: b"", ["body"]),
    Bad("top level is an array", lambda b: codec.encode_msgpack([1, 2, 3]), ["body"]),
    Bad("object dtype", _steer(("plans",), _nd(b"\x00" * 8, "|O", [1])), PLANS),
    Bad("void dtype", _steer(("plans",), _nd(b"\x00" * 8, "|V8", [1])), PLANS),
    Bad("complex dtype", _steer(("plans",), _nd(b"\x00" * 8, "<c8", [1])), PLANS),
    Bad("unicode dtype", _steer(("plans",), _nd(b"\x00" * 8, "<U2", [1])), PLANS),
    Bad("unknown dtype", _steer(("plans",), _nd(b"\x00" * 8, "float99", [2])), PLANS),
    Bad("shape claims more data than sent",
        lambda b: codec.encode_msgpack(_with(b, "steer", ("plans",), _nd(_plans(b)[:1].tobytes(), "<f4",
                                                                         list(_plans(b).shape)))), PLANS),
    Bad("negative shape", _steer(("plans",), _nd(b"", "<f4", [-1, 64, 8])), PLANS),
    Bad("shape of 100 dimensions", _steer(("plans",), _nd(b"", "<f4", [0] * 100)), PLANS),
    Bad("ndarray data not bytes", _steer(("plans",), _nd("AAAA", "<f4", [1])), PLANS),
    Bad("ndarray map with an extra key", _steer(("plans",), _nd(b"\x00" * 4, "<f4", [1], code="x")), PLANS),
    Bad("msgpack extension type", _steer(("task",), msgpack.ExtType(42, b"boom")), ["body", "task"]),
    Bad("map key not a string", lambda b: b"\x81\x01\x02", ["body"]),
    Bad("nested 5000 deep", lambda b: _nested(5000), ["body"]),
    Bad("nested 900 deep", lambda b: _nested(900), ["body"]),
    # ---- numbers
    Bad("NaN in plans", lambda b: codec.encode_msgpack(_with(b, "steer", ("plans",), np.where(
        np.arange(_plans(b).size).reshape(_plans(b).shape) == 77, np.nan, _plans(b)).astype(np.float32))), PLANS),
    Bad("Infinity in proprio (JSON)", lambda b: codec.encode_json(_with(
        b, "steer", ("observation", "proprio"), [float("inf")] + [0.0] * 7)), PROPRIO, content_type=JSON),
    Bad("NaN literal in plans (JSON)", _steer(("plans",), [[[float("nan")] * 8] * 64], as_json=True), PLANS,
        content_type=JSON),
    Bad("float64 beyond float32", _steer(("plans",), np.full((2, 64, 8), 1e300)), PLANS),
    # just over the +-1e6 bound as sent, on it once rounded to float32: the bound holds for the number sent
    Bad("plan value just over the bound (JSON)", _steer(("plans",), [[[1000000.0000000001] * 8] * 64],
                                                        as_json=True), PLANS, content_type=JSON),
    Bad("proprio value just under -bound", _steer(("observation", "proprio"), np.full(8, -1000000.0000000001)),
        PROPRIO),
    Bad("integer with 5000 digits (JSON)", lambda b: codec.encode_json(_with(b, "steer", ("k",), 1)).replace(
        b'"k":1', b'"k":' + b"9" * 5000), ["body"], content_type=JSON),
    # ---- images and proprio
    Bad("float image", _steer(("observation", "images", "front"), np.full((64, 64, 3), 0.5, np.float32)), FRONT),
    Bad("pixel value 300 (JSON)", _steer(("observation", "images", "front"), [[[300, 0, 0]] * 64] * 64,
                                         as_json=True), FRONT, content_type=JSON),
    Bad("image 32x32", _steer(("observation", "images", "front"), np.zeros((32, 32, 3), np.uint8)), FRONT),
    Bad("image with 4 channels", _steer(("observation", "images", "front"), np.zeros((64, 64, 4), np.uint8)),
        FRONT),
    Bad("wrong camera name", lambda b: codec.encode_msgpack(_with(b, "steer", ("observation", "images"), {
        "front": b["steer"]["observation"]["images"]["front"],
        "side": b["steer"]["observation"]["images"]["wrist"]})), ["body", "observation", "images", "side"]),
    Bad("camera missing", _steer(("observation", "images", "wrist"), drop=True), ["body", "observation", "images"]),
    Bad("duplicate camera key", _duplicate_camera, FRONT),
    Bad("proprio of 7 values", _steer(("observation", "proprio"), np.zeros(7, np.float32)), PROPRIO),
    # ---- plans
    Bad("plans 2-D", _steer(("plans",), np.zeros((64, 8), np.float32)), PLANS),
    Bad("horizon T mismatch", _steer(("plans",), np.zeros((3, 10, 8), np.float32)), PLANS),
    Bad("action dim A mismatch", _steer(("plans",), np.zeros((3, 64, 7), np.float32)), PLANS),
    Bad("empty plans", _steer(("plans",), np.zeros((0, 64, 8), np.float32)), PLANS),
    Bad("ragged plans (JSON)", _steer(("plans",), [[[0.0] * 8] * 64, [[0.0] * 8] * 63], as_json=True), PLANS,
        content_type=JSON),
    Bad("plans of strings (JSON)", _steer(("plans",), [[["a"] * 8] * 64], as_json=True), PLANS, content_type=JSON),
    Bad("33 plans, over the limit", _steer(("plans",), np.zeros((33, 64, 8), np.float32)), PLANS, status=413),
    # ---- task and text
    Bad("non-UTF-8 task (msgpack)", _replace_task(lambda b: codec.encode_msgpack(b["steer"]),
                                                  b"pick up the cup by the h\xffndle"), ["body", "task"]),
    Bad("non-UTF-8 task (JSON)", _replace_task(lambda b: codec.encode_json(b["steer"]),
                                               b"pick up the cup by the h\xffndle"), ["body", "task"],
        content_type=JSON),
    Bad("lone surrogate in the task (JSON)", _replace_task(lambda b: codec.encode_json(b["steer"]),
                                                           b"pick up the cup by the h\\udc80ndle"), ["body", "task"],
        content_type=JSON),
    Bad("lone surrogate in a narration (JSON)", lambda b: codec.encode_json(b["verify_text"]).replace(
        b"knocks it over", b"knocks it \\ud800over"), ["body", "narrations", 1], endpoint="verify",
        content_type=JSON),
    Bad("megabyte task", _steer(("task",), "x" * 1_000_000), ["body", "task"], status=413),
    Bad("blank task", _steer(("task",), "  \t "), ["body", "task"]),
    Bad("task is a number", _steer(("task",), 42), ["body", "task"]),
    Bad("task missing", _steer(("task",), drop=True), ["body", "task"]),
    Bad("task as bytes", _steer(("task",), b"pick the cup"), ["body", "task"]),
    Bad("duplicate task key (JSON)", lambda b: codec.encode_json(b["steer"]).replace(
        b'{"task":', b'{"task":"one","task":', 1), ["body", "task"], content_type=JSON),
    # ---- k and the other fields
    Bad("k = 0", _steer(("k",), 0), ["body", "k"]),
    Bad("k negative", _steer(("k",), -3), ["body", "k"]),
    Bad("k over the limit", _steer(("k",), 9), ["body", "k"], status=413),
    Bad("k as a string", _steer(("k",), "4"), ["body", "k"]),
    Bad("k as a float", _steer(("k",), 2.5), ["body", "k"]),
    Bad("k as a bool", _steer(("k",), True), ["body", "k"]),
    Bad("unknown field", _steer(("colour",), "red"), ["body", "colour"]),
    Bad("deadline_ms negative", _steer(("deadline_ms",), -5), ["body", "deadline_ms"]),
    Bad("deadline_ms over the limit", _steer(("deadline_ms",), 1e9), ["body", "deadline_ms"]),
    Bad("request_id with a newline", _steer(("request_id",), "abc\nSet-Cookie: x"), ["body", "request_id"]),
    Bad("return flags not bools", _steer(("return",), {"plans": "yes"}), ["body", "return", "plans"]),
    Bad("body over the byte limit", _steer(("task",), "x" * 2_100_000), ["body"], status=413),
    # ---- narrate / verify
    Bad("narrate without plans", _steer(("plans",), drop=True, endpoint="narrate"), PLANS, endpoint="narrate"),
    Bad("verify with narrations and plans", lambda b: codec.encode_msgpack(
        {**b["verify_plans"], "narrations": ["lifts it"]}), ["body"], endpoint="verify"),
    Bad("verify with neither", lambda b: codec.encode_msgpack({"task": "pick the cup"}), ["body"],
        endpoint="verify"),
    Bad("verify with no narrations", _steer(("narrations",), [], endpoint="verify_text"), ["body", "narrations"],
        endpoint="verify"),
    Bad("verify with a blank narration", _steer(("narrations",), ["lifts it", " "], endpoint="verify_text"),
        ["body", "narrations", 1], endpoint="verify"),
    Bad("verify with 9 narrations, over the limit", _steer(("narrations",), ["lifts it"] * 9,
                                                           endpoint="verify_text"),
        ["body", "narrations"], status=413, endpoint="verify"),
    # ---- HTTP only
    Bad("unsupported content type", lambda b: b"task=pick", ["header", "content-type"], status=415,
        content_type="application/x-www-form-urlencoded", transports=("http",)),
]
