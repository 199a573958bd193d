"""The verifier's procedural corpus: balanced, contrastive, and the paper's descriptions kept out."""

from __future__ import annotations

import collections
import json
from pathlib import Path

from training.verifier_corpus import choice_items, judge_items

SPECS = Path(__file__).resolve().parents[2] / "sim" / "specs"
PAPER_CLAUSES = ("serve the cup of water to the guest", "handle is covered with oil",
                 "maintaining the sanitation for eating", "maximizing the contact region during grasping")


def test_the_paper_descriptions_are_not_in_the_training_corpus():
    descriptions = {json.loads(p.read_text())["description"] for p in SPECS.glob("*.json")}
    texts = [j.task for j in judge_items("train", 3000, 0)] + [c.task for c in choice_items("train", 500, 0)]
    assert not descriptions & set(texts)
    assert not [t for t in texts if any(clause in t for clause in PAPER_CLAUSES)]


def test_judge_items_are_balanced_and_each_task_is_seen_with_both_answers():
    items = list(judge_items("train", 800, 1))
    assert collections.Counter(j.ok for j in items) == {True: 400, False: 400}
    answers = collections.defaultdict(set)
    for j in items:
        answers[j.task].add(j.ok)
    # a group shows a task with a success and a failure, so the task alone never gives the answer
    assert sum(len(a) == 2 for a in answers.values()) >= 0.9 * len(answers)


def test_the_same_seed_gives_the_same_items_and_splits_differ():
    assert list(judge_items("seen", 50, 3)) == list(judge_items("seen", 50, 3))
    assert [j.task for j in judge_items("seen", 50, 3)] != [j.task for j in judge_items("unseen", 50, 3)]
