"""The steering method's knobs and defaults, importable without torch (the service's settings and
command line are generated from them)."""

from __future__ import annotations

from dataclasses import dataclass

DEFAULT_K = 6  # modes per steer decision unless the caller asks for another K
STAGES = ("aggregate", "world_model", "narrate", "verify")  # the model stages, timed per query


@dataclass(frozen=True)
class SteerOptions:
    abstain_threshold: float = 0.5  # a candidate is acceptable when its p_success reaches this
    aggregation_seed: int = 0
    representative: str = "medoid"  # a mode's plan: its cluster's medoid, or the members' "mean"
    narration_tokens: int = 32  # the longest narration, in tokens
    calibration: str | None = None  # the choice calibration; None: the bundle verifier's
    chunk: int = 128  # most plans per world-model and narrator forward
    # choose by the readout's outcome distribution (models.steering) where the narrator has a readout
    weigh_outcomes: bool = True


DEFAULT_OPTIONS = SteerOptions()
