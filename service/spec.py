"""What the loaded bundle expects of a request (cameras, image size, proprio and action dims, plan
horizon), and the checks of a validated request against it and against the service limits."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from forewarn_wire import codec

from .episode import episode_errors
from .errors import error_item, field_problem
from .request_schema import is_blank
from .schemas import NarrateRequest, SteerRequest, VerifyRequest, validate_request
from .settings import Settings


@dataclass(frozen=True)
class ModelSpec:
    bundle_id: str
    cameras: tuple[str, ...]
    image_size: int
    proprio_dim: int
    action_dim: int
    horizon: int
    n_latents: int
    latent_dim: int
    manifest: dict = field(default_factory=dict, compare=False, repr=False)

    @classmethod
    def from_bundle(cls, bundle) -> ModelSpec:
        wm, cfg, m = bundle.world_model, bundle.world_model.cfg, bundle.manifest
        return cls(bundle_id=bundle.bundle_id, cameras=tuple(cfg.cameras), image_size=int(cfg.image_size),
                   proprio_dim=int(cfg.proprio_dim), action_dim=int(cfg.action_dim),
                   horizon=int(m["action"]["horizon"]), n_latents=int(bundle.lm.n_latents),
                   latent_dim=int(wm.latent_dim), manifest=m)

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
    proprio = getattr(obs, "proprio", None)
    for loc, values in ((["body", "plans"], plans), (["body", "observation", "proprio"], proprio)):
        beyond = np.argwhere(np.abs(values) > settings.max_abs_value) if values is not None else ()
        if len(beyond):
            errors.append(error_item(loc, f"values must lie within +-{settings.max_abs_value:g}, first beyond at "
                                          f"index {[int(i) for i in beyond[0]]}"))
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
    req = validate_request(endpoint, obj)
    check_request(req, spec, settings)
    return req
