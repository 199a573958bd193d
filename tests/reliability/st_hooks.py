"""schemathesis hooks for msgpack, the service's second encoding: bodies are packed with the service's
codec, answers unpacked to plain lists for schema validation. test_schemathesis.py imports it; the st
CLI loads it with SCHEMATHESIS_HOOKS=tests.reliability.st_hooks."""

from __future__ import annotations

import json
import os
import re

import schemathesis
from forewarn_wire import codec

from service.episode import signature

# an episode with steps carries an HMAC that no schema can state: the small server's episode key, and
# its bundle id (the tests put it in this variable), sign generated episodes as the service would
EPISODE_KEY = "st-episode-key"
BUNDLE_ID_VARIABLE = "FOREWARN_ST_BUNDLE_ID"
HEX_SIGNATURE = re.compile(r"^[0-9a-f]{64}$")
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


def _progress_or_none(value) -> bool:
    return value is None or (isinstance(value, int | float) and not isinstance(value, bool) and 0 <= value <= 1)


def as_read(step: dict) -> dict:
    """A step as the server reads and signs it: a progress as a float, none left out."""
    return {"narration": step["narration"], **({"progress": float(step["progress"])}
                                               if step.get("progress") is not None else {})}


def signed(body):
    """`body` with its episode signed, where the steps are well-formed and the signature is a hex digest
    or missing, so that schema-valid steer requests stay acceptable while every other field is fuzzed;
    a signature the schema refuses (not hex, not a string) is left for the server to refuse."""
    episode = body.get("episode") if isinstance(body, dict) else None
    task = body.get("task") if isinstance(body, dict) else None
    if not (isinstance(episode, dict) and isinstance(task, str) and isinstance(episode.get("steps"), list)
            and episode["steps"] and set(episode) <= {"steps", "signature"}
            and all(isinstance(s, dict) and "narration" in s and set(s) <= {"narration", "progress"}
                    and isinstance(s["narration"], str) and _progress_or_none(s.get("progress"))
                    for s in episode["steps"])):
        return body
    given = episode.get("signature")
    if given is not None and not (isinstance(given, str) and HEX_SIGNATURE.match(given)):
        return body
    try:
        signature_ = signature(EPISODE_KEY.encode(), task, os.environ[BUNDLE_ID_VARIABLE], [as_read(s) for s in
                                                                                        episode["steps"]])
    except (UnicodeEncodeError, ValueError):  # lone surrogates: the server refuses them before the signature
        return body
    return {**body, "episode": {**episode, "signature": signature_}}


@schemathesis.hook
def before_call(ctx, case, kwargs):
    """Every phase's cases (the CLI's coverage phase too) pass here before they are sent."""
    case.body = signed(case.body)
