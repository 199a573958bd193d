"""Classifier-Dyn-Latent, the paper's learned-verifier baseline: a small transformer over the world
model's imagined latents that predicts success under the one task description it was trained on. It
cannot follow a description it has not seen, which is what FOREWARN's language verifier adds."""

from __future__ import annotations

import json
from pathlib import Path

import torch
import torch.nn as nn
from safetensors.torch import load_file, save_file

WEIGHTS_FILE = "latent_classifier.safetensors"
CONFIG_FILE = "latent_classifier.json"


class LatentClassifier(nn.Module):
    def __init__(self, latent_dim: int, states: int = 16, width: int = 64, layers: int = 2, heads: int = 4,
                 dropout: float = 0.1):
        super().__init__()
        self.config = dict(latent_dim=latent_dim, states=states, width=width, layers=layers, heads=heads,
                           dropout=dropout)
        self.inp = nn.Sequential(nn.LayerNorm(latent_dim), nn.Linear(latent_dim, width))
        self.pos = nn.Parameter(torch.zeros(1, states + 1, width))
        self.cls = nn.Parameter(torch.zeros(1, 1, width))
        block = nn.TransformerEncoderLayer(width, heads, 4 * width, dropout, batch_first=True, norm_first=True)
        self.encoder = nn.TransformerEncoder(block, layers, enable_nested_tensor=False)
        self.head = nn.Sequential(nn.LayerNorm(width), nn.Linear(width, 1))

    def forward(self, latents: torch.Tensor) -> torch.Tensor:
        """[B, states, D] -> success logits [B]."""
        x = torch.cat([self.cls.expand(len(latents), -1, -1), self.inp(latents)], 1) + self.pos
        return self.head(self.encoder(x)[:, 0]).squeeze(-1)

    @torch.no_grad()
    def p_success(self, latents: torch.Tensor) -> torch.Tensor:
        self.eval()
        dev = next(self.parameters()).device
        return torch.sigmoid(self(latents.to(dev).float())).cpu()

    def save(self, directory: str | Path, meta: dict | None = None) -> Path:
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        save_file({k: v.detach().cpu().contiguous() for k, v in self.state_dict().items()}, directory / WEIGHTS_FILE)
        (directory / CONFIG_FILE).write_text(json.dumps({"config": self.config, "meta": meta or {}}, indent=2))
        return directory

    @classmethod
    def load(cls, directory: str | Path) -> LatentClassifier:
        directory = Path(directory)
        model = cls(**json.loads((directory / CONFIG_FILE).read_text())["config"])
        model.load_state_dict(load_file(str(directory / WEIGHTS_FILE)))
        return model.eval()
