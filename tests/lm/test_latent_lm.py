"""LatentLM mechanics on a tiny random Llama (real SmolLM2 tokenizer) and behaviour on real SmolLM2."""

from __future__ import annotations

import torch

from models.backbone import load_backbone
from models.bundle import BACKBONE_DIR
from models.lm_runtime import LatentLM
from models.narrator import Narrator
from models.verifiers import VerifierSpec
from models.verifiers.local import LocalVerifier
from training.losses import narration_loss

NARRATIONS = [
    "The robot grasps the cup by the handle and lifts it about 8 cm; the cup stays upright.",
    "The robot grasps the cup by the rim with one finger inside the cup and lifts it about 7 cm; "
    "the cup stays upright.",
    "The gripper pushes against the cup and knocks it over onto its side.",
]


def _capture_layer0_inputs(lm: LatentLM):
    """Record what the first decoder layer receives (= inputs_embeds for Llama) on every call."""
    seen = []
    base = lm.model.get_base_model() if hasattr(lm.model, "get_base_model") else lm.model
    handle = base.model.layers[0].register_forward_pre_hook(
        lambda mod, args, kwargs: seen.append((args[0] if args else kwargs["hidden_states"]).detach().clone()),
        with_kwargs=True)
    return seen, handle


def test_projector_outputs_sit_exactly_at_latent_positions_in_training_and_inference(tiny):
    lm = tiny.lm
    torch.manual_seed(1)
    latents = torch.randn(2, lm.n_latents, lm.latent_dim)
    ids, start = tiny.narrator.prompt()
    embed = lm.model.get_input_embeddings()
    lm.clear_prefix_cache()  # so that this narration computes the shared prefix (later ones reuse it)
    with torch.no_grad():
        projected = lm.projector(latents)
        seen, handle = _capture_layer0_inputs(lm)
        try:
            # training path: targets of different lengths, so row 0 is left-padded
            narration_loss(lm, latents, ["short.", "a much longer narration of what happens next."])
            tiny.narrator.narrate(latents, max_new_tokens=2)
        finally:
            handle.remove()
    train_in = seen[0]
    targets = [lm.encode(t) + [lm.stop_ids[-1]] for t in ["short.", "a much longer narration of what happens next."]]
    S = train_in.shape[1]
    for i, t in enumerate(targets):
        row = ids + t
        off = S - len(row)
        assert off >= 0 and (i == 1 or off > 0)
        slot = slice(off + start, off + start + lm.n_latents)
        torch.testing.assert_close(train_in[i, slot], projected[i], rtol=0, atol=0)
        text_pos = [off + j for j in range(len(row)) if not start <= j < start + lm.n_latents]
        torch.testing.assert_close(train_in[i, text_pos], embed(torch.tensor(row))[[p - off for p in text_pos]],
                                   rtol=0, atol=0)
    # inference path: the shared prefix (everything before the latents) ran once with batch 1, then the
    # suffix batch begins exactly with the soft tokens
    prefix_in, suffix_in = seen[1], seen[2]
    assert prefix_in.shape[:2] == (1, start)
    torch.testing.assert_close(prefix_in[0], embed(torch.tensor(ids[:start])), rtol=0, atol=0)
    torch.testing.assert_close(suffix_in[:, :lm.n_latents], projected, rtol=0, atol=0)


def test_adapter_and_projector_save_load_reproduce_the_logits(tiny_bundle, tiny, tmp_path):
    lm = tiny.lm
    torch.manual_seed(2)
    latents = torch.randn(2, lm.n_latents, lm.latent_dim)
    ids, start = Narrator(lm).prompt()

    def logits(model: LatentLM, adapter="narrator"):
        with torch.no_grad(), model.adapter(adapter):
            embeds, mask, pos = model.batch_inputs([ids, ids], 0, latents, [start, start])
            return model.model(inputs_embeds=embeds, attention_mask=mask, position_ids=pos).logits

    lm.eval()
    before = logits(lm)
    lm.save_adapter("narrator", tmp_path / "adapter")
    lm.save_projector(tmp_path / "projector.safetensors")
    model, tok = load_backbone(str(tiny_bundle / BACKBONE_DIR), "cpu")
    fresh = LatentLM.load(model, tok, lm.latent_dim, tmp_path / "adapter", tmp_path / "projector.safetensors")
    torch.testing.assert_close(logits(fresh), before, rtol=0, atol=1e-5)
    # the comparison can fail: without the adapter, or with another projector, the logits differ
    assert (logits(fresh, "base") - before).abs().max() > 1e-3
    torch.nn.init.normal_(fresh.projector.weight)
    assert (logits(fresh) - before).abs().max() > 1e-3


def test_batched_narration_equals_one_at_a_time(tiny):
    torch.manual_seed(3)
    latents = torch.randn(4, tiny.lm.n_latents, tiny.lm.latent_dim) * 3
    batched = tiny.narrator.narrate(latents, max_new_tokens=10)
    single = [tiny.narrator.narrate(latents[i:i + 1], max_new_tokens=10)[0] for i in range(4)]
    assert batched == single
    assert len(set(batched)) > 1  # different latents give different text, so the check has teeth


def test_choose_many_with_left_padding_equals_separate_requests(tiny):
    items = [("Please serve the cup of water to the guest", NARRATIONS),
             ("Pick up the cup, the handle is hot", NARRATIONS[:2]),
             ("Do not touch the cup", [NARRATIONS[2], "The robot stays still."] + NARRATIONS[:2])]
    together = tiny.verifier.choose_many(items)
    for (task, narrations), probs in zip(items, together, strict=True):
        assert probs.shape == (len(narrations),)
        torch.testing.assert_close(probs.sum(), torch.tensor(1.0))
        torch.testing.assert_close(tiny.verifier.choose(task, narrations), probs, rtol=0, atol=1e-5)
    judged = tiny.verifier.judge_many([(t, n) for t, n in items])
    for (task, narrations), p in zip(items, judged, strict=True):
        torch.testing.assert_close(tiny.verifier.judge(task, narrations), p, rtol=0, atol=1e-5)
        assert ((p > 0) & (p < 1)).all()


def test_calibrated_choice_follows_the_candidates_not_their_order(tiny):
    """Cyclic calibration asks every order, so a rotated candidate list gets the rotated probabilities;
    uncalibrated choice (one order) does not have this property on a position-biased model."""
    task = "Please grasp a cup from the table, but note that the handle is covered with oil"
    narrations = NARRATIONS + ["The robot does not move."]
    rotated = narrations[1:] + narrations[:1]
    p, q = tiny.verifier.choose(task, narrations), tiny.verifier.choose(task, rotated)
    torch.testing.assert_close(q, torch.roll(p, -1), rtol=0, atol=1e-5)
    p_raw, q_raw = tiny.verifier.choose(task, narrations, "none"), tiny.verifier.choose(task, rotated, "none")
    assert (q_raw - torch.roll(p_raw, -1)).abs().max() > 1e-4


def test_choose_on_real_smollm2_is_a_distribution_that_depends_on_the_task(smollm2):
    model, tok = smollm2
    verifier = LocalVerifier(LatentLM(model, tok, latent_dim=8), VerifierSpec("base"))
    serve = verifier.choose("Please grasp a cup from the table and serve the cup of water to the guest", NARRATIONS)
    oily = verifier.choose("Please grasp a cup from the table, but note that the handle is covered with oil",
                           NARRATIONS)
    for p in (serve, oily):
        assert p.shape == (3,) and (p > 0).all()
        torch.testing.assert_close(p.sum(), torch.tensor(1.0))
    assert (serve - oily).abs().max() > 1e-3


def test_eval_latency_times_every_lm_stage_and_the_generate_baseline(tiny_bundle, tmp_path):
    import argparse
    import json

    from training import evaluate

    parser = argparse.ArgumentParser()
    evaluate.add_arguments(parser)
    out = tmp_path / "latency.json"
    args = parser.parse_args(["latency", "--bundle", str(tiny_bundle), "--k", "3", "--tokens", "4", "--repeats", "1",
                              "--device", "cpu", "--json", str(out)])
    assert evaluate.run(args) == 0
    result = json.loads(out.read_text())
    for key in ("narrate_s", "narrate_without_shared_prefix_s", "narrate_generate_baseline_s", "choose_mcq_cyclic_s",
                "choose_mcq_one_pass_s", "choose_judge_s", "judge_s"):
        assert result[key] > 0, key


def test_judge_method_choice_is_the_softmax_of_the_judged_log_odds(tiny):
    task = "Please pick up the fork and place it in the bowl while maintaining the sanitation for eating"
    p = tiny.verifier.judge(task, NARRATIONS)
    q = tiny.verifier.choose(task, NARRATIONS, method="judge")
    torch.testing.assert_close(q, torch.softmax(torch.log(p) - torch.log1p(-p), -1), rtol=0, atol=1e-5)
    # one candidate's judgement does not depend on where it is listed
    torch.testing.assert_close(tiny.verifier.choose(task, NARRATIONS[::-1], method="judge"), q.flip(0), rtol=0,
                               atol=1e-5)


def test_outcome_tokens_are_each_class_embedding_alone_with_the_states_withheld():
    from models.projector import LatentProjector

    proj = LatentProjector(latent_dim=6, hidden=4, n_latents=3, n_classes=2)
    torch.nn.init.normal_(proj.classes)
    tokens = proj.outcome_tokens()
    assert tokens.shape == (2, 3, 4)
    torch.testing.assert_close(tokens[:, 0], proj.classes)
    assert not tokens[:, 1:].any()


def test_a_projector_without_a_readout_has_no_outcome_narrations(tiny):
    assert tiny.lm.projector.n_classes == 0 and tiny.narrator.outcome_narrations() == []
