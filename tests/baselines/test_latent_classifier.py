import numpy as np
import torch

from models.latent_classifier import LatentClassifier
from training.latent_classifier import train_latent_classifier


def separable(n: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    labels = torch.randint(0, 2, (n,), generator=g)
    direction = torch.randn(40, generator=g)
    latents = torch.randn(n, 16, 40, generator=g) + (2 * labels - 1)[:, None, None] * direction * 0.5
    return latents, labels


def test_classifier_learns_success_from_latents_and_holds_out_whole_episodes():
    latents, labels = separable(300)
    episodes = np.arange(300) // 2  # two windows per episode
    model, report = train_latent_classifier(latents, labels, episodes, epochs=15, progress=False)
    assert report["val_accuracy"] >= 0.9
    assert report["train"] + report["val"] == 300 and report["val"] % 2 == 0
    p = model.p_success(latents)
    assert p.shape == (300,) and ((p > 0.5).long() == labels).float().mean() >= 0.9


def test_classifier_save_load_gives_the_same_probabilities(tmp_path):
    latents, _ = separable(8)
    model = LatentClassifier(40)
    model.save(tmp_path, {"spec": "cup_serve"})
    assert torch.equal(LatentClassifier.load(tmp_path).p_success(latents), model.p_success(latents))
