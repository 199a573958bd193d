"""SteeredPolicy: put FOREWARN steering into a control loop in two lines.

    steered = SteeredPolicy(policy, "pick up the cup by the handle", Client("http://server:8000", timeout_s=2))
    plan = steered(observation)          # [T, A]: the plan to execute

`policy(observation)` samples N candidate plans [N, T, A] (a diffusion policy, a VLA); the wrapper sends
them to /steer (HTTP or zenoh, whatever the Client speaks) and returns the plan the service chose. When
the service cannot be reached, answers an error or abstains (no candidate fits the task), the robot
still gets a plan: the policy's own choice (`fallback`, by default its first sample), and the reason is
logged and kept in `last`."""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from .client import Client, ServerError, TransportError

log = logging.getLogger("forewarn_client.steered")


def first_plan(plans: np.ndarray, observation: dict) -> np.ndarray:
    """The policy's own choice when steering is unavailable: its first sample."""
    return plans[0]


@dataclass
class Decision:
    plan: np.ndarray  # [T, A]
    source: str  # "service" or "fallback"
    reason: str = ""  # why the fallback was taken
    reply: dict = field(default_factory=dict)  # the /steer answer, when there was one


class SteeredPolicy:
    def __init__(self, policy: Callable[[dict], np.ndarray], task: str, client: Client, *, k: int | None = None,
                 deadline_ms: float | None = None,
                 fallback: Callable[[np.ndarray, dict], np.ndarray] = first_plan):
        self.policy, self.task, self.client = policy, task, client
        self.k, self.deadline_ms, self.fallback = k, deadline_ms, fallback
        self.last: Decision | None = None
        self.counts = {"service": 0, "fallback": 0}

    def __call__(self, observation: dict) -> np.ndarray:
        plans = np.asarray(self.policy(observation), dtype=np.float32)
        if plans.ndim != 3:
            raise ValueError(f"policy: expected plans [N, T, A], got shape {list(plans.shape)}")
        try:
            reply = self.client.steer(self.task, observation, plans, k=self.k, deadline_ms=self.deadline_ms)
        except (TransportError, ServerError) as e:
            return self._fall_back(plans, observation, f"service unavailable: {e}")
        if reply.get("abstain"):
            return self._fall_back(plans, observation, "service abstained: no candidate fits the task", reply)
        return self._decide(Decision(np.asarray(reply["plan"], dtype=np.float32), "service", reply=reply))

    def _fall_back(self, plans: np.ndarray, observation: dict, reason: str, reply: dict | None = None) -> np.ndarray:
        log.warning("steering fallback (policy-chosen plan): %s", reason)
        return self._decide(Decision(np.asarray(self.fallback(plans, observation), np.float32), "fallback", reason,
                                     reply or {}))

    def _decide(self, decision: Decision) -> np.ndarray:
        self.last = decision
        self.counts[decision.source] += 1
        return decision.plan
