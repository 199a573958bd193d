"""What a closed-loop chooser is: given the N plans the base policy sampled at the current state, the
plan to execute (sim.closed_loop has the base, oracle and service choosers)."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import numpy as np

from sim.spec import TaskSpec


@dataclass
class Choice:
    plan: np.ndarray  # [T, 8] to execute
    index: int | None  # into the sampled plans, when the plan is one of them
    info: dict = field(default_factory=dict)


class Chooser(ABC):
    name: str

    @abstractmethod
    def choose(self, env, phase: str, plans: np.ndarray, spec: TaskSpec, rng: np.random.Generator) -> Choice:
        """Which plan to execute, given the N sampled plans at the current state."""

    def close(self) -> None:  # noqa: B027 - an optional hook: only a service client holds connections
        """Release connections (a service client's zenoh session keeps the process alive otherwise)."""
