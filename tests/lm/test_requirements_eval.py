"""The requirement items are held out from every training corpus, their labels follow the rules they
state, and the evaluation measures what it claims: a verifier that ignores the task, or reads one
requirement and ignores the rest, cannot pass."""

from __future__ import annotations

import itertools
import random
from pathlib import Path

import pytest
import torch

from models.verifiers.requirements import split
from training.corpus.items import contrast_groups, judge_items, requirement_items
from training.corpus.tasks import GOALS_PICK, GOALS_PLACE, sample_task, written_clauses
from training.corpus.vocabulary import THINGS
from training.requirements_eval import (
    KINDS,
    VIEWS,
    Item,
    evaluate,
    load_items,
    sim_candidates,
    verdict,
)
from training.sensitivity import load_pairs

REPO = Path(__file__).resolve().parents[2]


def _training_tasks(n: int = 4000) -> set[str]:
    """The task descriptions the cross-encoder's training streams draw (train_task_verifier's mix)."""
    tasks = {g.task_a.lower() for g in itertools.islice(contrast_groups("train", n, 0, ("cup", "fork"), 0.5), n)}
    tasks |= {g.task_b.lower() for g in itertools.islice(contrast_groups("train", n, 1), n)}
    tasks |= {j.task.lower() for j in itertools.islice(judge_items("train", n, 0), n)}
    tasks |= {j.task.lower() for j in itertools.islice(requirement_items("train", n, 0, ("cup", "fork"), 0.5), n)}
    rng = random.Random(0)
    tasks |= {sample_task(rng, "train", THINGS[t]).description.lower() for t in ("cup", "fork") for _ in range(2000)}
    return tasks


def _goal_phrasings() -> set[str]:
    return {g.text.format(o=o, t="bowl").lower() for g in GOALS_PICK + GOALS_PLACE for o in ("cup", "mug", "fork")}


def test_no_item_contains_a_clause_the_corpus_can_write():
    texts = [i.text.lower() for i in load_items()]
    clauses = written_clauses([THINGS["cup"], THINGS["fork"]])
    hits = [(c, t) for t in texts for c in clauses if c in t]
    assert not hits, hits[:5]


def test_no_item_and_no_requirement_clause_of_one_enters_training():
    """What the training streams draw never contains an item, nor a clause of one other than (a piece of)
    the goals every instruction shares with the corpus ("pick up the cup", "into the bowl")."""
    tasks = _training_tasks()
    assert len(tasks) > 5000
    goals = _goal_phrasings()
    items = load_items()
    assert not {i.text.lower().rstrip(".") for i in items} & {t.rstrip(".") for t in tasks}
    clauses = {c.lower() for i in items for c in split(i.text).clauses if len(c.split()) >= 3}
    clauses = {c for c in clauses if not any(c in g for g in goals)}
    hits = [(c, t) for c in clauses for t in tasks if c in t]
    assert not hits, hits[:5]


def test_items_are_not_sensitivity_pairs_and_the_splits_do_not_overlap():
    pairs = {d for p in load_pairs() for d in (p.first, p.second)}
    items = load_items()
    assert not {i.text for i in items} & pairs
    dev, held_out = load_items("dev"), load_items("eval")
    assert not {i.text for i in dev} & {i.text for i in held_out}
    for obj in ("cup", "fork"):
        assert {i.kind for i in held_out if i.object == obj} == set(KINDS)
        assert {i.cls for i in held_out if i.object == obj} == {"explicit", "indirect"}
    assert len(held_out) >= 40 and len(dev) >= 12


def test_labels_follow_the_stated_rules():
    item = next(i for i in load_items("eval") if i.text.startswith("Put the fork in the bowl. Handle only"))
    by_name = {b.name: b for b in VIEWS["fork"]["episode"]}
    assert verdict(item, by_name["handle_pick+placed_in_bowl"], "episode") == "fulfils"
    assert verdict(item, by_name["handle_pick+dropped_into_bowl"], "episode") == "violates"  # not gently
    assert verdict(item, by_name["tines_pick+placed_in_bowl"], "episode") == "violates"  # not the handle
    assert verdict(item, by_name["handle_pick+bounced_out"], "episode") == "fails"  # not in the bowl
    picks = {b.name: b for b in VIEWS["fork"]["pick"]}
    assert verdict(item, picks["handle_pick"], "pick") == "fulfils"  # the release is not judged at the pick
    places = {b.name: b for b in VIEWS["fork"]["place"]}
    assert verdict(item, places["dropped_into_bowl"], "place") == "violates"


def test_a_bad_rule_is_refused_by_name(tmp_path, monkeypatch):
    import training.requirements_eval as req

    bad = tmp_path / "items.json"
    bad.write_text('{"items": [{"object": "cup", "split": "dev", "kind": "negation", "class": "explicit", '
                   '"text": "t", "requires": ["colour=red"]}]}')
    monkeypatch.setattr(req, "ITEMS_FILE", bad)
    with pytest.raises(ValueError, match="colour=red"):
        req.load_items()
    with pytest.raises(ValueError, match="split"):
        load_items("test")


class TaskBlind:
    """Scores the narration alone (longer = better)."""

    choice_from_judge = True

    def judge_many(self, items):
        return [torch.tensor([len(n) / 300 for n in narrations]) for _, narrations in items]


def test_a_verifier_that_ignores_the_task_fails():
    items = load_items("eval")
    blind = evaluate(TaskBlind(), items, {obj: sim_candidates(obj) for obj in VIEWS}, combinations=2)
    assert blind["accuracy"] < 0.6
    assert min(blind["violations_rejected"], blind["fulfilling_accepted"]) < 0.6


def test_the_report_counts_every_kind_and_view(tmp_path):
    items = [Item("fork", "dev", "two_requirements", "explicit", "Put the fork in the bowl. Handle only, gently.",
                  ("part=handle", "release=low"))]
    report = evaluate(TaskBlind(), items, {"fork": sim_candidates("fork")}, combinations=3)
    assert set(report["by_view"]) == {"fork:episode", "fork:pick", "fork:place"}
    assert report["items"] == 1 and report["by_kind"]["two_requirements"]["n"] == 3
    assert not report["missing"]
