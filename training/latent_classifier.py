"""Fit Classifier-Dyn-Latent (models.latent_classifier) on imagined latents with success labels."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from models.latent_classifier import LatentClassifier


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
