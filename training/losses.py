"""Training losses of the latent-aligned LM: the narrator's token cross-entropy, and the verifier's
choice and judge objectives read exactly where models.verifiers.local reads its answers."""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F

from models.lm_runtime import LatentLM
from models.narrator import ADAPTER as NARRATOR_ADAPTER
from models.narrator import Narrator
from models.verifiers.local import LocalVerifier


def _teacher_forced(lm: LatentLM, prompts, targets, latents=None, latent_starts=None):
    """Logits [B,S,V] and target-token mask for prompt ++ target sequences (left-padded)."""
    seqs = [p + t for p, t in zip(prompts, targets, strict=True)]
    embeds, mask, positions = lm.batch_inputs(seqs, 0, latents, latent_starts)
    logits = lm.model(inputs_embeds=embeds, attention_mask=mask, position_ids=positions).logits
    S = embeds.shape[1]
    labels = torch.full((len(seqs), S), -100, dtype=torch.long)
    for i, t in enumerate(targets):
        labels[i, S - len(t):] = torch.tensor(t)
    return logits, labels.to(lm.device)


def _last_logits(verifier: LocalVerifier, prompts) -> torch.Tensor:
    lm = verifier.lm
    with lm.adapter(verifier.adapter):
        embeds, mask, positions = lm.batch_inputs(prompts, 0, None, None)
        return lm.model(inputs_embeds=embeds, attention_mask=mask, position_ids=positions,
                        logits_to_keep=1).logits[:, -1].float()


def narration_loss(lm: LatentLM, latents: torch.Tensor, narrations: Sequence[str]) -> torch.Tensor:
    """Mean token cross-entropy of the narrations (and the end-of-turn token) given the latents."""
    ids, start = Narrator(lm).prompt()
    end = lm.stop_ids[-1]
    targets = [lm.encode(n.strip()) + [end] for n in narrations]
    with lm.adapter(NARRATOR_ADAPTER):
        logits, labels = _teacher_forced(lm, [ids] * len(narrations), targets, latents, [start] * len(narrations))
    return F.cross_entropy(logits[:, :-1].flatten(0, 1).float(), labels[:, 1:].flatten())


def choice_loss(verifier: LocalVerifier, items: Sequence[tuple[str, Sequence[str], Sequence[int]]]) -> torch.Tensor:
    """-log P(any correct label) with the label distribution renormalised over the K labels, as
    choose() reads it; items are (task, narrations, indices of acceptable candidates)."""
    logits = _last_logits(verifier, [verifier.choice_prompt(t, n) for t, n, _ in items])
    losses = []
    for row, (_, narrations, good) in zip(logits, items, strict=True):
        logp = row[verifier.choice_label_ids[:len(narrations)]].log_softmax(-1)
        losses.append(-logp[list(good)].logsumexp(-1))
    return torch.stack(losses).mean()


def judge_loss(verifier: LocalVerifier, items: Sequence[tuple[str, str, bool]]) -> torch.Tensor:
    logits = _last_logits(verifier, [verifier.judge_prompt(t, n) for t, n, _ in items])
    target = torch.tensor([0 if ok else 1 for _, _, ok in items], device=logits.device)
    return F.cross_entropy(logits[:, verifier.judge_label_ids], target)
