"""schemathesis hooks for msgpack, the service's second encoding: bodies are packed with the service's
codec, answers unpacked to plain lists for schema validation. test_schemathesis.py imports it; the st
CLI loads it with SCHEMATHESIS_HOOKS=tests.reliability.st_hooks."""

from __future__ import annotations

import json

import schemathesis
from forewarn_client import codec

INT_RANGE = (-2**63, 2**64 - 1)  # what msgpack can carry


def _msgpack_safe(value):
    """JSON Schema integers are unbounded, msgpack's are 64-bit: send larger ones as floats."""
    if isinstance(value, bool):
        return value
    if isinstance(value, int) and not INT_RANGE[0] <= value <= INT_RANGE[1]:
        return float(value)
    if isinstance(value, list):
        return [_msgpack_safe(v) for v in value]
    if isinstance(value, dict):
        return {k: _msgpack_safe(v) for k, v in value.items()}
    return value


@schemathesis.serializer(codec.MSGPACK)
def _msgpack(ctx, value) -> bytes:
    return codec.encode_msgpack(_msgpack_safe(value))


@schemathesis.deserializer(codec.MSGPACK)
def _unpack(ctx, response):
    return json.loads(codec.encode_json(codec.decode_msgpack(response.content)))
