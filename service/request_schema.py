"""The request schemas of the OpenAPI document narrowed to what the server enforces, so that a request the
schema accepts is one the server accepts (and a client generated from it builds only such requests):
the bundle's cameras, image size, proprio dim, plan horizon and action dim as exact array lengths, the
limits of /info as maxItems / maxLength / minimum / maximum, at least one plan and one narration,
non-blank strings, and verify's "observation + plans, or narrations"."""

from __future__ import annotations

import copy
import json
from dataclasses import dataclass
from pathlib import Path

from .settings import Settings

# Whitespace as both readers of the schema count it: Python's str.isspace() (\x1c-\x1f and \x85 too)
# and JSON Schema's ECMA \s (\ufeff too). A plain \S would let a schema-valid "\x1f" fail the server.
WHITESPACE = "\t\n\v\f\r\x1c\x1d\x1e\x1f \x85\xa0\u1680" + "".join(map(chr, range(0x2000, 0x200b))) + \
    "\u2028\u2029\u202f\u205f\u3000\ufeff"
# a pattern is searched, not anchored: at least one character that is not whitespace
NOT_BLANK = "[^" + "".join(f"\\u{ord(c):04x}" for c in WHITESPACE) + "]"


def is_blank(text: str) -> bool:
    return not text.strip(WHITESPACE)


@dataclass(frozen=True)
class Shapes:
    """What a bundle expects of a request's arrays."""

    cameras: tuple[str, ...]
    image_size: int
    proprio_dim: int
    horizon: int
    action_dim: int

    @classmethod
    def from_manifest(cls, manifest: dict) -> Shapes:
        obs, act = manifest["observation"], manifest["action"]
        return cls(tuple(obs["cameras"]), int(obs["image_size"]), int(obs["proprio_dim"]), int(act["horizon"]),
                   int(act["dim"]))

    @classmethod
    def of_bundle_dir(cls, bundle: Path) -> Shapes | None:
        """From bundle.json alone (no weights loaded); None when there is no readable manifest."""
        try:
            return cls.from_manifest(json.loads((Path(bundle) / "bundle.json").read_text()))
        except (OSError, ValueError, KeyError, TypeError):
            return None


def _exact(schema: dict, *lengths: int) -> dict:
    """`schema` (nested arrays) with exactly `lengths` items at its outer levels."""
    out = dict(schema)
    if lengths:
        out.update(minItems=lengths[0], maxItems=lengths[0], items=_exact(schema["items"], *lengths[1:]))
    return out


def _bounded(schema: dict, bound: float) -> dict:
    """The innermost number schema within +-bound."""
    if schema.get("type") == "array":
        return {**schema, "items": _bounded(schema["items"], bound)}
    return {**schema, "minimum": -bound, "maximum": bound}


def _nullable(prop: dict) -> dict:
    """The non-null branch of an `X | None` property (pydantic's anyOf [X, null])."""
    return next(s for s in prop["anyOf"] if s.get("type") != "null") if "anyOf" in prop else prop


def _given(field: str) -> dict:
    return {"required": [field], "properties": {field: {"not": {"type": "null"}}}}


def narrow(schemas: dict, settings: Settings, shapes: Shapes | None) -> None:
    """Narrow the request schemas in `schemas` (components/schemas) in place."""
    obs = schemas["Observation"]["properties"]
    image = obs["images"]["additionalProperties"]
    plans_count = {"minItems": 1, "maxItems": settings.max_plans}
    if shapes is not None:
        size = shapes.image_size
        image = {**_exact(image, size, size, 3), "description": f"image [{size},{size},3] uint8 RGB"}
        obs["images"] = {**{k: v for k, v in obs["images"].items() if k != "additionalProperties"},
                         "description": f"camera name -> image, for each of the bundle's cameras "
                                        f"{', '.join(shapes.cameras)}",
                         "properties": {cam: copy.deepcopy(image) for cam in shapes.cameras},
                         "required": list(shapes.cameras), "additionalProperties": False}
        obs["proprio"] = _exact(obs["proprio"], shapes.proprio_dim)
    obs["proprio"] = _bounded(obs["proprio"], settings.max_abs_value)
    obs["images"]["minProperties"] = 1
    for name in ("SteerRequest", "NarrateRequest", "VerifyRequest"):
        props = schemas[name]["properties"]
        plans = _nullable(props["plans"])
        plans.update(plans_count)
        if shapes is not None:
            plans["items"] = _exact(plans["items"], shapes.horizon, shapes.action_dim)
            plans["description"] = (f"plans [N,{shapes.horizon},{shapes.action_dim}] (N from 1 to "
                                    f"{settings.max_plans}), float32, the robot's action space")
        plans["items"] = _bounded(plans["items"], settings.max_abs_value)
        _nullable(props["deadline_ms"])["maximum"] = settings.max_deadline_ms
        if "task" in props:
            props["task"].update(maxLength=settings.max_task_chars, pattern=NOT_BLANK)
    _nullable(schemas["SteerRequest"]["properties"]["k"])["maximum"] = settings.max_k
    schemas["Episode"]["properties"]["steps"]["maxItems"] = settings.max_episode_steps
    schemas["EpisodeStep"]["properties"]["narration"].update(maxLength=settings.max_task_chars, pattern=NOT_BLANK)
    verify = schemas["VerifyRequest"]
    narrations = _nullable(verify["properties"]["narrations"])
    narrations["maxItems"] = settings.max_narrations
    narrations["items"].update(minLength=1, maxLength=settings.max_task_chars, pattern=NOT_BLANK)
    verify["oneOf"] = [
        {"allOf": [_given("observation"), _given("plans")], "not": _given("narrations")},
        {"allOf": [_given("narrations")], "not": {"anyOf": [_given("observation"), _given("plans")]}},
    ]
    verify["description"] = "give either observation + plans, or narrations"
