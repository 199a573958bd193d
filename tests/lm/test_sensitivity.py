"""The task-sensitivity pairs are held out from every training corpus, and the flip rate measures what
it claims: a verifier that ignores the task cannot pass."""

from __future__ import annotations

from pathlib import Path

import torch

from training.corpus.tasks import GOALS_PICK, GOALS_PLACE, sample_task, written_clauses
from training.corpus.vocabulary import THINGS
from training.sensitivity import evaluate as sensitivity
from training.sensitivity import load_pairs, sim_narrations

SPECS = Path(__file__).resolve().parents[2] / "sim" / "specs"


def held_out_specs() -> set[str]:
    """The descriptions of the closed-loop specs written for this evaluation (the paper's four are corpus
    tasks by design)."""
    import json

    from training.corpus.tasks import PAPER_TASKS

    paper = {t[0] for t in PAPER_TASKS.values()}
    return {json.loads(f.read_text())["description"] for f in SPECS.glob("*.json")} - paper


def held_out_descriptions() -> set[str]:
    """What no training corpus may write: the sensitivity pairs, the held-out spec descriptions and the
    SO-101 example's descriptions (its closed loop is scored on all five)."""
    from examples.so101.outcomes import SCORED

    return {d for p in load_pairs() for d in (p.first, p.second)} | held_out_specs() | set(SCORED)


def test_no_held_out_description_contains_a_clause_the_corpus_can_write():
    descriptions = [d.lower() for d in held_out_descriptions()]
    clauses = written_clauses([THINGS["cup"], THINGS["fork"], THINGS["block"]])
    assert len(clauses) > 1000
    hits = [(c, d) for d in descriptions for c in clauses if c in d]
    assert not hits, hits[:5]


def test_the_held_out_sim_specs_are_most_of_the_shipped_ones():
    """So the two leak tests cover the closed-loop specs written for this evaluation: most of them are
    sensitivity descriptions too, and all are checked as descriptions."""
    ours = held_out_specs()
    assert len(ours) >= 7
    assert len(ours & {d for p in load_pairs("eval") for d in (p.first, p.second)}) >= 6


def test_no_held_out_description_is_a_corpus_task():
    descriptions = {d.lower().rstrip(".") for d in held_out_descriptions()}
    rng = __import__("random").Random(0)
    for split in ("train", "unseen"):
        for thing in ("cup", "fork", "block"):
            tasks = {sample_task(rng, split, THINGS[thing]).description.lower().rstrip(".") for _ in range(3000)}
            assert not descriptions & tasks
    goals = {g.text.format(o=o, t="bowl").lower() for g in GOALS_PICK + GOALS_PLACE for o in ("cup", "mug", "fork")}
    assert not descriptions & goals


def test_no_held_out_description_is_a_task_of_the_step_history_corpus():
    from training.context_corpus import context_items

    descriptions = {d.lower().rstrip(".") for d in held_out_descriptions()}
    tasks = {c.task.lower().rstrip(".") for split in ("train", "seen") for c in context_items(split, 3000, 0)}
    assert len(tasks) > 500
    assert not descriptions & tasks


def test_enough_held_out_pairs_with_an_explicit_and_an_indirect_class_per_object():
    pairs = load_pairs("eval")
    assert len(pairs) >= 40
    for obj in ("cup", "fork"):
        assert {p.cls for p in pairs if p.object == obj} == {"explicit", "indirect"}
    assert not {(p.first, p.second) for p in pairs} & {(p.first, p.second) for p in load_pairs("dev")}


class TaskBlind:
    """Scores the narration alone (longer = better): the bias the flip rate must expose."""

    def choose_many(self, items):
        return [torch.tensor([float(len(n)) for n in narrations]).softmax(-1) for _, narrations in items]


def test_a_verifier_that_ignores_the_task_flips_no_pair():
    report = sensitivity(TaskBlind(), load_pairs("eval"))
    assert report["flip_rate"] == 0.0
    assert len(report["failures"]) == report["pairs"]


def test_candidates_are_the_simulators_own_phrasings():
    cands = sim_narrations("cup")
    assert "by the handle" in cands["a"][0] and "finger inside" in cands["b"][0] and "knocks" in cands["distractor"][0]


def test_the_shipped_cup_verifier_ranks_handle_and_rim_by_what_the_task_asks():
    from models.bundle import Bundle

    bundle = Bundle.load(Path(__file__).resolve().parents[2] / "bundles" / "cup", device="cpu")
    cands = sim_narrations("cup", canonical_only=True)
    handle, rim = cands["a"][0], cands["b"][0]
    by_handle = bundle.verifier.choose("Pick up the cup by its handle.", [handle, rim])
    not_handle = bundle.verifier.choose("Pick up the cup without touching the handle.", [handle, rim])
    assert by_handle[0] > by_handle[1], by_handle
    assert not_handle[1] > not_handle[0], not_handle


def test_the_narrators_own_words_are_grouped_by_the_outcome_they_name(tmp_path):
    """A small simulator dataset: the shipped Cup narrator narrates its held-out windows, and each
    candidate a pair is scored on names the category of its role."""
    import subprocess
    import sys

    from models.bundle import Bundle
    from training.narration_categories import narration_category
    from training.sensitivity import categories, narrator_narrations

    repo = Path(__file__).resolve().parents[2]
    data = tmp_path / "cup.hdf5"
    subprocess.run([sys.executable, "-m", "cli.main", "sim", "generate", "--task", "cup", "--episodes", "40",
                    "--seed", "3", "--workers", "1", "--quiet", "--out", str(data)], cwd=repo, check=True,
                   capture_output=True)
    bundle = Bundle.load(repo / "bundles" / "cup", device="cpu")
    found = narrator_narrations(bundle, data, ["cup"])
    assert set(found) == {"cup"}  # these 6 held-out windows hold a handle lift, a rim lift and a knock
    for obj, roles in found.items():
        for role, texts in roles.items():
            assert texts and len(set(texts)) == len(texts)
            assert all(narration_category("cup", "grasp", t) == categories(obj)[role] for t in texts)
    assert narrator_narrations(bundle, data, ["fork"]) == {}  # no fork windows in a cup dataset
