"""The cross-encoder verifier: saved and loaded without loss, carried by a bundle, refused when its
encoder's files differ from the ones it was trained on."""

from __future__ import annotations

import json

import pytest
import torch

from models.bundle import Bundle, BundleError
from models.verifiers.cross_encoder import BUNDLE_DIR, CONFIG_FILE, CrossEncoder

TASK = "Pick up the cup by its handle."
CANDS = ["The robot grasps the cup by the handle and lifts it.", "The gripper knocks the cup over."]


@pytest.fixture(scope="module")
def trained_dir(tmp_path_factory):
    """A cross-encoder with a random (non-zero) head, saved as train-task-verifier saves one."""
    torch.manual_seed(0)
    model = CrossEncoder.create()
    with torch.no_grad():
        for p in model.head.parameters():
            p.normal_(0, 0.02)
    out = tmp_path_factory.mktemp("ce") / "verifier"
    model.save(out)
    return out, model.eval()


def test_a_saved_cross_encoder_loads_to_the_same_scores(trained_dir):
    out, model = trained_dir
    loaded = CrossEncoder.load(out)
    with torch.inference_mode():
        torch.testing.assert_close(loaded.logits([TASK] * 2, CANDS), model.logits([TASK] * 2, CANDS))
    assert "encoder.embeddings.word_embeddings.weight" not in loaded.trained_state()


def test_one_pass_gives_both_answers(trained_dir):
    _, model = trained_dir
    p_success, choice = model.judge(TASK, CANDS), model.choose(TASK, CANDS)
    torch.testing.assert_close(choice, p_success.logit().softmax(-1), rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match="task"):
        model.judge("  ", CANDS)


def test_a_bundle_serves_its_cross_encoder_stored_as_float16(trained_dir, tiny_bundle, tmp_path):
    out, model = trained_dir
    bundle_dir = Bundle.with_cross_encoder(tiny_bundle, out, tmp_path / "with_ce")
    bundle = Bundle.load(bundle_dir, device="cpu")
    assert bundle.verifier_spec.kind == "cross_encoder"
    torch.testing.assert_close(bundle.verifier.judge(TASK, CANDS), model.judge(TASK, CANDS), rtol=0, atol=2e-3)
    # the LoRA judge the bundle had stays selectable
    assert Bundle.load(bundle_dir, device="cpu", verifier={"kind": "verifier"}).verifier_spec.kind == "verifier"


def test_a_cross_encoder_trained_on_other_encoder_weights_is_refused(trained_dir, tiny_bundle, tmp_path):
    out, _ = trained_dir
    bundle_dir = Bundle.with_cross_encoder(tiny_bundle, out, tmp_path / "with_ce")
    cfg_path = bundle_dir / BUNDLE_DIR / CONFIG_FILE
    cfg = json.loads(cfg_path.read_text())
    cfg["encoder_sha256"]["model.safetensors"] = "0" * 64
    cfg_path.write_text(json.dumps(cfg))
    with pytest.raises(BundleError, match="changed"):  # the bundle's own hashes catch the edit first
        Bundle.load(bundle_dir, device="cpu")
    with pytest.raises(ValueError, match="model.safetensors differ"):
        CrossEncoder.load(bundle_dir / BUNDLE_DIR)
