"""The request contract: what the loaded bundle expects of a request's arrays (cameras, image size,
proprio dim, plan horizon, action dim) and the service limits, stated once. Both the runtime checks of
a validated request (`check_request`, 413/422 naming each field) and the request schemas of the OpenAPI
document (`narrow`: exact array lengths, the limits of /info as maxItems / maxLength / minimum /
maximum, at least one plan and one narration, non-blank strings, verify's "observation + plans, or
narrations") are derived from it, so that a request the schema accepts is one the server accepts."""

from __future__ import annotations

import copy
import json
from dataclasses import astuple, dataclass, field
from pathlib import Path

from forewarn_wire import codec

from .episode import episode_errors
from .errors import error_item, field_problem
from .schemas import NOT_BLANK, NarrateRequest, SteerRequest, VerifyRequest, is_blank, validate_request
from .settings import Settings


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


@dataclass(frozen=True)
class ModelSpec(Shapes):
    """The shapes, and what /info tells of the loaded bundle besides."""

    bundle_id: str = ""
    n_latents: int = 0
    latent_dim: int = 0
    manifest: dict = field(default_factory=dict, compare=False, repr=False)

    @classmethod
    def from_bundle(cls, bundle) -> ModelSpec:
        m = bundle.manifest
        return cls(*astuple(Shapes.from_manifest(m)), bundle_id=bundle.bundle_id, n_latents=int(bundle.lm.n_latents),
                   latent_dim=int(bundle.world_model.latent_dim), manifest=m)

    def observation_spec(self) -> dict:
        return {"cameras": list(self.cameras), "image_shape": [self.image_size, self.image_size, 3],
                "image_dtype": "uint8", "proprio_dim": self.proprio_dim}


def check_request(req: SteerRequest | NarrateRequest | VerifyRequest, spec: ModelSpec, settings: Settings) -> None:
    """Raise 413 for counts over the limits, else 422 listing every mismatch with the model's spec."""
    too_large = []
    task = getattr(req, "task", None)
    if task is not None and len(task) > settings.max_task_chars:
        too_large.append(error_item(["body", "task"],
                                    f"{len(task)} characters, the limit is {settings.max_task_chars}"))
    plans = getattr(req, "plans", None)
    if plans is not None and plans.shape[0] > settings.max_plans:
        too_large.append(error_item(["body", "plans"], f"{plans.shape[0]} plans, the limit is {settings.max_plans}"))
    k = getattr(req, "k", None)
    if k is not None and k > settings.max_k:
        too_large.append(error_item(["body", "k"], f"k={k}, the limit is {settings.max_k}"))
    narrations = getattr(req, "narrations", None)
    if narrations is not None:
        if len(narrations) > settings.max_narrations:
            too_large.append(error_item(["body", "narrations"],
                                        f"{len(narrations)} narrations, the limit is {settings.max_narrations}"))
        too_large += [error_item(["body", "narrations", i], f"{len(n)} characters, the limit is "
                                 f"{settings.max_task_chars}")
                      for i, n in enumerate(narrations) if len(n) > settings.max_task_chars]
    if too_large:
        raise field_problem(413, too_large)

    errors = []
    obs = getattr(req, "observation", None)
    if req.deadline_ms is not None and req.deadline_ms > settings.max_deadline_ms:
        errors.append(error_item(["body", "deadline_ms"], f"must be <= {settings.max_deadline_ms:g}"))
    episode = getattr(req, "episode", None)
    if episode is not None:
        errors += episode_errors(episode, req.task, spec.bundle_id, settings)
    if narrations is not None:
        errors += [error_item(["body", "narrations", i], "must not be blank")
                   for i, n in enumerate(narrations) if is_blank(n)]
    if obs is not None:
        for cam in obs.images:
            if cam not in spec.cameras:
                errors.append(error_item(["body", "observation", "images", cam],
                                         f"unknown camera {cam!r}; the model expects {list(spec.cameras)}"))
        missing = [c for c in spec.cameras if c not in obs.images]
        if missing:
            errors.append(error_item(["body", "observation", "images"], f"missing camera(s) {missing}"))
        size = (spec.image_size, spec.image_size, 3)
        for cam, img in obs.images.items():
            if cam in spec.cameras and img.shape != size:
                errors.append(error_item(["body", "observation", "images", cam],
                                         f"shape {list(img.shape)}, the model expects {list(size)}"))
        if obs.proprio.shape != (spec.proprio_dim,):
            errors.append(error_item(["body", "observation", "proprio"],
                                     f"{obs.proprio.shape[0]} values, the model expects {spec.proprio_dim}"))
    if plans is not None:
        n, t, a = plans.shape
        if n == 0:
            errors.append(error_item(["body", "plans"], "must hold at least one plan"))
        if t != spec.horizon:
            errors.append(error_item(["body", "plans"], f"horizon T={t}, the model expects T={spec.horizon}"))
        if a != spec.action_dim:
            errors.append(error_item(["body", "plans"], f"action dim A={a}, the model expects A={spec.action_dim}"))
    if errors:
        raise field_problem(422, errors)


def parse_request(endpoint: str, body: bytes, content_type: str, spec: ModelSpec, settings: Settings):
    """Raw body -> validated request of `endpoint`, for every transport: 413 over the size limit, 422
    naming the field for undecodable, ill-typed or mismatched content."""
    if len(body) > settings.max_body_bytes:
        raise field_problem(413, [error_item(["body"], f"{len(body)} bytes, the limit is {settings.max_body_bytes}")])
    try:
        obj = codec.decode(body, content_type)
    except codec.CodecError as e:
        raise field_problem(422, [error_item(["body", *e.loc], e.msg)]) from None
    req = validate_request(endpoint, obj, settings.max_abs_value)
    check_request(req, spec, settings)
    return req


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
