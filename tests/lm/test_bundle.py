"""Bundle loading refuses anything off: changed files, missing files, mismatched dimensions."""

from __future__ import annotations

import json
import shutil

import pytest
import torch

from models.backbone import BackboneError, resolve_backbone
from models.bundle import MANIFEST, Bundle, BundleError, sha256_file
from models.world_model import CONFIG_FILE, WEIGHTS_FILE, WorldModel, WorldModelConfig


@pytest.fixture
def bundle_copy(tiny_bundle, tmp_path):
    dst = tmp_path / "b"
    shutil.copytree(tiny_bundle, dst)
    return dst


def _rehash(path):
    """Make the manifest agree with the files again (a deliberately re-signed, inconsistent bundle)."""
    manifest = json.loads((path / MANIFEST).read_text())
    manifest["files"] = {rel: sha256_file(path / rel) for rel in manifest["files"]}
    (path / MANIFEST).write_text(json.dumps(manifest))


def test_a_valid_bundle_loads_with_its_manifest_and_a_stable_id(tiny_bundle):
    b = Bundle.load(tiny_bundle, device="cpu")
    assert b.world_model.latent_dim == b.manifest["world_model"]["latent_dim"] == b.lm.latent_dim
    assert b.bundle_id == f"tiny-0@{b.manifest['id']}"
    assert b.manifest["lm"]["lora"]["r"] == 8 and b.manifest["lm"]["lora"]["alpha"] == 32
    assert set(b.manifest["files"]) >= {WEIGHTS_FILE, CONFIG_FILE, "projector.safetensors",
                                        "adapter/adapter_model.safetensors", "adapter/adapter_config.json"}
    assert Bundle.load(tiny_bundle, device="cpu").bundle_id == b.bundle_id


def test_a_changed_file_is_refused_naming_the_file(bundle_copy):
    target = bundle_copy / "adapter" / "adapter_model.safetensors"
    data = bytearray(target.read_bytes())
    data[-1] ^= 0xFF
    target.write_bytes(bytes(data))
    with pytest.raises(BundleError, match=r"adapter/adapter_model.safetensors was changed"):
        Bundle.load(bundle_copy, device="cpu")


def test_a_missing_file_is_refused_naming_the_file(bundle_copy):
    (bundle_copy / "projector.safetensors").unlink()
    with pytest.raises(BundleError, match=r"projector.safetensors .* is missing"):
        Bundle.load(bundle_copy, device="cpu")


def test_a_world_model_that_does_not_match_the_projector_is_refused(bundle_copy):
    torch.manual_seed(0)
    other = WorldModel(WorldModelConfig.preset("tiny", deter=48))
    (bundle_copy / WEIGHTS_FILE).unlink()
    other.save(bundle_copy)
    _rehash(bundle_copy)  # sha256 is consistent again: only the dimension check can catch this
    with pytest.raises(BundleError, match=r"latent_dim is 56 but the projector takes 40"):
        Bundle.load(bundle_copy, device="cpu")


def test_a_bad_manifest_is_refused(bundle_copy):
    manifest = json.loads((bundle_copy / MANIFEST).read_text())
    manifest["format_version"] = 99
    (bundle_copy / MANIFEST).write_text(json.dumps(manifest))
    with pytest.raises(BundleError, match="format_version|version 99"):
        Bundle.load(bundle_copy, device="cpu")
    (bundle_copy / MANIFEST).unlink()
    with pytest.raises(BundleError, match="not a bundle"):
        Bundle.load(bundle_copy, device="cpu")


def test_an_unknown_backbone_reference_is_refused_naming_it(tmp_path):
    with pytest.raises(BackboneError, match="no-such-model"):
        resolve_backbone("no-such-model", tmp_path)


def test_merging_the_narrator_for_serving_keeps_its_narrations(tiny_bundle):
    torch.manual_seed(4)
    latents = torch.randn(3, 16, 40) * 3
    plain = Bundle.load(tiny_bundle, device="cpu", verifier={"kind": "narrator"})
    merged = Bundle.load(tiny_bundle, device="cpu", verifier={"kind": "narrator"}, merge=True)
    assert not hasattr(merged.lm.model, "peft_config")  # the LoRA layers are gone, folded into the weights
    assert merged.narrator.narrate(latents, max_new_tokens=8) == plain.narrator.narrate(latents, max_new_tokens=8)
    with pytest.raises(ValueError, match="cannot merge"):
        Bundle.load(tiny_bundle, device="cpu", merge=True)  # its verifier adapter needs the unmerged backbone
    # merge=None (the service's default): whenever the verifier allows it
    assert Bundle.load(tiny_bundle, device="cpu", verifier={"kind": "narrator"}, merge=None).lm.merged
    assert not Bundle.load(tiny_bundle, device="cpu", merge=None).lm.merged and not plain.lm.merged


def test_set_verifier_swaps_the_verifier_and_keeps_the_narrator(tiny_bundle, tmp_path):
    from safetensors.torch import load_file, save_file

    from cli.main import main as forewarn
    from models.verifiers.local import META_FILE

    manifest = json.loads((tiny_bundle / MANIFEST).read_text())
    adapter = tmp_path / "verifier"
    shutil.copytree(tiny_bundle / "verifier_adapter", adapter)
    weights = load_file(str(adapter / "adapter_model.safetensors"))
    save_file({k: v * 3 for k, v in weights.items()}, str(adapter / "adapter_model.safetensors"))
    (adapter / META_FILE).write_text(json.dumps({"prompts": manifest["lm"]["prompts"],
                                                 "position_prior": {"2": [0.5, -0.5]}}))
    out = tmp_path / "swapped"
    assert forewarn(["bundle", "set-verifier", "--bundle", str(tiny_bundle), "--verifier", str(adapter),
                     "--out", str(out)]) == 0
    old, new = Bundle.load(tiny_bundle, device="cpu"), Bundle.load(out, device="cpu")
    assert new.manifest["verifier"]["position_prior"] == {"2": [0.5, -0.5]}
    task, narrations = "pick up the cup", ["it lifts the cup", "it drops the cup"]
    assert not torch.allclose(new.verifier.judge(task, narrations), old.verifier.judge(task, narrations))
    latents = torch.randn(2, 16, old.world_model.latent_dim)
    assert new.narrator.narrate(latents, max_new_tokens=6) == old.narrator.narrate(latents, max_new_tokens=6)

    (adapter / META_FILE).write_text(json.dumps({"prompts": {"system": "other"}, "position_prior": {}}))
    with pytest.raises(BundleError, match="other prompts"):
        Bundle.with_verifier(tiny_bundle, adapter, tmp_path / "refused")
    assert not (tmp_path / "refused").exists()


def test_set_narrator_swaps_the_narrator_and_keeps_the_verifier(tiny_bundle, tmp_path):
    from safetensors.torch import load_file, save_file

    from cli.main import main as forewarn
    from models.projector import LatentProjector

    narrated = shutil.copytree(tiny_bundle, tmp_path / "narrated")  # another narrator, with a readout token
    old = Bundle.load(tiny_bundle, device="cpu")
    torch.manual_seed(3)
    proj = LatentProjector(old.world_model.latent_dim, old.lm.hidden, old.lm.n_latents, n_classes=3)
    torch.nn.init.normal_(proj.classes)
    save_file(proj.tensors(), str(narrated / "projector.safetensors"))
    _rehash(narrated)
    out = tmp_path / "swapped"
    assert forewarn(["bundle", "set-narrator", "--bundle", str(tiny_bundle), "--narrator", str(narrated),
                     "--out", str(out)]) == 0
    new, theirs = Bundle.load(out, device="cpu"), Bundle.load(narrated, device="cpu")
    assert new.lm.projector.n_classes == 3
    latents = torch.randn(2, 16, old.world_model.latent_dim)
    assert new.narrator.narrate(latents, max_new_tokens=6) == theirs.narrator.narrate(latents, max_new_tokens=6)
    task, narrations = "pick up the cup", ["it lifts the cup", "it drops the cup"]
    torch.testing.assert_close(new.verifier.judge(task, narrations), old.verifier.judge(task, narrations))
    # a narrator of another world model would read latents it never saw
    weights = load_file(str(narrated / WEIGHTS_FILE))
    save_file({k: v + 1 for k, v in weights.items()}, str(narrated / WEIGHTS_FILE))
    _rehash(narrated)
    with pytest.raises(BundleError, match="another world model"):
        Bundle.with_narrator(tiny_bundle, narrated, tmp_path / "refused")
    assert not (tmp_path / "refused").exists()
    # a re-trained world model comes with its narrator: both replace the bundle's, the verifier stays
    both = tmp_path / "both"
    assert forewarn(["bundle", "set-narrator", "--bundle", str(tiny_bundle), "--narrator", str(narrated),
                     "--with-world-model", "--out", str(both)]) == 0
    new = Bundle.load(both, device="cpu")
    retrained = load_file(str(both / WEIGHTS_FILE))
    assert retrained.keys() == weights.keys()
    for name, tensor in weights.items():
        torch.testing.assert_close(retrained[name], tensor + 1, msg=name)
    assert new.manifest["world_model"] == Bundle.read_manifest(narrated)["world_model"]
    torch.testing.assert_close(new.verifier.judge(task, narrations), old.verifier.judge(task, narrations))


def test_half_stores_float16_at_about_half_the_size_and_keeps_the_outputs(tiny_bundle, tmp_path):
    from safetensors import safe_open

    from cli.main import main as forewarn

    out = tmp_path / "half"
    assert forewarn(["bundle", "half", "--bundle", str(tiny_bundle), "--out", str(out)]) == 0
    size = lambda d: sum(f.stat().st_size for f in d.rglob("*.safetensors"))  # noqa: E731
    assert size(out) < 0.55 * size(tiny_bundle)
    with safe_open(str(out / WEIGHTS_FILE), "pt") as f:
        assert {f.get_tensor(k).dtype for k in f.keys()} <= {torch.float16, torch.int64, torch.bool}
    full, half = Bundle.load(tiny_bundle, device="cpu"), Bundle.load(out, device="cpu")
    assert half.manifest["storage_dtype"] == "float16"
    assert next(half.world_model.parameters()).dtype == torch.float32  # cast back on load
    task, narrations = "pick up the cup", ["it lifts the cup", "it drops the cup"]
    torch.testing.assert_close(half.verifier.judge(task, narrations), full.verifier.judge(task, narrations),
                               atol=2e-3, rtol=0)
    latents = torch.randn(2, 16, full.world_model.latent_dim)
    torch.testing.assert_close(half.lm.project(latents), full.lm.project(latents), atol=2e-2, rtol=1e-2)


def test_a_progress_table_that_does_not_fit_the_readout_is_refused_naming_it(tiny_bundle, tmp_path):
    """The tiny bundle's projector has no readout: a table of three classes is for another narrator, and
    a value outside [0, 1] is no progress; a table of its (zero) classes loads."""
    empty = Bundle.with_progress(tiny_bundle, {"classes": [], "progress": []}, tmp_path / "empty")
    assert Bundle.load(empty, device="cpu").progress.numel() == 0
    assert Bundle.load(tiny_bundle, device="cpu").progress is None
    for table in ({"classes": ["a", "b", "c"], "progress": [0.0, 0.5, 1.0]}, {"classes": [], "progress": [1.5]}):
        wrong = Bundle.with_progress(tiny_bundle, table, tmp_path / "wrong")
        with pytest.raises(BundleError, match="progress.json"):
            Bundle.load(wrong, device="cpu")


def test_adapter_configs_name_the_backbone_not_a_local_path(tiny_bundle):
    for adapter in ("adapter", "verifier_adapter"):
        cfg = json.loads((tiny_bundle / adapter / "adapter_config.json").read_text())
        assert "/" not in (cfg.get("base_model_name_or_path") or ""), cfg["base_model_name_or_path"]


def test_a_bundle_serves_its_lm_in_bf16_where_asked_and_auto_picks_by_the_hardware(tiny_bundle, tiny):
    from models.backbone import bf16_is_fast, bf16_steps, serving_dtype

    b = Bundle.load(tiny_bundle, device="cpu", lm_dtype=torch.bfloat16)
    assert b.lm.dtype == torch.bfloat16 and next(b.lm.model.parameters()).dtype == torch.bfloat16
    assert b.world_model.device.type == "cpu" and tiny.lm.dtype == torch.float32  # training's default
    latents = torch.randn(3, b.lm.n_latents, b.world_model.cfg.latent_dim)
    texts = b.narrator.narrate(latents, max_new_tokens=6)  # world-model latents arrive in fp32
    assert len(texts) == 3 and all(isinstance(t, str) for t in texts)
    p = b.verifier.judge("pick up the cup by the handle", ["the robot lifts the cup", "the robot waits"])
    assert p.dtype == torch.float32 and ((p > 0) & (p < 1)).all()
    assert serving_dtype("auto", "cpu") == (torch.bfloat16 if bf16_is_fast("cpu") else torch.float32)
    assert serving_dtype("float32", "cuda") == torch.float32
    with pytest.raises(ValueError, match="lm_dtype"):
        serving_dtype("int8", "cpu")
    assert bf16_steps("auto", "cpu") == bf16_is_fast("cpu")
    assert bf16_steps("bf16", "cpu") and not bf16_steps("fp32", "cpu")
    with pytest.raises(ValueError, match="precision"):
        bf16_steps("fp8", "cpu")
