"""The latent outcome probe (the narration ceiling) and the projector's readout token that carries it."""

from __future__ import annotations

import pytest
import torch
from safetensors.torch import save_file

from models.projector import LatentProjector
from training.latent_probe import fit_probe


def separable(n_per_class: int, seed: int, classes=("handle_lift", "rim_lift", "knocked_over")):
    """Windows [N, 4 states, 6 dims] whose class is a joint pattern of two states (neither alone says it)."""
    g = torch.Generator().manual_seed(seed)
    latents, labels = [], []
    for k, c in enumerate(classes):
        x = torch.randn(n_per_class, 4, 6, generator=g)
        x[:, 1, 0] += 3.0 * (k - 1)
        x[:, 3, 2] -= 3.0 * (k - 1)
        latents.append(x)
        labels += [c] * n_per_class
    return torch.cat(latents), labels


def test_the_probe_names_the_outcome_of_windows_it_never_saw():
    x, y = separable(40, seed=0)
    xv, yv = separable(15, seed=1)
    xt, yt = separable(30, seed=2)
    probe = fit_probe(x, y, xv, yv)
    accuracy = sum(p == c for p, c in zip(probe.predict(xt), yt, strict=True)) / len(yt)
    assert probe.classes == sorted(set(y)) and accuracy > 0.9


def test_a_probe_refuses_to_be_scored_on_episodes_of_its_fit():
    x, y = separable(10, seed=0)
    probe = fit_probe(x, y, x, y, seen={"sha-a": {"demo_1", "demo_2"}})
    probe.check_unseen("sha-a", ["demo_3", "demo_4"])
    probe.check_unseen("sha-b", ["demo_1"])  # the same name in another file is another episode
    with pytest.raises(ValueError, match="fitted on 1 of the scored episodes"):
        probe.check_unseen("sha-a", ["demo_3", "demo_2"])


def test_one_class_is_not_a_probe():
    x, _ = separable(5, seed=0)
    with pytest.raises(ValueError, match="needs two or more"):
        fit_probe(x, ["rim_lift"] * len(x), x, ["rim_lift"] * len(x))


def test_the_readout_token_is_the_probe_posterior_through_the_class_embeddings(tmp_path):
    torch.manual_seed(0)
    proj = LatentProjector(6, 5, 4, n_classes=3, state_dropout=0.5)
    torch.nn.init.normal_(proj.readout.weight)
    torch.nn.init.normal_(proj.classes)
    x = torch.randn(7, 4, 6)
    out = proj.eval()(x)
    posterior = (x.flatten(1) @ proj.readout.weight.T + proj.readout.bias).softmax(-1)
    torch.testing.assert_close(out[:, 0], posterior @ proj.classes)
    torch.testing.assert_close(out[:, 1:], proj.linear(x)[:, 1:])  # eval: no state dropout
    assert torch.equal(proj.eval()(x), out)
    proj.train()
    dropped = proj(torch.randn(64, 4, 6))
    zeroed = (dropped[:, 1:].abs().sum((1, 2)) == 0).float().mean()
    assert 0.3 < zeroed < 0.7 and (dropped[:, 0].abs().sum(1) > 0).all()  # the readout token is always there
    # saved and loaded: the same tokens; a per-state projector file has no readout
    save_file(proj.tensors(), str(tmp_path / "p.safetensors"))
    from safetensors.torch import load_file

    again = LatentProjector.from_tensors(load_file(str(tmp_path / "p.safetensors")), 6, 5, 4).eval()
    torch.testing.assert_close(again(x), out)
    plain = LatentProjector.from_tensors({"weight": torch.zeros(5, 6), "bias": torch.zeros(5)}, 6, 5, 4)
    assert plain.n_classes == 0


def test_a_projector_file_with_a_partial_or_misshapen_readout_is_refused():
    base = {"weight": torch.zeros(5, 6), "bias": torch.zeros(5)}
    with pytest.raises(ValueError, match="a readout needs readout.weight, readout.bias, classes"):
        LatentProjector.from_tensors({**base, "classes": torch.zeros(3, 5)}, 6, 5, 4)
    with pytest.raises(ValueError, match=r"readout.weight is \(3, 20\), this model needs \(3, 24\)"):
        LatentProjector.from_tensors({**base, "classes": torch.zeros(3, 5), "readout.weight": torch.zeros(3, 20),
                                      "readout.bias": torch.zeros(3)}, 6, 5, 4)
