"""The episode a /steer request may carry: the steps the robot executed so far under one task, as earlier
answers chose them. The service keeps no memory of episodes: each answer returns the episode with its
chosen step appended and signed (HMAC-SHA256 with the service's episode key, over the task, the bundle
and the steps), the client sends it with its next request, and any replica that holds the same key
continues it. An episode that was altered, forged, or started under another task or bundle is refused
(422 naming the field), never silently reinterpreted."""

from __future__ import annotations

import hashlib
import hmac
import json

from .errors import error_item
from .schemas import Episode, is_blank
from .settings import Settings


def signature(key: bytes, task: str, bundle_id: str, steps: list[dict]) -> str:
    """The hex HMAC of an episode: the task and bundle it runs under and its steps, in one canonical
    JSON text (sorted keys, no spaces), so that the same episode signs the same on every replica."""
    payload = json.dumps({"task": task, "bundle": bundle_id, "steps": steps}, sort_keys=True,
                         separators=(",", ":"), ensure_ascii=False, allow_nan=False)
    return hmac.new(key, payload.encode("utf-8"), hashlib.sha256).hexdigest()


def context(episode: Episode | None) -> tuple[list[str] | None, float]:
    """What the choice reads of an episode: its steps' narrations (None without an episode) and the
    progress its last step reached (0 for a new episode, or a bundle without a progress table)."""
    if episode is None:
        return None, 0.0
    last = episode.steps[-1].progress if episode.steps else None
    return [s.narration for s in episode.steps], last or 0.0


def steps_of(episode: Episode) -> list[dict]:
    return [step.model_dump(exclude_none=True) for step in episode.steps]


def episode_errors(episode: Episode, task: str, bundle_id: str, settings: Settings) -> list[dict]:
    """422 items for an episode over the limits, with blank or overlong narrations, unsigned, or whose
    signature is not this service's for this task and bundle."""
    loc = ["body", "episode"]
    if len(episode.steps) > settings.max_episode_steps:
        return [error_item([*loc, "steps"], f"{len(episode.steps)} steps, the limit is "
                                            f"{settings.max_episode_steps}")]
    errors = [error_item([*loc, "steps", i, "narration"], msg) for i, step in enumerate(episode.steps)
              for msg in (["must not be blank"] if is_blank(step.narration) else [])
              + ([f"{len(step.narration)} characters, the limit is {settings.max_task_chars}"]
                 if len(step.narration) > settings.max_task_chars else [])]
    if errors:
        return errors
    if not episode.steps:  # a new episode: nothing to vouch for
        return []
    if episode.signature is None:
        return [error_item([*loc, "signature"], "required once the episode has steps: send the episode of the "
                                                "last answer as it came")]
    expected = signature(settings.episode_signing_key(), task, bundle_id, steps_of(episode))
    if not hmac.compare_digest(expected, episode.signature):
        return [error_item([*loc, "signature"], "does not match: the episode was altered, was started under "
                                                "another task or bundle, or was signed with another episode key "
                                                "(start a new episode)")]
    return []


def advance(episode: Episode, step: dict | None, task: str, bundle_id: str, settings: Settings) -> dict:
    """The answer's episode: the request's with `step` (the chosen candidate's narration and progress;
    None when the service abstained) appended, the oldest steps dropped beyond the limit, signed."""
    steps = steps_of(episode) + ([step] if step is not None else [])
    steps = steps[-settings.max_episode_steps:]
    return {"steps": steps,
            "signature": signature(settings.episode_signing_key(), task, bundle_id, steps) if steps else None}


def answered(episode: Episode, decision, task: str, bundle_id: str, settings: Settings) -> dict:
    """The episode a steer answer returns: the chosen candidate's narration appended, nothing when the
    decision abstained (the robot does not execute it)."""
    chosen = decision.candidates[decision.chosen]
    step = None if decision.abstain else {"narration": step_narration(chosen.narration, settings), **(
        {"progress": round(chosen.progress, 4)} if chosen.progress is not None else {})}
    return advance(episode, step, task, bundle_id, settings)


UNNARRATED = "(no narration)"


def step_narration(narration: str, settings: Settings) -> str:
    """The narration a step keeps: one the next request may send back (episode_errors refuses blank ones
    and ones over max_task_chars), so a narrator's long or empty text never breaks the episode."""
    text = narration.strip()[:settings.max_task_chars].strip()
    return text if not is_blank(text) else UNNARRATED[:settings.max_task_chars]
