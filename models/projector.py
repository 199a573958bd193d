"""The latent projector: world-model latents [M, n, D] -> n soft-token embeddings [M, n, H] for the LM.

Each state is mapped on its own by one linear layer. A projector may also carry a readout: a linear
outcome probe over all n states at once (flattened; fitted beforehand by training.latent_probe and
frozen) whose class posterior, through one learnt embedding per class, becomes the first soft token.
The probe reads what the per-state map cannot: the outcome is spread over the whole imagined future,
and a narrator fed one state per token learns to copy the common phrasings instead of reading it
(issue 24: on fresh Cup episodes the probe named 0.92 of the outcomes, the per-state narrator 0.85).

`state_dropout` (training only, like nn.Dropout) zeroes the per-state tokens of a random share of the
windows, so that the LM learns to name the outcome from the readout token and not from the states
it memorised. The safetensors file holds `weight`, `bias` and, with a readout, `readout.weight`,
`readout.bias` and `classes` (the class embeddings); a file without them is a per-state projector.

With a readout, steering weighs outcomes (models.steering): the narrator narrates each class from its
outcome_tokens() once, and a candidate's choice score is its class posterior's expected fulfilment of
the task, each class judged by the verifier on that class's narration."""

from __future__ import annotations

import torch
import torch.nn as nn

READOUT_KEYS = ("readout.weight", "readout.bias", "classes")


class LatentProjector(nn.Module):
    def __init__(self, latent_dim: int, hidden: int, n_latents: int, n_classes: int = 0,
                 state_dropout: float = 0.0):
        super().__init__()
        self.linear = nn.Linear(latent_dim, hidden)
        self.n_latents, self.state_dropout = n_latents, state_dropout
        self.readout = nn.Linear(n_latents * latent_dim, n_classes) if n_classes else None
        self.classes = nn.Parameter(torch.zeros(n_classes, hidden)) if n_classes else None
        if self.readout is not None:
            self.readout.requires_grad_(False)  # the probe stays as it was fitted

    @property
    def weight(self) -> torch.Tensor:
        return self.linear.weight

    @property
    def bias(self) -> torch.Tensor:
        return self.linear.bias

    @property
    def n_classes(self) -> int:
        return 0 if self.readout is None else self.readout.out_features

    def per_state(self, latents: torch.Tensor) -> torch.Tensor:
        """The per-state tokens (a subclass may standardise the latents first)."""
        return self.linear(latents)

    def class_posterior(self, latents: torch.Tensor) -> torch.Tensor:
        """[M, C] the readout probe's outcome distribution (float32: a softmax over a 4608-wide dot
        product in bf16 would round the probe's margins away)."""
        w, b = self.readout.weight.float(), self.readout.bias.float()
        return (latents.flatten(1).float() @ w.T + b).softmax(-1)

    def outcome_tokens(self) -> torch.Tensor:
        """[C, n, H] the soft tokens of a future whose outcome is certainly class c: its embedding as the
        readout token, the per-state tokens zeroed (what state dropout taught the LM to narrate)."""
        tokens = self.classes.new_zeros(self.n_classes, self.n_latents, self.classes.shape[1])
        tokens[:, 0] = self.classes
        return tokens

    def forward(self, latents: torch.Tensor) -> torch.Tensor:
        tokens = self.per_state(latents)
        if self.readout is None:
            return tokens
        if self.training and self.state_dropout > 0:
            keep = torch.rand(len(tokens), 1, 1, device=tokens.device) >= self.state_dropout
            tokens = tokens * keep.to(tokens.dtype)
        first = (self.class_posterior(latents) @ self.classes.float()).to(tokens.dtype)
        return torch.cat([first[:, None], tokens[:, 1:]], 1)

    # ---------------------------------------------------------------- persistence
    def tensors(self) -> dict[str, torch.Tensor]:
        out = {"weight": self.linear.weight, "bias": self.linear.bias}
        if self.readout is not None:
            out.update({"readout.weight": self.readout.weight, "readout.bias": self.readout.bias,
                        "classes": self.classes})
        return {k: v.detach().float().cpu().contiguous() for k, v in out.items()}

    @classmethod
    def from_tensors(cls, state: dict[str, torch.Tensor], latent_dim: int, hidden: int,
                     n_latents: int) -> LatentProjector:
        """A projector from a file's tensors; raises ValueError naming the tensor whose shape is off."""
        w = state.get("weight")
        if w is None or tuple(w.shape) != (hidden, latent_dim):
            raise ValueError(f"projector: weight is {None if w is None else tuple(w.shape)}, "
                             f"this model needs ({hidden}, {latent_dim})")
        present = [k for k in READOUT_KEYS if k in state]
        if present and len(present) != len(READOUT_KEYS):
            raise ValueError(f"projector: a readout needs {', '.join(READOUT_KEYS)}; the file has {', '.join(present)}")
        n_classes = len(state["classes"]) if present else 0
        proj = cls(latent_dim, hidden, n_latents, n_classes)
        expected = {"weight": (hidden, latent_dim), "bias": (hidden,),
                    "readout.weight": (n_classes, n_latents * latent_dim), "readout.bias": (n_classes,),
                    "classes": (n_classes, hidden)}
        for key, tensor in state.items():
            if key not in expected:
                raise ValueError(f"projector: unexpected tensor {key!r}")
            if tuple(tensor.shape) != expected[key]:
                raise ValueError(f"projector: {key} is {tuple(tensor.shape)}, this model needs {expected[key]}")
        with torch.no_grad():
            proj.linear.weight.copy_(state["weight"])
            proj.linear.bias.copy_(state["bias"])
            if n_classes:
                proj.readout.weight.copy_(state["readout.weight"])
                proj.readout.bias.copy_(state["readout.bias"])
                proj.classes.copy_(state["classes"])
        return proj
