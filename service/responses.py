"""The answer documents of /steer, /narrate and /verify (and their zenoh queryables), built in one place
from the models.steering answers; schemas.SteerResponse, NarrateResponse and VerifyResponse document
their shape. Plain dicts, so that msgpack carries the arrays as binary. Also a decision's entry in the
decision log that the dashboard reads (/decisions)."""

from __future__ import annotations

import time

from models.steering import Candidate, Decision, Narrated, Verified

from . import episode
from .schemas import ReturnFlags
from .settings import Settings


def _candidate(c: Candidate, flags: ReturnFlags) -> dict:
    doc = {"members": c.members, "narration": c.narration, "score": c.score, "p_success": c.p_success, "ok": c.ok,
           "requirements": c.requirements, "violated": c.violated}
    if c.progress is not None:
        doc["progress"] = c.progress
    if flags.plans:
        doc["plan"] = c.plan
    if flags.latents:
        doc["latents"] = c.latents
    return doc


def body(result: Decision | Narrated | Verified, flags: ReturnFlags | None) -> dict:
    """The endpoint-specific part of an answer; `flags` are the request's `return` (steer, narrate)."""
    if isinstance(result, Decision):
        return {"chosen": result.chosen, "plan": result.plan,
                "candidates": [_candidate(c, flags) for c in result.candidates], "abstain": result.abstain,
                "threshold": result.threshold}
    if isinstance(result, Narrated):
        return {"narrations": result.narrations, **({"latents": result.latents} if flags.latents else {})}
    return {"results": [{"ok": v.ok, "p_success": v.p_success, "narration": v.narration,
                         "requirements": v.requirements, "violated": v.violated} for v in result.results],
            "threshold": result.threshold}


def document(request_id: str, result: Decision | Narrated | Verified, request, timings_ms: dict[str, float],
             batch_size: int, batch_candidates: int, bundle_id: str, settings: Settings) -> dict:
    doc = {"request_id": request_id, **body(result, getattr(request, "return_", None))}
    if getattr(request, "episode", None) is not None:
        doc["episode"] = episode.answered(request.episode, result, request.task, bundle_id, settings)
    return {**doc, "timings_ms": timings_ms, "batch": {"size": batch_size, "candidates": batch_candidates},
            "bundle": bundle_id}


def decision_record(job, result: Decision, timings_ms: dict[str, float]) -> dict:
    """A decision's entry in the decision log: what was asked, what was chosen, and why."""
    return {"time": time.time(), "request_id": job.request_id, "transport": job.transport,
            "task": job.request.task[:200], "chosen": result.chosen, "abstain": result.abstain,
            "candidates": [{"narration": c.narration, "score": c.score, "p_success": c.p_success,
                            "size": len(c.members), "violated": c.violated} for c in result.candidates],
            "requirements": result.candidates[0].requirements if result.candidates else [],
            "timings_ms": timings_ms}
