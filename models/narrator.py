"""The narrator: imagined latents -> what the robot would do, in words (the narrator LoRA adapter and
the projector of a bundle's LatentLM)."""

from __future__ import annotations

import torch

from models.lm_runtime import LATENT_MARK, LatentLM

ADAPTER = "narrator"


class Narrator:
    def __init__(self, lm: LatentLM):
        self.lm = lm
        self._outcomes: dict[int, list[str]] = {}  # max_new_tokens -> one narration per readout class

    def prompt(self) -> tuple[list[int], int]:
        """Token ids of the narration prompt with n_latents placeholders, and where they start."""
        lm = self.lm
        before, after = lm.render(lm.prompts["narrate"]).split(LATENT_MARK)
        head = lm.encode(before)
        return head + [lm.pad_id] * lm.n_latents + lm.encode(after), len(head)

    def narrate(self, latents: torch.Tensor, max_new_tokens: int = 32) -> list[str]:
        """latents [M, n_latents, D] -> M narrations (greedy, batched)."""
        ids, start = self.prompt()
        M = latents.shape[0]
        with self.lm.inference(ADAPTER):
            return self.lm.greedy([ids] * M, latents, [start] * M, max_new_tokens)

    def outcome_narrations(self, max_new_tokens: int = 32) -> list[str]:
        """One narration per outcome class of the projector's readout, narrated from the class alone
        (LatentProjector.outcome_tokens); [] for a projector without a readout. Decoded once, then kept."""
        projector = self.lm.projector
        if projector.n_classes == 0:
            return []
        if max_new_tokens not in self._outcomes:
            ids, start = self.prompt()
            with torch.inference_mode(), self.lm.inference(ADAPTER):
                self._outcomes[max_new_tokens] = self.lm.greedy(
                    [ids] * projector.n_classes, projector.outcome_tokens(), [start] * projector.n_classes,
                    max_new_tokens, projected=True)
        return self._outcomes[max_new_tokens]
