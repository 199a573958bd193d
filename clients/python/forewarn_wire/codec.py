"""The wire codec shared by the service and the robot client.

msgpack carries numpy arrays as openpi-style maps {"__ndarray__": true, "data": bytes, "dtype": "<f4",
"shape": [...]}, byte for byte as openpi's msgpack_numpy packs them (its keys are msgpack bin strings,
b"__ndarray__"; maps with str keys are read too); JSON carries them as nested lists. Only plain numeric
and bool dtypes cross the wire: object, structured and complex arrays are refused, so nothing is ever
unpickled. Decoding errors carry
the location of the offending field (`loc`), so the service can answer a 422 that names it.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

MSGPACK = "application/msgpack"
JSON = "application/json"
PROBLEM_JSON = "application/problem+json"
MSGPACK_ALIASES = (MSGPACK, "application/x-msgpack", "application/vnd.msgpack")
WIRE_KINDS = "biuf"  # bool, signed, unsigned, float: the only dtype kinds we accept
REQUEST_FILE_FORMAT = "forewarn-requests/1"


class CodecError(ValueError):
    """A payload that cannot be decoded; `loc` is the path to the offending field."""

    def __init__(self, msg: str, loc: tuple[str | int, ...] = ()):
        super().__init__(msg)
        self.msg = msg
        self.loc = loc


def media_type(content_type: str | None) -> str:
    """'application/msgpack; charset=x' -> 'application/msgpack' (lower case, aliases folded)."""
    base = (content_type or "").split(";")[0].strip().lower()
    return MSGPACK if base in MSGPACK_ALIASES else base


def is_msgpack(content_type: str | None) -> bool:
    return media_type(content_type) == MSGPACK


# ---------------------------------------------------------------- msgpack


def _wire_default(array: Callable[[np.ndarray], Any]) -> Callable[[Any], Any]:
    """The encoder's fallback for what msgpack/JSON lack: arrays via `array`, numpy scalars and paths."""

    def default(obj: Any) -> Any:
        if isinstance(obj, np.ndarray):
            if obj.dtype.kind not in WIRE_KINDS:
                raise TypeError(f"refusing to encode array of dtype {obj.dtype} (only bool/int/uint/float)")
            return array(obj)
        if isinstance(obj, np.generic):
            return obj.item()
        if isinstance(obj, Path):
            return str(obj)
        raise TypeError(f"cannot encode {type(obj).__name__}")

    return default


def _openpi_map(arr: np.ndarray) -> dict:
    arr = arr if arr.flags.c_contiguous else arr.copy(order="C")  # (ascontiguousarray makes 0-d 1-d)
    return {b"__ndarray__": True, b"data": arr.tobytes(), b"dtype": arr.dtype.str, b"shape": list(arr.shape)}


_pack_default = _wire_default(_openpi_map)
_json_default = _wire_default(np.ndarray.tolist)


def encode_msgpack(obj: Any) -> bytes:
    return msgpack.packb(obj, default=_pack_default, use_bin_type=True)


class _Duplicated(dict):
    """A decoded map in which `key` came more than once; refused where its full path is known."""

    key: Any = None


def _no_duplicates(pairs: list[tuple[Any, Any]]) -> dict:
    out = dict(pairs)
    if len(out) < len(pairs):
        out, seen = _Duplicated(out), set()
        for k, _ in pairs:
            if k in seen:
                out.key = k
                break
            seen.add(k)
    return out


def _text(s: str, loc: tuple, what: str = "text") -> str:
    """Invalid UTF-8 (decoded with surrogateescape) and escaped lone surrogates both show up as lone
    surrogates: refuse them here, where the field is known, before they reach a tokenizer."""
    if not s.isascii():
        try:
            s.encode()
        except UnicodeEncodeError:
            raise CodecError(f"{what} is not valid UTF-8", loc) from None
    return s


def _array_from_map(m: dict, loc: tuple) -> np.ndarray:
    extra = set(m) - {"__ndarray__", "data", "dtype", "shape"}
    if extra:
        raise CodecError(f"unexpected keys in ndarray map: {sorted(map(str, extra))}", loc)
    data, dtype, shape = m.get("data"), m.get("dtype"), m.get("shape")
    if not isinstance(data, bytes):
        raise CodecError("ndarray 'data' must be bytes", loc)
    if not isinstance(dtype, str):
        raise CodecError("ndarray 'dtype' must be a string such as '<f4'", loc)
    try:
        dt = np.dtype(dtype)
    except (TypeError, ValueError) as e:
        raise CodecError(f"unknown dtype {dtype!r}", loc) from e
    if dt.kind not in WIRE_KINDS or dt.fields is not None or dt.subdtype is not None:
        raise CodecError(f"dtype {dtype!r} is not allowed (only bool/int/uint/float)", loc)
    if not isinstance(shape, list | tuple) or not all(type(s) is int and s >= 0 for s in shape):
        raise CodecError("ndarray 'shape' must be a list of non-negative integers", loc)
    expected = math.prod(shape) * dt.itemsize
    if expected != len(data):
        raise CodecError(f"ndarray shape {list(shape)} x {dt.str} needs {expected} bytes, got {len(data)}", loc)
    try:
        return np.frombuffer(data, dtype=dt).reshape(shape)
    except ValueError as e:  # e.g. more dimensions than numpy supports
        raise CodecError(f"ndarray shape {list(shape)}: {e}", loc) from e


def _str_keys(obj: dict, loc: tuple) -> dict:
    out = {}
    for k, v in obj.items():
        if isinstance(k, bytes):  # openpi packs its ndarray keys as bin strings
            try:
                k = k.decode()
            except UnicodeDecodeError as e:
                raise CodecError("map keys must be UTF-8 strings", loc) from e
        if not isinstance(k, str):
            raise CodecError(f"map keys must be strings, got {type(k).__name__}", loc)
        _text(k, loc, "a map key")
        if k in out:
            raise CodecError(f"duplicate key {k!r}", (*loc, k))
        out[k] = v
    return out


def _from_wire(obj: Any, loc: tuple) -> Any:
    if isinstance(obj, dict):
        if isinstance(obj, _Duplicated):
            raise CodecError(f"duplicate key {obj.key!r}", (*loc, str(obj.key)))
        obj = _str_keys(obj, loc)
        if obj.get("__ndarray__") is True:
            return _array_from_map(obj, loc)
        if obj.get("__npgeneric__") is True:  # openpi encodes numpy scalars this way
            return obj.get("data")
        return {k: _from_wire(v, (*loc, k)) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_from_wire(v, (*loc, i)) for i, v in enumerate(obj)]
    if isinstance(obj, str):
        return _text(obj, loc)
    if isinstance(obj, msgpack.ExtType | msgpack.Timestamp):
        raise CodecError("msgpack extension types are not allowed", loc)
    return obj


def decode_msgpack(data: bytes) -> Any:
    try:
        raw = msgpack.unpackb(data, raw=False, unicode_errors="surrogateescape", object_pairs_hook=_no_duplicates,
                              strict_map_key=False)
    except (ValueError, msgpack.UnpackException, TypeError) as e:  # truncated, extra data, bad format
        raise CodecError(f"invalid msgpack: {e}") from e
    try:
        return _from_wire(raw, ())
    except RecursionError:
        raise CodecError("msgpack nested too deeply") from None


# ---------------------------------------------------------------- JSON


def encode_json(obj: Any) -> bytes:
    return json.dumps(obj, default=_json_default, separators=(",", ":")).encode()


_SURROGATE = re.compile("[\ud800-\udfff]")  # left by surrogateescape: the body had invalid UTF-8
_ESCAPED_SURROGATE = re.compile(r"\\u[dD][89a-fA-F]")  # \ud800..\udfff escapes, maybe unpaired


def _check_json(obj: Any, loc: tuple) -> None:
    """The slow path of decode_json: find the duplicated key or the invalid text, by its path."""
    if isinstance(obj, _Duplicated):
        raise CodecError(f"duplicate key {obj.key!r}", (*loc, _text(obj.key, loc, "a map key")))
    if isinstance(obj, dict):
        for k, v in obj.items():
            _check_json(v, (*loc, _text(k, loc, "a map key")))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            _check_json(v, (*loc, i))
    elif isinstance(obj, str):
        _text(obj, loc)


def decode_json(data: bytes) -> Any:
    # NaN/Infinity literals are parsed so that validation can name the field that holds them.
    text = data.decode("utf-8", "surrogateescape") if isinstance(data, bytes | bytearray) else data
    duplicated = []

    def pairs_hook(pairs: list) -> dict:
        out = _no_duplicates(pairs)
        if isinstance(out, _Duplicated):
            duplicated.append(out)
        return out

    try:
        obj = json.loads(text, object_pairs_hook=pairs_hook)
        if duplicated or _SURROGATE.search(text) or _ESCAPED_SURROGATE.search(text):
            _check_json(obj, ())
    except json.JSONDecodeError as e:
        raise CodecError(f"invalid JSON at line {e.lineno} column {e.colno}: {e.msg}") from e
    except RecursionError as e:
        raise CodecError("JSON nested too deeply") from e
    except CodecError:
        raise
    except ValueError as e:  # e.g. an integer of more than 4300 digits
        raise CodecError(f"invalid JSON: {e}") from e
    return obj


# ---------------------------------------------------------------- by content type


def encode(obj: Any, content_type: str) -> bytes:
    return encode_msgpack(obj) if is_msgpack(content_type) else encode_json(obj)


def decode(data: bytes, content_type: str | None) -> Any:
    return decode_msgpack(data) if is_msgpack(content_type) else decode_json(data)


# ---------------------------------------------------------------- recorded request files

def write_request_file(path: str | Path, requests: list[dict], endpoint: str = "steer") -> Path:
    """Record requests for replay by `forewarn-client`: {"format", "endpoint", "requests": [...]},
    msgpack when the name ends in .msgpack/.mpk, else JSON."""
    path = Path(path)
    doc = {"format": REQUEST_FILE_FORMAT, "endpoint": endpoint, "requests": list(requests)}
    path.write_bytes(encode_msgpack(doc) if path.suffix in (".msgpack", ".mpk") else encode_json(doc))
    return path


def read_request_file(path: str | Path) -> tuple[str, list[dict]]:
    """-> (endpoint, requests). A file holding a single request object is read as a list of one."""
    path = Path(path)
    data = path.read_bytes()
    doc = decode_msgpack(data) if path.suffix in (".msgpack", ".mpk") else decode_json(data)
    if isinstance(doc, dict) and "requests" in doc:
        if doc.get("format", REQUEST_FILE_FORMAT) != REQUEST_FILE_FORMAT:
            raise CodecError(f"unsupported request file format {doc.get('format')!r}", ("format",))
        requests = doc["requests"]
        if not isinstance(requests, list) or not all(isinstance(r, dict) for r in requests):
            raise CodecError("'requests' must be a list of request objects", ("requests",))
        return str(doc.get("endpoint", "steer")), requests
    if isinstance(doc, dict):
        return "steer", [doc]
    raise CodecError("a request file holds a request object or {'requests': [...]}")
