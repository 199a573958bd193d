"""Classifier-Dyn-Latent in the closed loop: label each recorded plan with the training description's
success rule, fit models.latent_classifier on the world model's imagined latents (training.latent_classifier),
and steer by picking the aggregated candidate with the highest predicted success. Its directory is self-contained (the
classifier plus a copy of the world model it reads)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import torch

from models.aggregate import aggregate_plans
from models.latent_classifier import LatentClassifier
from models.options import DEFAULT_K
from models.steering import imagine
from models.world_model import CONFIG_FILE, WEIGHTS_FILE, WorldModel
from sim.chooser import Choice, Chooser
from sim.spec import TaskSpec
from training.data import load_episodes
from training.latent_classifier import train_latent_classifier
from training.vqa import window_latents, windows


def success_labels(episodes, spec: TaskSpec) -> list[int]:
    """One label per recorded plan: does the outcome so far leave the spec satisfiable? A pick that the
    rule cannot judge yet (Fork before the place) counts as acceptable, as the oracle treats it."""
    labels = []
    for ep in episodes:
        so_far: dict = {}
        for seg in ep.segments:
            so_far.update(seg.get("outcome", {}))
            labels.append(int(spec.evaluate(so_far) is not False))
    return labels


def train(data: Path, world_model: Path, spec: TaskSpec, out: Path, epochs: int = 60, seed: int = 0) -> dict:
    wm = WorldModel.load(world_model)
    episodes = load_episodes(data, list(wm.cfg.cameras))
    items = windows(episodes)
    latents = window_latents(wm, items)
    labels = torch.tensor(success_labels(episodes, spec))
    groups = np.array([w.episode.name for w in items])
    model, report = train_latent_classifier(latents, labels, groups, epochs=epochs, seed=seed)
    report.update(spec=spec.to_dict(), data=str(data), positives=int(labels.sum()), windows=len(labels))
    model.save(out, report)
    for name in (WEIGHTS_FILE, CONFIG_FILE):
        shutil.copyfile(Path(world_model) / name, out / name)
    return report


class ClassifierChooser(Chooser):
    """Aggregate the plans into k modes, imagine each, take the one the classifier rates most likely to
    succeed. It ignores the task description: it knows only the one it was trained on."""

    name = "classifier"

    def __init__(self, directory: str | Path, k: int = DEFAULT_K):
        self.world_model = WorldModel.load(directory)
        self.classifier = LatentClassifier.load(directory)
        self.k = k

    def choose(self, env, phase, plans, spec, rng) -> Choice:
        modes, _ = aggregate_plans(plans.astype(np.float32), self.k)
        (latents,) = imagine(self.world_model, [env.observe()], [modes], self.classifier.config["states"])
        p = self.classifier.p_success(latents)
        best = int(p.argmax())
        return Choice(modes[best], None, {"p_success": [round(float(v), 4) for v in p], "chosen": best})


def describe(report: dict) -> str:
    return json.dumps({k: report[k] for k in ("best_epoch", "val_accuracy", "val_loss", "positives", "windows")})
