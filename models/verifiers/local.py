"""The bundle's own LM as verifier: its verifier LoRA adapter (models/verifiers KINDS "verifier"), the
narrator adapter ("narrator") or the bare backbone ("base"), asked in one of two ways:

- "mcq" (multiple choice): the option labels' log-likelihood at the answer position of one prompt
  listing all candidates, with position bias calibrated: "cyclic" asks each request in all K cyclic
  orders (K rows, one batch) and averages each candidate's label log-likelihood, which cancels any
  preference for a position exactly; "prior" asks once and subtracts the per-position prior measured
  on a corpus (measure_position_prior); "none" asks once.
- "judge": each candidate's judged log-odds of success (K rows, one batch), softmax-normalised; no
  position exists to be biased."""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import torch

from models.lm_runtime import LatentLM
from models.verifiers import (
    CALIBRATIONS,
    CHOICE_METHODS,
    LABELS,
    Items,
    Verifier,
    VerifierContext,
    VerifierSpec,
    VerifierSpecError,
    check_options,
    choice_from_judgement,
)

META_FILE = "forewarn_verifier.json"  # next to a train-verifier adapter: its prompts and position prior
PROMPT_KEYS = ("system", "choose", "choose_answer", "judge", "judge_answer")  # the prompts a verifier reads
# how a train-verifier adapter chooses unless told otherwise: the judgement is what its training targets most
TRAINED_CHOICE_METHOD = "judge"


def read_verifier_meta(adapter_dir: Path) -> dict:
    """The prompts a verifier adapter was trained with and its position prior (written next to it)."""
    path = Path(adapter_dir) / META_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{adapter_dir}: {META_FILE} missing (not a train-verifier adapter)")
    return json.loads(path.read_text())


def trained_spec(meta: dict, choice_method: str = TRAINED_CHOICE_METHOD) -> VerifierSpec:
    """The spec of a train-verifier adapter, from its read_verifier_meta()."""
    return VerifierSpec("verifier", choice_method, position_prior=meta["position_prior"])


class LocalVerifier(Verifier):
    def __init__(self, lm: LatentLM, spec: VerifierSpec):
        self.lm, self.spec = lm, spec
        self.adapter = spec.kind  # "verifier", "narrator" or "base"
        self.reads_backbone = self.adapter != "narrator"
        self.choice_label_ids = lm.answer_token_ids(lm.prompts["choose_answer"], LABELS)
        self.judge_label_ids = lm.answer_token_ids(lm.prompts["judge_answer"], ("Yes", "No"))

    # ---------------------------------------------------------------- prompts
    def choice_prompt(self, task: str, narrations: Sequence[str]) -> list[int]:
        lm = self.lm
        options = "\n".join(f"{LABELS[i]}. {n.strip()}" for i, n in enumerate(narrations))
        return lm.encode(lm.render(lm.prompts["choose"].format(task=task.strip(), options=options),
                                   lm.prompts["choose_answer"]))

    def judge_prompt(self, task: str, narration: str) -> list[int]:
        lm = self.lm
        return lm.encode(lm.render(lm.prompts["judge"].format(task=task.strip(), narration=narration.strip()),
                                   lm.prompts["judge_answer"]))

    # ---------------------------------------------------------------- choose and judge
    def choose_many(self, items: Items, calibrate: str | None = None, method: str | None = None) -> list[torch.Tensor]:
        """`calibrate` and `method` override the spec's calibration and choice_method."""
        method = method or self.spec.choice_method
        if method == "judge":
            return [choice_from_judgement(p) for p in self.judge_many(items)]
        if method != "mcq":
            raise ValueError(f"method: {method!r} is not one of {CHOICE_METHODS}")
        mode = calibrate or self.spec.calibration
        if mode not in CALIBRATIONS:
            raise ValueError(f"calibrate: {mode!r} is not one of {CALIBRATIONS}")
        prior = self.spec.position_prior
        seqs, owners = [], []
        for r, (task, narrations) in enumerate(items):
            check_options(task, narrations)
            K = len(narrations)
            if mode == "prior" and K > 1 and K not in prior:
                raise ValueError(f"calibrate: no position prior measured for K={K} (have {sorted(prior)}); "
                                 "use 'cyclic'")
            for shift in range(K if mode == "cyclic" else 1):
                order = [(j + shift) % K for j in range(K)]  # position j shows candidate order[j]
                seqs.append(self.choice_prompt(task, [narrations[o] for o in order]))
                owners.append((r, order))
        scores = [torch.zeros(len(n)) for _, n in items]
        counts = [0] * len(items)
        # rows grouped by K: label log-likelihoods are renormalised over the request's own K labels
        groups: dict[int, list[int]] = {}
        for row, (r, _) in enumerate(owners):
            groups.setdefault(len(items[r][1]), []).append(row)
        with self.lm.inference(self.adapter):
            for K, rows in groups.items():
                logp = self.lm.label_logprobs([seqs[i] for i in rows], self.choice_label_ids[:K])
                if mode == "prior" and K > 1:
                    logp = logp - torch.tensor(prior[K])
                for lp, row in zip(logp, rows, strict=True):
                    r, order = owners[row]
                    scores[r][order] += lp
                    counts[r] += 1
        return [(s / c).softmax(-1) for s, c in zip(scores, counts, strict=True)]

    def choose(self, task: str, narrations: Sequence[str], calibrate: str | None = None,
               method: str | None = None) -> torch.Tensor:
        return self.choose_many([(task, narrations)], calibrate, method)[0]

    @property
    def choice_from_judge(self) -> bool:
        return self.spec.choice_method == "judge"

    def judge_many(self, items: Items) -> list[torch.Tensor]:
        seqs, sizes = [], []
        for task, narrations in items:
            check_options(task, narrations)
            seqs += [self.judge_prompt(task, n) for n in narrations]
            sizes.append(len(narrations))
        with self.lm.inference(self.adapter):
            p_yes = self.lm.label_logprobs(seqs, self.judge_label_ids)[:, 0].exp()
        return list(p_yes.split(sizes))

    def measure_position_prior(self, items: Items) -> dict[int, list[float]]:
        """Mean label log-likelihood per position, per K, over items whose right answers sit at
        random positions: what the model prefers by position alone. Kept for "prior" calibration."""
        sums: dict[int, torch.Tensor] = {}
        counts: dict[int, int] = {}
        seqs = [(len(n), self.choice_prompt(t, n)) for t, n in items]
        with self.lm.inference(self.adapter):
            for K in sorted({k for k, _ in seqs if k > 1}):
                rows = [s for k, s in seqs if k == K]
                sums[K] = self.lm.label_logprobs(rows, self.choice_label_ids[:K]).sum(0)
                counts[K] = len(rows)
        prior = {K: (sums[K] / counts[K] - (sums[K] / counts[K]).mean()).tolist() for K in sums}
        self.spec = replace(self.spec, position_prior=prior)
        return prior


def build(spec: VerifierSpec, context: VerifierContext) -> LocalVerifier:
    if spec.kind == "verifier":
        rel = context.manifest["lm"].get("verifier_adapter")
        if not rel:
            raise VerifierSpecError(f"{context.bundle_dir}: verifier.kind is 'verifier' but the bundle has no "
                                    "verifier adapter")
        context.lm.load_adapter(context.bundle_dir / rel, "verifier")
    return LocalVerifier(context.lm, spec)
