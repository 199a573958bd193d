"""The /info document (and the zenoh `info` queryable): what a client must know to build requests."""

from __future__ import annotations

import os
import platform

from . import API_VERSION, __version__
from .settings import Settings


def _version(dist: str) -> str | None:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(dist)
    except PackageNotFoundError:
        return None


def service_info(engine, settings: Settings, bridge=None) -> dict:
    spec = engine.spec
    m = spec.manifest
    lm = m.get("lm", {})
    wm = engine.pipeline.bundle.world_model
    return {
        "api_version": API_VERSION,
        "service_version": __version__,
        "server_id": settings.server_id,
        "bundle": {"id": spec.bundle_id, "name": m.get("name"), "created": m.get("created"),
                   "format_version": m.get("format_version")},
        "observation": {**spec.observation_spec(),
                        "proprio_normalization": m.get("observation", {}).get("proprio_normalization")},
        "action": {"dim": spec.action_dim, "horizon": spec.horizon,
                   "normalization": m.get("action", {}).get("normalization")},
        "k": settings.default_k,
        "latent": {"dim": spec.latent_dim, "stoch": wm.cfg.stoch_flat, "deter": wm.cfg.deter,
                   "n_states": spec.n_latents},
        "lm": {"backbone": lm.get("backbone"), "hidden_size": lm.get("hidden_size"),
               "dtype": str(engine.pipeline.bundle.lm.dtype).removeprefix("torch."),
               "narrator_merged": engine.pipeline.bundle.lm.merged,
               "verifier": m.get("verifier", {}).get("kind"),
               "choice_calibration": engine.pipeline.calibration([settings.default_k])},
        "abstain_threshold": settings.abstain_threshold,
        "limits": settings.limits(),
        "batching": {"window_ms": settings.batch_window_ms, "max_batch": settings.max_batch,
                     "max_batch_candidates": settings.max_batch_candidates, "queue_size": settings.queue_size},
        "encodings": ["application/json", "application/msgpack"],
        "auth": "bearer" if settings.api_key is not None else "none",
        "zenoh": bridge.status() if bridge is not None else None,
        "device": str(engine.pipeline.device),
        "torch_threads": settings.cpu_threads(),
        "nice": os.getpriority(os.PRIO_PROCESS, 0),  # this thread's: `forewarn serve --cpu-priority` sets all
        "versions": {"python": platform.python_version(), "torch": _version("torch"),
                     "transformers": _version("transformers"), "forewarn": _version("forewarn") or __version__},
    }
