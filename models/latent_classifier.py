"""Classifier-Dyn-Latent, the paper's learned-verifier baseline: a small transformer over the world
model's imagined latents that predicts success under the one task description it was trained on. It
cannot follow a description it has not seen, which is what FOREWARN's language verifier adds."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from safetensors.torch import load_file, save_file
from tqdm import tqdm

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


def train_latent_classifier(latents: torch.Tensor, labels: torch.Tensor, groups: np.ndarray, epochs: int = 60,
                            lr: float = 1e-3, batch: int = 32, val_fraction: float = 0.2, seed: int = 0,
                            progress: bool = True) -> tuple[LatentClassifier, dict]:
    """Fit on [N, states, D] latents with 0/1 labels; `groups` (episode ids) keep the validation split
    honest. Keeps the epoch with the best validation loss."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    uniq = rng.permutation(np.unique(groups))
    val_groups = set(uniq[: max(1, int(len(uniq) * val_fraction))].tolist())
    val = torch.tensor([g in val_groups for g in groups])
    x_tr, y_tr, x_va, y_va = latents[~val], labels[~val].float(), latents[val], labels[val].float()
    model = LatentClassifier(latents.shape[-1], latents.shape[-2])
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=1e-2)
    # successes are the minority under the base policy's mixture: weight them up
    pos_weight = ((1 - y_tr).sum() / y_tr.sum().clamp(min=1)).clamp(max=10)
    best = (float("inf"), None, -1)
    history = []
    for epoch in tqdm(range(epochs), desc="classifier", disable=not progress):
        model.train()
        for idx in torch.randperm(len(x_tr)).split(batch):
            loss = F.binary_cross_entropy_with_logits(model(x_tr[idx]), y_tr[idx], pos_weight=pos_weight)
            opt.zero_grad()
            loss.backward()
            opt.step()
        model.eval()
        with torch.no_grad():
            logits = model(x_va)
            val_loss = float(F.binary_cross_entropy_with_logits(logits, y_va, pos_weight=pos_weight))
            val_acc = float(((logits > 0).float() == y_va).float().mean())
        history.append({"epoch": epoch + 1, "val_loss": val_loss, "val_accuracy": val_acc})
        if val_loss < best[0]:
            best = (val_loss, {k: v.clone() for k, v in model.state_dict().items()}, epoch + 1)
    model.load_state_dict(best[1])
    report = {"best_epoch": best[2], "val_loss": best[0], "train": int((~val).sum()), "val": int(val.sum()),
              "val_accuracy": next(h["val_accuracy"] for h in history if h["epoch"] == best[2]), "history": history}
    return model.eval(), report
