"""Verifiers: given a task description and candidate narrations, which candidate fulfils the task
(choose) and how likely each one does (judge).

A bundle's "verifier" entry in bundle.json is a VerifierSpec; its `kind` selects the implementation
through KINDS. A new kind is one module with a `build(spec, context) -> Verifier` function and one
entry in KINDS (imported only when a bundle selects it)."""

from __future__ import annotations

import importlib
import string
from collections.abc import Mapping, Sequence
from dataclasses import MISSING, dataclass, field, fields
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

if TYPE_CHECKING:  # annotations only: this module is imported without torch (service settings)
    import torch

    from models.lm_runtime import LatentLM

LABELS = string.ascii_uppercase  # option labels of a multiple-choice prompt
MAX_OPTIONS = len(LABELS)  # the most candidates one choice or judge call takes
CALIBRATIONS = ("cyclic", "prior", "none")  # how multiple-choice choose() removes position bias
CHOICE_METHODS = ("mcq", "judge")  # choose() by option-label likelihood, or by per-candidate judgement

# kind -> "module:function" that builds it from (VerifierSpec, VerifierContext)
KINDS: dict[str, str] = {
    "verifier": "models.verifiers.local:build",  # the bundle's verifier LoRA adapter
    "narrator": "models.verifiers.local:build",  # the narrator adapter answers the verifier prompts too
    "base": "models.verifiers.local:build",  # the bare backbone, zero-shot
    "openai": "models.verifiers.chat:build",  # an OpenAI-compatible chat-completions endpoint
    "cross_encoder": "models.verifiers.cross_encoder:build",  # a fine-tuned sentence-encoder cross-encoder
}

Items = Sequence[tuple[str, Sequence[str]]]  # (task, candidate narrations) per request


class VerifierError(RuntimeError):
    """The verifier failed or answered something unusable (e.g. an external endpoint)."""


class VerifierSpecError(ValueError):
    """A verifier spec that cannot be built; the message names the field."""


def check_options(task: str, narrations: Sequence[str]) -> None:
    if not isinstance(task, str) or not task.strip():
        raise ValueError("task: must be a non-empty string")
    if not 1 <= len(narrations) <= MAX_OPTIONS:
        raise ValueError(f"narrations: need 1..{MAX_OPTIONS} candidates, got {len(narrations)}")


@dataclass(frozen=True)
class VerifierSpec:
    """bundle.json's "verifier" object. A field the JSON leaves out has the default here; keys this
    class does not know are kept in `options` for the kind that reads them."""

    kind: str
    choice_method: str = "mcq"
    calibration: str = "cyclic"
    position_prior: dict[int, list[float]] = field(default_factory=dict)  # per K, measured for "prior"
    base_url: str | None = None  # kind "openai"
    model: str | None = None
    api_key_env: str | None = None  # the environment variable holding the endpoint's key
    timeout_s: float = 30.0
    options: dict = field(default_factory=dict)

    def __post_init__(self):
        # JSON object keys are strings
        object.__setattr__(self, "position_prior", {int(k): list(v) for k, v in self.position_prior.items()})

    @classmethod
    def from_json(cls, d: Mapping) -> VerifierSpec:
        known = {f.name for f in fields(cls)} - {"options"}
        return cls(**{k: v for k, v in d.items() if k in known},
                   options={k: v for k, v in d.items() if k not in known})

    def to_json(self) -> dict:
        """The JSON object, leaving out fields at their defaults."""
        out = {"kind": self.kind}
        for f in fields(self):
            value, default = getattr(self, f.name), f.default
            if f.default_factory is not MISSING:
                default = f.default_factory()
            if f.name not in ("kind", "options") and value != default:
                out[f.name] = {str(k): v for k, v in value.items()} if f.name == "position_prior" else value
        return {**out, **self.options}

    def overridden(self, override: Mapping | None) -> VerifierSpec:
        """This spec with `override` applied: an override of the same kind keeps the measured settings
        it does not name; one of another kind replaces the spec."""
        if not override:
            return self
        same = override.get("kind") == self.kind
        return VerifierSpec.from_json({**self.to_json(), **override} if same else override)

    def calibration_for(self, ks: Sequence[int], override: str | None = None) -> str:
        """The choice calibration for requests of these candidate counts: `override`, else the spec's;
        'prior' falls back to 'cyclic' when no prior was measured for one of the counts."""
        mode = override or self.calibration
        if mode == "prior" and any(k > 1 and k not in self.position_prior for k in ks):
            return "cyclic"
        return mode


@dataclass(frozen=True)
class VerifierContext:
    """What a verifier may use of the bundle it is built for."""

    lm: LatentLM  # the bundle's LM (backbone, tokenizer, prompts, adapters)
    bundle_dir: Path
    manifest: dict


@dataclass(frozen=True)
class Checked:
    """A verifier's check of one (task, narrations) item: `requirements` it checked, in the task's own
    words (the task whole, or one clause each); per narration its p_success and the requirement judged
    violated (None when p_success reaches the threshold the check was asked for)."""

    requirements: tuple[str, ...]
    p_success: torch.Tensor
    violated: list[str | None]


def choice_from_judgement(p_success: torch.Tensor) -> torch.Tensor:
    """The choice distribution of a verifier that chooses by judging each candidate: softmax of the
    log-odds of judge() output."""
    return p_success.clamp(1e-6, 1 - 1e-6).logit().softmax(-1)


class Verifier(Protocol):
    # True when it runs the bundle's backbone without the narrator merged in (then merging is refused)
    reads_backbone: bool = False
    # True when choose() is choice_from_judgement(judge()): a caller that judged need not choose again
    choice_from_judge: bool = False

    def choose_many(self, items: Items, calibrate: str | None = None) -> list[torch.Tensor]:
        """Per (task, narrations): probabilities over the candidates. `calibrate` overrides the
        position-bias calibration of verifiers that list the candidates in one prompt."""

    def judge_many(self, items: Items) -> list[torch.Tensor]:
        """Per (task, narrations): p_success of each narration under the task."""

    def check_many(self, items: Items, threshold: float = 0.5) -> list[Checked]:
        """Per (task, narrations): the requirements checked, p_success and what a narration below
        `threshold` violates. A verifier that reads the task whole checks one requirement, the task."""
        return [Checked((task.strip(),), p, [task.strip() if float(x) < threshold else None for x in p])
                for (task, _), p in zip(items, self.judge_many(items), strict=True)]

    def choose(self, task: str, narrations: Sequence[str], calibrate: str | None = None) -> torch.Tensor:
        return self.choose_many([(task, narrations)], calibrate)[0]

    def judge(self, task: str, narrations: Sequence[str]) -> torch.Tensor:
        return self.judge_many([(task, narrations)])[0]


def build_verifier(spec: VerifierSpec, context: VerifierContext) -> Verifier:
    target = KINDS.get(spec.kind)
    if target is None:
        raise VerifierSpecError(f"verifier.kind: {spec.kind!r} is not one of {list(KINDS)}")
    module, _, name = target.partition(":")
    return getattr(importlib.import_module(module), name)(spec, context)
