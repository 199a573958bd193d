"""Upstream policies and observations of the openpi tests: openpi BasePolicy subclasses served by the
real openpi-server."""

from __future__ import annotations

import numpy as np
from openpi_client.base_policy import BasePolicy


class Recording(BasePolicy):
    """An upstream policy that keeps every answer it gave, to compare with what the robot got."""

    def __init__(self, policy: BasePolicy):
        self.policy, self.answers, self.observations = policy, [], []

    def infer(self, obs: dict) -> dict:
        self.observations.append(obs)
        answer = self.policy.infer(obs)
        self.answers.append({k: np.copy(v) if isinstance(v, np.ndarray) else v for k, v in answer.items()})
        return answer


class Chunks(BasePolicy):
    """A policy of fixed-shape smooth random chunks (a robot's VLA, for shapes and errors)."""

    def __init__(self, horizon: int = 64, dim: int = 8, seed: int = 0, error: str | None = None):
        self.horizon, self.dim, self.error = horizon, dim, error
        self.rng = np.random.default_rng(seed)

    def infer(self, obs: dict) -> dict:
        if self.error:
            raise ValueError(self.error)
        t = np.linspace(0, 1, self.horizon)[:, None]
        start, end = self.rng.uniform(-0.5, 0.5, (2, self.dim))
        return {"actions": (start + (end - start) * t).astype(np.float32), "state_hint": self.rng.uniform()}


def libero_observation(rng, size=64, prompt="pick up the cup by its handle") -> dict:
    return {"observation/image": rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
            "observation/wrist_image": rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
            "observation/state": rng.uniform(-0.5, 0.5, 8).astype(np.float32), "prompt": prompt}
