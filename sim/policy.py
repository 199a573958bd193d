"""The scripted base policy: N plans from one state, each from a mode drawn from the mixture and varied
by per-sample noise (waypoints, timing, approach), so a batch is multimodal like a diffusion policy's."""

from __future__ import annotations

import numpy as np

from sim.tasks.base import Task

DEMO_NOISE = 0.3  # demonstrations are cleaner executions of the same modes


def parse_weights(text: str | None, task: Task) -> dict[str, dict[str, float]]:
    """"handle=0.3,rim=0.5,knock=0.2" -> per-phase normalised weights; phases not named keep defaults.
    Mode names are unique within a task, so each names its phase."""
    weights = {phase: dict(w) for phase, w in task.default_weights.items()}
    if not text:
        return weights
    phase_of = {mode: phase for phase, modes in task.modes.items() for mode in modes}
    given: dict[str, dict[str, float]] = {}
    for item in text.split(","):
        mode, sep, raw = item.strip().partition("=")
        if not sep or mode not in phase_of:
            raise ValueError(f"mode_weights: {item!r} is not MODE=WEIGHT with MODE in {sorted(phase_of)}")
        try:
            value = float(raw)
        except ValueError:
            raise ValueError(f"mode_weights: weight of {mode!r} is not a number: {raw!r}") from None
        if not value >= 0 or value == float("inf"):
            raise ValueError(f"mode_weights: weight of {mode!r} must be finite and >= 0, got {raw}")
        given.setdefault(phase_of[mode], {})[mode] = value
    for phase, w in given.items():
        if sum(w.values()) <= 0:
            raise ValueError(f"mode_weights: the weights of phase {phase!r} sum to zero")
        weights[phase] = {mode: w.get(mode, 0.0) for mode in task.modes[phase]}
    return weights


class BasePolicy:
    def __init__(self, task: Task, weights: dict[str, dict[str, float]] | None = None, noise: float = 1.0):
        self.task, self.noise = task, noise
        self.weights = weights or task.default_weights
        for phase in task.phases:
            unknown = set(self.weights[phase]) - set(task.modes[phase])
            if unknown:
                raise ValueError(f"mode_weights: unknown modes {sorted(unknown)} for phase {phase!r}")

    def draw_modes(self, phase: str, n: int, rng: np.random.Generator) -> list[str]:
        modes = list(self.weights[phase])
        p = np.array([self.weights[phase][m] for m in modes], float)
        return [modes[i] for i in rng.choice(len(modes), size=n, p=p / p.sum())]

    def sample(self, env, phase: str, n: int, rng: np.random.Generator) -> tuple[np.ndarray, list[str]]:
        """n plans [n, 64, 8] from the current state, and the mode each came from."""
        modes = self.draw_modes(phase, n, rng)
        plans = np.stack([self.task.plan(env, phase, mode, rng, self.noise) for mode in modes])
        return plans, modes
