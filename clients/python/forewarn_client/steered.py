"""SteeredPolicy: put FOREWARN steering into a control loop in two lines.

    steered = SteeredPolicy(policy, "pick up the cup by the handle", Client("http://server:8000", timeout_s=2))
    plan = steered(observation)          # [T, A]: the plan to execute

`policy(observation)` samples N candidate plans [N, T, A] (a diffusion policy, a VLA); the wrapper sends
them to /steer (HTTP or zenoh, whatever the Client speaks) and returns the plan the service chose. When
the service cannot be reached, answers an error or abstains (no candidate fits the task), the robot
still gets a plan: the policy's own choice (`fallback`, by default its first sample), and the reason is
logged and kept in `last`. The episode so far travels with each request (`reset()` starts a new one).
Camera frames of another size are squared with `square` (image_size=...),
as `forewarn bundle build` squared the dataset's."""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from .client import Client, ServerError, TransportError

log = logging.getLogger("forewarn_client.steered")


def square(rgb: np.ndarray, size: int) -> np.ndarray:
    """A camera frame [H, W, 3] as the model sees it: centre-cropped to a square and area-resized to
    [size, size, 3] uint8. `forewarn bundle build` prepares a dataset's frames with this same function."""
    h, w = rgb.shape[:2]
    s = min(h, w)
    top, left = (h - s) // 2, (w - s) // 2
    # output pixel i averages the input pixels it covers, [i * s / size, (i + 1) * s / size)
    edges = np.arange(size + 1) * s / size
    pixels = np.arange(s)[None, :]
    weights = np.clip(np.minimum(edges[1:, None], pixels + 1) - np.maximum(edges[:-1, None], pixels), 0, None)
    weights /= weights.sum(1, keepdims=True)
    weights = weights.astype(np.float32)
    crop = np.asarray(rgb[top:top + s, left:left + s], dtype=np.float32)
    rows = (weights @ crop.reshape(s, -1)).reshape(size, s, 3)  # two matrix products, not one 5-index sum
    out = (rows.transpose(0, 2, 1) @ weights.T).transpose(0, 2, 1)
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def first_plan(plans: np.ndarray, observation: dict) -> np.ndarray:
    """The policy's own choice when steering is unavailable: its first sample."""
    return plans[0]


@dataclass
class Decision:
    plan: np.ndarray  # [T, A]
    source: str  # "service" or "fallback"
    reason: str = ""  # why the fallback was taken
    reply: dict = field(default_factory=dict)  # the /steer answer, when there was one


def abstain_reason(reply: dict) -> str:
    """Why the service abstained, with the requirement its best candidate was judged to violate (servers
    that do not say which give the reason alone)."""
    chosen = reply["candidates"][reply["chosen"]] if reply.get("candidates") else {}
    violated = chosen.get("violated")
    return "service abstained: no candidate fits the task" + (f" (best candidate violates: {violated!r})"
                                                               if violated else "")


def episode_refused(error: ServerError) -> str | None:
    """The reason a 422 gives for the request's episode, or None when the episode is not what it refuses."""
    if error.status != 422:
        return None
    return next((e.get("msg", "") for e in error.errors if list(e.get("loc", []))[:2] == ["body", "episode"]), None)


class SteeredPolicy:
    """`image_size`: square the observation's camera frames (`square`) before sending them, for cameras
    that are not already at the bundle's image size (GET /info: observation.image_shape).

    The episode travels with every request (`episode`): the service returns it with the chosen step
    appended, and it is kept only when that plan is the one executed (a fallback plan is not the
    service's to narrate). `reset()` starts a new episode, as at the start of each robot episode. An
    episode the service refuses (a replica with another episode key, another bundle) is started anew
    once; a server that predates episodes is asked without one."""

    def __init__(self, policy: Callable[[dict], np.ndarray], task: str, client: Client, *, k: int | None = None,
                 deadline_ms: float | None = None, image_size: int | None = None,
                 fallback: Callable[[np.ndarray, dict], np.ndarray] = first_plan, episodes: bool = True):
        self.policy, self.task, self.client = policy, task, client
        self.k, self.deadline_ms, self.image_size, self.fallback = k, deadline_ms, image_size, fallback
        self.last: Decision | None = None
        self.counts = {"service": 0, "fallback": 0}
        self.episode: dict | None = {} if episodes else None

    def reset(self) -> None:
        """A new robot episode: the next request starts a new steering episode."""
        if self.episode is not None:
            self.episode = {}

    def _steer(self, observation: dict, plans: np.ndarray) -> dict:
        try:
            return self.client.steer(self.task, observation, plans, k=self.k, deadline_ms=self.deadline_ms,
                                     episode=self.episode)
        except ServerError as e:
            reason = episode_refused(e) if self.episode is not None else None
            if reason is None:
                raise
            if "extra inputs" in reason.lower():
                log.warning("the service does not take episodes; steering each chunk on its own")
                self.episode = None
            else:
                log.warning("the service refused the episode (%s); starting a new one", reason)
                self.episode = {}
            return self.client.steer(self.task, observation, plans, k=self.k, deadline_ms=self.deadline_ms,
                                     episode=self.episode)

    def __call__(self, observation: dict) -> np.ndarray:
        plans = np.asarray(self.policy(observation), dtype=np.float32)
        if plans.ndim != 3:
            raise ValueError(f"policy: expected plans [N, T, A], got shape {list(plans.shape)}")
        sent = observation
        if self.image_size:
            sent = {**observation, "images": {c: square(np.asarray(img), self.image_size)
                                              for c, img in observation["images"].items()}}
        try:
            reply = self._steer(sent, plans)
        except (TransportError, ServerError) as e:
            return self._fall_back(plans, observation, f"service unavailable: {e}")
        if reply.get("abstain"):
            return self._fall_back(plans, observation, abstain_reason(reply), reply)
        if self.episode is not None:
            self.episode = reply.get("episode", self.episode)
        return self._decide(Decision(np.asarray(reply["plan"], dtype=np.float32), "service", reply=reply))

    def _fall_back(self, plans: np.ndarray, observation: dict, reason: str, reply: dict | None = None) -> np.ndarray:
        log.warning("steering fallback (policy-chosen plan): %s", reason)
        return self._decide(Decision(np.asarray(self.fallback(plans, observation), np.float32), "fallback", reason,
                                     reply or {}))

    def _decide(self, decision: Decision) -> np.ndarray:
        self.last = decision
        self.counts[decision.source] += 1
        return decision.plan
