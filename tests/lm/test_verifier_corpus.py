"""The verifier's procedural corpus: balanced, contrastive, and the paper's descriptions kept out."""

from __future__ import annotations

import collections
import itertools
import json
from pathlib import Path

from training.corpus.items import choice_items, contrast_groups, judge_items, requirement_groups, requirement_items
from training.corpus.tasks import CONSTRAINTS, Task
from training.corpus.vocabulary import THINGS, user_words

SPECS = Path(__file__).resolve().parents[2] / "sim" / "specs"
PAPER_CLAUSES = ("serve the cup of water to the guest", "handle is covered with oil",
                 "maintaining the sanitation for eating", "maximizing the contact region during grasping")


def test_the_paper_descriptions_are_not_in_the_training_corpus():
    descriptions = {json.loads(p.read_text())["description"] for p in SPECS.glob("*.json")}
    texts = [j.task for j in judge_items("train", 3000, 0)] + [c.task for c in choice_items("train", 500, 0)]
    texts += [r.task for r in requirement_items("train", 3000, 0, ("cup", "fork"), 0.5)]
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


def _labelled(items):
    """task -> {narration: ok} (one narration may appear twice under its task: it gets one answer)."""
    out = collections.defaultdict(dict)
    for j in items:
        assert out[j.task].setdefault(j.narration, j.ok) == j.ok
    return out


def test_requirement_items_fail_a_behaviour_that_breaks_either_requirement():
    items = list(requirement_items("train", 1200, 0, ("cup", "fork"), 0.5))
    assert len(items) == 1200
    answers = _labelled(items)
    two = [t for t in answers if len({j.ok for j in items if j.task == t}) == 2]
    # under every task of two requirements a success and a failure: the task alone never gives the answer
    assert len(two) >= 0.6 * len(answers)
    assert 0.3 < sum(j.ok for j in items) / len(items) < 0.6
    # groups where one behaviour fulfils requirement A and breaks B and another the reverse: each is right
    # under its requirement alone and wrong under the other and under both
    groups = list(itertools.islice(requirement_groups("train", 0, ("cup", "fork"), 0.5), 400))
    split_ab = [g for g in groups if len(g[-1][0].constraints) == 1]
    assert len(split_ab) >= 0.15 * len(groups)
    for g in groups:
        assert all(task.success(o) == ok for task, o, ok in g)
        both = g[0][0]
        assert len(both.constraints) == 2 and all(t is both for t, _, _ in g[:len(g) - 4 * (g in split_ab)])
    for g in split_ab:
        (a, x, _), (_, y, _), (b, _, _) = g[-4], g[-3], g[-2]
        assert a.constraints + b.constraints == g[0][0].constraints
        assert not g[0][0].success(x) and not g[0][0].success(y)


def test_requirement_labels_follow_every_constraint():
    """Re-derive each label: a failure under a two-constraint task is one that a task of either
    constraint alone fails, or that misses the goal."""
    import random

    from training.corpus.items import _outcomes
    from training.corpus.tasks import sample_task

    rng = random.Random(5)
    for _ in range(300):
        task = sample_task(rng, "train", None, 2, rng.random() < 0.5)
        assert len(task.constraints) == 2
        phases = ("reach", "carry", "place") if task.thing.steps else ("pick", "place")
        for phase in phases if task.place else phases[:-1]:
            for o in _outcomes(task, phase):
                alone = [Task("", task.thing, task.obj, task.target, task.place, [c]).success(o)
                         for c in task.constraints]
                assert task.success(o) == (task.goal_reached(o) and all(alone))


def test_a_thing_moved_in_short_plans_is_judged_step_by_step():
    """A block's steps: the approach and a grasp fit any task they do not break, open jaws that stay
    open fit none, carrying height counts only where the task asks for it (a lift just started fits
    either height, one still rising only high, a block carried low to its spot fails "high" and one
    carried a little way up fails both), and its target is a spot."""
    import random

    from training.corpus.items import _phase
    from training.corpus.narrations import narrate
    from training.corpus.outcomes import carry_outcomes, place_outcomes, reach_outcomes
    from training.corpus.tasks import sample_task

    block = THINGS["block"]
    plain, low, high, not_edge = (Task("", block, "block", "goal", True, c) for c in (
        [], [("carry_low", None)], [("carry_high", None)], [("avoid", "edge")]))
    reach = {(o.kind, o.part): o for o in reach_outcomes(block)}
    carry = {o.height or o.kind: o for o in carry_outcomes(block)}
    for task in (plain, low, high, not_edge):
        assert task.success(reach["approach", None]) and task.success(reach["grasped", "middle"])
        assert not any(task.success(reach[k, None]) for k in ("away", "blocked", "pushed", "stays_open"))
        assert not task.success(carry["dropped_carry"])
    heights = ("low", "some", "high", "starting", "rising")
    assert [plain.success(carry[h]) for h in heights] == [True, True, True, True, True]
    assert [low.success(carry[h]) for h in heights] == [True, False, False, True, False]
    assert [high.success(carry[h]) for h in heights] == [False, False, True, True, True]
    place = {o.kind: o for o in place_outcomes(block)}
    assert [tuple(t.success(place[k]) for k in ("place_carried_low", "place_carried_some", "set_down_held"))
            for t in (plain, low, high)] == [(True, True, True), (True, False, True), (False, False, True)]
    assert not not_edge.success(reach["grasped", "edge"]) and not not_edge.success(reach["lowered", "edge"])
    rng = random.Random(0)
    tasks = [sample_task(rng, "train", block, None, True) for _ in range(100)]
    assert {_phase(t, rng) for t in tasks} == {"reach", "carry", "place"}
    assert all(t.target in ("goal", "goal marker", "green square", "marked spot", "target mat", "red circle")
               for t in tasks)
    placed = [narrate(o, block, "block", "goal", rng) for o in place_outcomes(block) for _ in range(10)]
    assert not [n for n in placed if " in the goal" in n or "into the goal" in n]
    # the two carrying constraints never meet in one task, and neither is asked of a cup
    both = [t for t in (sample_task(rng, "train", block, 2) for _ in range(300)) if len(t.constraints) == 2]
    assert both and not [t for t in both if {k for k, _ in t.constraints} == {"carry_low", "carry_high"}]
    assert not [t for t in (sample_task(rng, "train", THINGS["cup"], 2) for _ in range(300))
                if {"carry_low", "carry_high"} & {k for k, _ in t.constraints}]


def test_no_task_requires_and_forbids_the_same_part():
    import random

    from training.corpus.tasks import sample_task

    rng = random.Random(3)
    for _ in range(2000):
        cons = sample_task(rng, "train", None, 2).constraints
        assert not {("avoid", part) for kind, part in cons if kind == "require"} & set(cons), cons


def test_tasks_say_the_users_words_for_parts_and_negate_requirements():
    texts = " ".join(j.task.lower() for j in requirement_items("train", 3000, 2, ("cup", "fork"), 0.5))
    for word in ("ear", "loop", "prongs", "lip", "brim"):
        assert f" {word}" in texts, word
    assert "ear" in user_words(THINGS["cup"], "handle") and "ear" not in user_words(THINGS["fork"], "handle")
    negations = [t.text for t in CONSTRAINTS["avoid"] + CONSTRAINTS["gentle"] + CONSTRAINTS["upright"]]
    for lead in ("keep off", "never", "without", "avoid", "not ", "don't"):
        assert any(lead in t for t in negations), lead


def test_focus_draws_judge_items_and_contrast_groups_about_the_focus_things_only():
    """--focus on a verifier run: its judge items and contrast groups (and the validation drawn with
    focus_rate 1) are about those things; without a focus the streams draw from every thing."""
    block, sponge = THINGS["block"], THINGS["sponge"]

    def about(text, thing):
        return any(name in text.lower() for name in thing.names)

    judged = list(judge_items("unseen", 40, 0, ("block", "sponge"), 1.0))
    grouped = list(contrast_groups("unseen", 20, 0, ("block",), 1.0))
    assert all(about(j.task, block) or about(j.task, sponge) for j in judged)
    assert {about(j.task, block) for j in judged} == {True, False}  # both focus things drawn
    assert all(about(g.task_a, block) and about(g.task_b, block) for g in grouped)
    anything = list(judge_items("unseen", 40, 0))
    assert not all(about(j.task, block) or about(j.task, sponge) for j in anything)
