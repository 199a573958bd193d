"""The cross-encoder verifier: saved and loaded without loss, carried by a bundle, refused when its
encoder's files differ from the ones it was trained on."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from models.bundle import Bundle, BundleError
from models.verifiers.cross_encoder import BUNDLE_DIR, CONFIG_FILE, CrossEncoder
from models.verifiers.requirements import read_polarity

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


def test_a_narration_shared_by_candidates_is_encoded_once_and_scored_as_alone(trained_dir):
    _, model = trained_dir
    rows = []
    hook = model.encoder.register_forward_hook(lambda _m, args, kwargs, _out: rows.append(kwargs["input_ids"].shape[0]),
                                               with_kwargs=True)
    try:
        p = model.judge(TASK, [CANDS[0], CANDS[1], CANDS[0], CANDS[0]])
    finally:
        hook.remove()
    assert rows == [2]  # four candidates, two distinct narrations: one pass of two pairs
    alone = torch.cat([model.judge(TASK, [c]) for c in CANDS])
    torch.testing.assert_close(p, alone[[0, 1, 0, 0]], rtol=1e-4, atol=1e-5)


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


def test_an_instruction_splits_into_its_requirements_each_read_with_the_goal():
    from models.verifiers.requirements import sentences, split

    r = split("Put the fork in the bowl. Handle only, and gently please.")
    assert r.clauses == ("Put the fork in the bowl", "Handle only", "gently please")
    assert r.texts == ("Put the fork in the bowl", "Put the fork in the bowl. Handle only",
                       "Put the fork in the bowl. gently please")
    # the goal is the clause with an action, wherever it stands; "or" stays inside its negation
    r = split("The handle is sticky with honey and the cup is brimming with tea: lift it without touching "
              "the handle or letting it tip.")
    assert r.clauses[-1] == "lift it without touching the handle or letting it tip"
    assert r.texts[0] == "The handle is sticky with honey. lift it without touching the handle or letting it tip"
    assert split("Lift the mug but avoid the handle and the rim.").clauses == (
        "Lift the mug", "avoid the handle and the rim")
    assert split("Pick up the cup by its handle.").clauses == ("Pick up the cup by its handle.",)
    assert sentences("The robot grasps the fork by the handle. The robot releases it high above the bowl, "
                     "about 18 cm up; it falls.") == ["The robot grasps the fork by the handle.",
                                                      "The robot releases it high above the bowl, about 18 cm up; "
                                                      "it falls."]


def test_the_shipped_verifier_fails_a_behaviour_that_breaks_either_requirement_and_names_it():
    """The issue's instruction: read whole, the handle pick released from high scores like the one placed
    low; read by sentences (the default) or by clauses, it fails, on "gently please", and the tines pick
    on "Handle only"."""
    from pathlib import Path

    from training.sensitivity import sim_texts

    shipped = Path(__file__).resolve().parents[2] / "bundles" / "fork" / "verifier_cross_encoder"
    task = "Put the fork in the bowl. Handle only, and gently please."
    low, high, tines = (f"{sim_texts('fork', p)[0]} {sim_texts('fork', q)[0]}" for p, q in (
        ("handle_pick", "placed_in_bowl"), ("handle_pick", "dropped_into_bowl"), ("tines_pick", "placed_in_bowl")))
    model = CrossEncoder.load(shipped)
    assert model.requirements == "polarity"
    model.requirements = "whole"
    whole = model.check_many([(task, [low, high, tines])])[0]
    assert whole.p_success[1] >= 0.5 and whole.violated[1] is None
    for reading in ("polarity", "sentences", "clauses"):
        model.requirements = reading
        checked = model.check_many([(task, [low, high, tines])])[0]
        assert checked.requirements == ("Put the fork in the bowl", "Handle only", "gently please")
        torch.testing.assert_close(checked.p_success, model.judge(task, [low, high, tines]))
        assert checked.violated == [None, "gently please", "Handle only"], reading
    # a threshold nothing reaches: every narration gets the requirement it scores lowest under
    assert all(model.check_many([(task, [low, high, tines])], threshold=1.01)[0].violated)


def test_read_with_polarity_an_instruction_asks_for_some_things_and_forbids_parts():
    from models.verifiers.requirements import forbidden_part, read_polarity

    r = read_polarity("Steer clear of the handle while you move the fork into the bowl, and go gently.")
    assert r.asked == "move the fork into the bowl, go gently"
    assert r.forbidden == (("Steer clear of the handle while you move the fork into the bowl",
                            "hold it by the handle"),)
    assert forbidden_part("never by the rim") == ("the rim", "")
    assert forbidden_part("don't let your fingers near the ear") == ("the ear", "")
    assert forbidden_part("hold it by the handle") is None
    # nothing forbidden: the instruction whole, as the sentences reading reads it
    assert read_polarity("Pick up the cup by its handle.").forbidden == ()


def test_read_with_polarity_the_shipped_verifier_rejects_the_forbidden_part_and_names_its_clause():
    from pathlib import Path

    from training.sensitivity import sim_texts

    shipped = Path(__file__).resolve().parents[2] / "bundles" / "fork" / "verifier_cross_encoder"
    model = CrossEncoder.load(shipped, requirements="polarity")
    task = "Steer clear of the handle while you move the fork into the bowl."
    handle, tines = (f"{sim_texts('fork', p)[0]} {sim_texts('fork', 'placed_in_bowl')[0]}"
                     for p in ("handle_pick", "tines_pick"))
    checked = model.check_many([(task, [handle, tines])])[0]
    assert checked.p_success[0] < 0.5 <= checked.p_success[1]
    assert checked.violated == ["Steer clear of the handle while you move the fork into the bowl", None]
    assert int(model.choose_many([(task, [handle, tines])])[0].argmax()) == 1


def test_with_polarity_an_instruction_that_forbids_no_part_reads_as_by_sentences():
    """So every closed-loop spec and monitor task that forbids no part is judged as before the default
    changed: the same p_success, requirements and violated names."""
    from pathlib import Path

    from training.requirements_eval import sim_candidates
    from training.sensitivity import load_pairs

    shipped = Path(__file__).resolve().parents[2] / "bundles" / "fork" / "verifier_cross_encoder"
    polarity, sentences = (CrossEncoder.load(shipped, requirements=r) for r in ("polarity", "sentences"))
    narrations = [texts[0] for texts in sim_candidates("fork").values()][:6]
    tasks = [t for p in load_pairs() if p.object == "fork" for t in (p.first, p.second)][:12]
    tasks = [t for t in tasks if not read_polarity(t).forbidden]
    assert len(tasks) >= 6
    items = [(t, narrations) for t in tasks]
    for a, b in zip(polarity.check_many(items), sentences.check_many(items), strict=True):
        torch.testing.assert_close(a.p_success, b.p_success)
        assert (a.requirements, a.violated) == (b.requirements, b.violated)


def test_the_naming_pass_reads_the_failed_sentences_under_the_clauses_that_ask_something():
    """Courtesy clauses ("Hello", "Thanks!") are listed among the requirements but never scored or named;
    the goal always is; of a failing episode, only the sentence the task failed is read again."""
    from pathlib import Path

    from models.verifiers.cross_encoder import _requirements
    from models.verifiers.requirements import is_filler, split
    from training.sensitivity import sim_texts

    task = "Hello. Put the fork in the bowl. Handle only, and gently please."
    assert [is_filler(c) for c in split(task).clauses] == [True, False, False, False]
    assert _requirements(task, courtesy=False)[0] == ("Put the fork in the bowl", "Handle only", "gently please")
    polite = "Please, kindly, pick the fork up by the handle and set it softly in the bowl. Thanks!"
    assert _requirements(polite, courtesy=False)[0] == ("pick the fork up by the handle", "set it softly in the bowl")
    assert _requirements(task)[0] == split(task).clauses
    assert _requirements("Thanks. Hello", courtesy=False)[0]  # the goal (the first clause here) stays
    assert not is_filler("so no dropping") and not is_filler("gently please")

    shipped = Path(__file__).resolve().parents[2] / "bundles" / "fork" / "verifier_cross_encoder"
    model = CrossEncoder.load(shipped)
    low, high, tines = (f"{sim_texts('fork', p)[0]} {sim_texts('fork', q)[0]}" for p, q in (
        ("handle_pick", "placed_in_bowl"), ("handle_pick", "dropped_into_bowl"), ("tines_pick", "placed_in_bowl")))
    checked = model.check_many([(task, [low, high, tines])])[0]
    assert checked.requirements == split(task).clauses
    assert checked.violated == [None, "gently please", "Handle only"]
    everything = model.check_many([(task, [low, high, tines])], threshold=1.01)[0].violated
    assert all(v is not None and not is_filler(v) for v in everything)


def test_an_unknown_reading_is_refused_by_name(trained_dir, tiny_bundle, tmp_path):
    out, _ = trained_dir
    with pytest.raises(ValueError, match="requirements"):
        CrossEncoder.load(out, requirements="sideways")
    bundle_dir = Bundle.with_cross_encoder(tiny_bundle, out, tmp_path / "with_ce")
    with pytest.raises(Exception, match="requirements"):
        Bundle.load(bundle_dir, device="cpu", verifier={"kind": "cross_encoder", "requirements": "sideways"})


def test_train_task_verifier_init_starts_from_the_trained_weights(trained_dir):
    """--init: fine-tuning starts from a trained cross-encoder (its scores), the word embeddings frozen as
    a fresh one has them, the head no faster than the encoder."""
    from training.train_task_verifier import CrossEncoderRecipe

    out, model = trained_dir
    recipe = CrossEncoderRecipe("cpu", init=out)
    recipe.model.eval()
    with torch.inference_mode():
        torch.testing.assert_close(recipe.model.logits([TASK] * 2, CANDS), model.logits([TASK] * 2, CANDS))
    assert not any(p.requires_grad for p in recipe.model.encoder.embeddings.parameters())
    assert [g["scale"] for g in recipe.param_groups] == [1.0, 1.0]
    assert [g["scale"] for g in CrossEncoderRecipe("cpu").param_groups] == [1.0, 10.0]


def test_a_step_is_read_after_its_history_and_without_one_exactly_as_alone(trained_dir, tmp_path):
    """An empty history reads the step as before; a history changes what is scored; and only a verifier
    saved as trained on histories says it reads them (the shipped ones read each step alone, so the
    service gives them no history)."""
    from models.verifiers.cross_encoder import with_history

    out, model = trained_dir
    items = [(TASK, CANDS)]
    torch.testing.assert_close(model.judge_many(items, [[]]), model.judge_many(items))
    after = model.judge_many(items, [["The gripper moves away from the cup."]])
    assert not torch.equal(after[0], model.judge_many(items)[0])
    with torch.inference_mode():
        torch.testing.assert_close(after[0], model.logits([with_history(TASK, ["The gripper moves away from the cup."])]
                                                          * 2, CANDS).sigmoid())
    assert not CrossEncoder.load(out).reads_history
    model.reads_history = True
    model.save(tmp_path / "context")
    model.reads_history = False
    assert CrossEncoder.load(tmp_path / "context").reads_history
    assert not CrossEncoder.load(Path(__file__).parents[2] / "bundles/cup" / BUNDLE_DIR).reads_history
