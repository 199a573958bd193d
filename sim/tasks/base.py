"""What a task provides to the environment, the base policy, the outcome reader and the specs."""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np

from sim.outcome import FieldSpec
from sim.scene import SceneVariation


class Task(ABC):
    name: str
    phases: tuple[str, ...]  # one plan of T=64 steps per phase
    modes: dict[str, tuple[str, ...]]  # phase -> behaviour modes of the scripted policy
    default_weights: dict[str, dict[str, float]]  # phase -> mode -> base-policy mixture weight
    # phase -> mode -> outcome categories the mode aims for; the first is its clean outcome (demos need it)
    intended: dict[str, dict[str, tuple[str, ...]]]
    demo_modes: tuple[tuple[str, ...], ...]  # mode per phase of each demonstration kind (paper's split)
    fields: dict[str, FieldSpec]  # every outcome field (later phases carry earlier phases' fields)

    def __init__(self, variation: SceneVariation | None = None):
        self.variation = variation or SceneVariation()

    @abstractmethod
    def mjcf(self) -> str:
        """The whole scene as an MJCF string."""

    @abstractmethod
    def reset(self, env, rng: np.random.Generator) -> None:
        """Place the objects at a random pose (data is already reset; mj_forward runs afterwards)."""

    @abstractmethod
    def plan(self, env, phase: str, mode: str, rng: np.random.Generator, noise: float) -> np.ndarray:
        """A float32 [64, 8] plan of the given mode from the current state; noise scales the variation."""

    @abstractmethod
    def tracker(self, env, phase: str):
        """A fresh object with `update(env)`, called after every control step of a plan."""

    @abstractmethod
    def outcome(self, env, phase: str, tracker) -> dict:
        """Structured outcome fields after the phase's plan ran (earlier phases' fields included)."""

    @abstractmethod
    def category(self, phase: str, outcome: dict) -> str:
        """The outcome category label of a phase, e.g. "handle_lift"."""

    @abstractmethod
    def narrate(self, phase: str, outcome: dict, rng: np.random.Generator | None) -> str:
        """A ground-truth narration in fine-grained words; one of several phrasings (the canonical one
        when rng is None)."""
