"""The latent outcome probe: multinomial logistic regression on a window's n world-model states,
flattened, that names the window's outcome category. It is the cheapest model that could read the
outcome from the latents, so it measures their ceiling: what a narrator loses is narrator - probe on
imagined latents, what the world model's imagination loses is imagined probe - posterior probe.

It is fitted on a train split only (features standardised with that split's statistics, class-weighted
cross-entropy, the weight decay chosen on the validation split) and knows which episodes of which
file it saw, so a report can refuse to score it on any of them (`check_unseen`). The narrator's
readout token (models.projector) is this probe, frozen."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F

DECAYS = (1e-4, 1e-3, 1e-2, 1e-1, 1.0)  # L2 weight decay candidates, chosen on validation accuracy


@dataclass
class LatentProbe:
    classes: list[str]
    weight: torch.Tensor  # [C, n * D] on raw latents (the standardisation is folded in)
    bias: torch.Tensor  # [C]
    decay: float
    seen: dict[str, set[str]] = field(default_factory=dict)  # data file sha256 -> episodes of the fit

    def logits(self, latents: torch.Tensor) -> torch.Tensor:
        return latents.flatten(1).float() @ self.weight.T + self.bias

    def predict(self, latents: torch.Tensor) -> list[str]:
        return [self.classes[i] for i in self.logits(latents).argmax(-1).tolist()]

    def check_unseen(self, data_sha256: str, episodes: list[str]) -> None:
        """Raise ValueError when any of `episodes` (of the file with this hash) was in the fit."""
        leaked = sorted(self.seen.get(data_sha256, set()) & set(episodes))
        if leaked:
            raise ValueError(f"probe: fitted on {len(leaked)} of the scored episodes (e.g. {leaked[0]}); "
                             "a ceiling must be scored on windows its fit never saw")


def _fit(x: torch.Tensor, y: torch.Tensor, n_classes: int, decay: float, class_weight: torch.Tensor,
         iterations: int) -> tuple[torch.Tensor, torch.Tensor]:
    w = torch.zeros(n_classes, x.shape[1], requires_grad=True)
    b = torch.zeros(n_classes, requires_grad=True)
    opt = torch.optim.LBFGS([w, b], lr=1.0, max_iter=iterations, history_size=20, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        loss = F.cross_entropy(x @ w.T + b, y, weight=class_weight) + decay * (w * w).sum() / len(x)
        loss.backward()
        return loss

    opt.step(closure)
    return w.detach(), b.detach()


def fit_probe(train_latents: torch.Tensor, train_categories: list[str], val_latents: torch.Tensor,
              val_categories: list[str], seen: dict[str, set[str]] | None = None, decays=DECAYS,
              iterations: int = 200) -> LatentProbe:
    """Fit on the train windows for each weight decay, keep the one with the best validation accuracy
    (then the stronger decay). `seen`: {data sha256: episodes} of every window that reached the fit."""
    classes = sorted(set(train_categories))
    if len(classes) < 2:
        raise ValueError(f"probe: the train split has {len(classes)} outcome category; it needs two or more")
    index = {c: i for i, c in enumerate(classes)}
    x = train_latents.flatten(1).float()
    mean, std = x.mean(0), x.std(0) + 1e-3
    x = (x - mean) / std
    y = torch.tensor([index[c] for c in train_categories])
    counts = Counter(train_categories)
    class_weight = torch.tensor([len(train_categories) / (len(classes) * counts[c]) for c in classes])
    xv = (val_latents.flatten(1).float() - mean) / std
    best = None
    with torch.enable_grad():
        for decay in decays:
            w, b = _fit(x, y, len(classes), decay, class_weight, iterations)
            predicted = [classes[i] for i in (xv @ w.T + b).argmax(-1).tolist()]
            accuracy = sum(p == c for p, c in zip(predicted, val_categories, strict=True)) / max(len(val_categories), 1)
            if best is None or accuracy >= best[0]:
                best = (accuracy, decay, w, b)
    _, decay, w, b = best
    weight = w / std
    return LatentProbe(classes, weight, b - weight @ mean, decay, {k: set(v) for k, v in (seen or {}).items()})
