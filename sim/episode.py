"""Episodes: a seeded reset, then one plan per phase of the task. Demonstrations are clean runs of a
given mode that must reach the mode's intended outcome; rollouts draw modes from the base policy."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim.env import Segment, TabletopEnv
from sim.policy import DEMO_NOISE, BasePolicy

# Independent seed streams, so an evaluation trial never replays a training episode's scene.
STREAMS = {"dataset": 0, "eval": 1, "render": 2}
DEMO_ATTEMPTS = 20


def episode_seeds(base: int, index: int, stream: str, attempt: int = 0):
    """(scene seed, policy rng, narration rng) of episode `index`: a function of (base, index) only, so a
    dataset is the same whatever the number of workers."""
    root = np.random.SeedSequence(base, spawn_key=(STREAMS[stream], index, attempt))
    scene, policy, words = root.spawn(3)
    return scene, np.random.default_rng(policy), np.random.default_rng(words)


@dataclass
class EpisodeRecord:
    index: int
    source: str  # "demo" | "rollout"
    modes: list[str]
    segments: list[Segment]
    narrations: list[str]
    canonical_narrations: list[str]

    @property
    def behavior(self) -> str:
        return "_".join(self.modes)

    def segment_meta(self) -> list[dict]:
        meta, start = [], 0
        for mode, seg, text, canonical in zip(self.modes, self.segments, self.narrations, self.canonical_narrations,
                                              strict=True):
            end = start + len(seg.actions)
            meta.append({"start": start, "end": end, "phase": seg.phase, "mode": mode, "outcome": seg.outcome,
                         "narration": text, "canonical_narration": canonical, "category": seg.category})
            start = end
        return meta


def run_episode(env: TabletopEnv, policy: BasePolicy, base: int, index: int, stream: str = "dataset",
                modes: list[str] | None = None, record: bool = True, attempt: int = 0) -> EpisodeRecord:
    """Reset to the episode's scene and run one plan per phase; modes fixed, or drawn from the policy."""
    task = env.task
    if modes is not None and len(modes) != len(task.phases):
        raise ValueError(f"modes: task {task.name!r} needs one mode per phase {list(task.phases)}, got {modes}")
    scene, rng, words = episode_seeds(base, index, stream, attempt)
    env.reset(scene)
    chosen, segments, narrations, canonical = [], [], [], []
    for i, phase in enumerate(task.phases):
        mode = modes[i] if modes else policy.draw_modes(phase, 1, rng)[0]
        seg = env.execute(task.plan(env, phase, mode, rng, policy.noise), phase, record=record)
        chosen.append(mode)
        segments.append(seg)
        narrations.append(task.narrate(phase, seg.outcome, words))
        canonical.append(task.narrate(phase, seg.outcome, None))
    return EpisodeRecord(index, "demo" if modes else "rollout", chosen, segments, narrations, canonical)


def run_demo(env: TabletopEnv, base: int, index: int, record: bool = True) -> EpisodeRecord:
    """Demonstration `index`: the paper's even split over the task's demo modes, retried on a fresh
    scene until every phase reaches the mode's intended outcome."""
    task = env.task
    modes = list(task.demo_modes[index % len(task.demo_modes)])
    policy = BasePolicy(task, noise=DEMO_NOISE)
    for attempt in range(DEMO_ATTEMPTS):
        ep = run_episode(env, policy, base, index, "dataset", modes, record, attempt)
        if all(seg.category == task.intended[seg.phase][m][0] for seg, m in zip(ep.segments, modes, strict=True)):
            return ep
    raise RuntimeError(f"demo {index}: mode {modes} missed its intended outcome {DEMO_ATTEMPTS} times")
