"""The step-history corpus labels a step by the whole episode: a requirement an earlier step fulfilled is
done, one an earlier step broke stays broken, an earlier misstep does not decide; and its items come in
pairs that only the history tells apart."""

from __future__ import annotations

from models.verifiers.cross_encoder import with_history
from training.context_corpus import context_items, fits_after
from training.corpus.outcomes import Outcome
from training.corpus.tasks import Task
from training.corpus.vocabulary import THINGS

BLOCK = THINGS["block"]
HIGH = Outcome("carry", "carry", lifted=True, height="high")
LOW = Outcome("carry", "carry", lifted=True, height="low")
SOME = Outcome("carry", "carry", lifted=True, height="some")
PLACE_LOW = Outcome("place_carried_low", "place", location="target", release="low", height="low")
GRASP = Outcome("grasped", "reach", "middle")
AWAY = Outcome("away", "reach")


def task(*constraints) -> Task:
    return Task("put the block on the goal", BLOCK, "block", "goal", True, list(constraints))


def test_a_high_lift_earlier_lets_a_low_carry_to_the_goal_fit():
    high = task(("carry_high", None))
    assert not fits_after(high, [GRASP], PLACE_LOW)
    assert fits_after(high, [GRASP, HIGH], PLACE_LOW)
    assert fits_after(high, [GRASP, HIGH], LOW)


def test_once_the_block_rose_nothing_fits_keep_it_low():
    low = task(("carry_low", None))
    assert fits_after(low, [GRASP, LOW], PLACE_LOW)
    assert not fits_after(low, [GRASP, SOME], PLACE_LOW)
    assert not fits_after(low, [GRASP, SOME, LOW], LOW)


def test_an_earlier_misstep_does_not_decide_but_the_step_itself_does():
    plain, low = task(), task(("carry_low", None))
    assert fits_after(plain, [AWAY, AWAY], GRASP)
    assert not fits_after(plain, [GRASP], AWAY)
    dropped = Outcome("dropped_carry", "carry", dropped=True)
    assert fits_after(low, [GRASP, dropped, GRASP], LOW)  # a drop sets no carrying height


def test_a_part_touched_earlier_that_the_task_forbids_stays_broken():
    avoid = task(("avoid", "edge"))
    assert not fits_after(avoid, [Outcome("grasped", "reach", "edge")], LOW)
    assert fits_after(avoid, [GRASP], LOW)


def test_items_come_in_pairs_that_only_the_history_tells_apart():
    items = list(context_items("train", 400, 0))
    pairs = [(a, b) for a, b in zip(items, items[1:], strict=False)
             if a.task == b.task and a.narration == b.narration and a.history != b.history]
    assert len(pairs) >= 80  # about half the items are in a pair
    assert all(a.ok != b.ok for a, b in pairs)
    assert 0.25 < sum(i.ok for i in items) / len(items) < 0.75


def test_the_history_joins_the_task_latest_first_each_step_once():
    assert with_history("Place the block. ", []) == "Place the block."
    text = with_history("Place the block.", ["A.", "B.", "A.", "C."])
    assert text == "Place the block. Before this step: C. A. B."
