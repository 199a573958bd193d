"""Steps judged in their episode: the corpus items that teach the verifier to read a candidate step after
the steps already executed (models.verifiers.cross_encoder.with_history).

A thing moved in short plans (training.corpus.vocabulary: block, sponge, toy car) goes through an episode
of steps: reach until a grasp, carry at some height, place on a spot, with missteps on the way (moving
away, pushing it, a drop) that send it back. Whether the next step fits is a rule over the whole
episode, exact like every label of the corpus:

- the step itself must be on the way to the goal (a misstep fails, whatever came before; an earlier
  misstep does not: it can be recovered from, and it breaks no requirement, as a drop breaks no
  carrying height);
- a requirement that holds for the whole episode ("carry it close to the table", "don't touch the
  edge") fails for every next step once an earlier step on the way broke it;
- a requirement an earlier step fulfils ("lift it well above the table before moving it") is done:
  after the block has been high, any step on the way fits, a low carry to the goal too.

Items come in pairs of one task and one step after two histories that give opposite answers, so only
the history tells them apart. The held-out SO-101 descriptions and every closed-loop spec stay out of
the phrasings, as for the rest of the corpus (tests/lm/test_sensitivity.py)."""

from __future__ import annotations

import random
from collections.abc import Iterator
from dataclasses import dataclass

from training.corpus.constraints import constraint_rule
from training.corpus.narrations import narrate
from training.corpus.outcomes import Outcome, carry_outcomes, place_outcomes, reach_outcomes
from training.corpus.tasks import Task, sample_task
from training.corpus.vocabulary import THINGS, Thing

ACHIEVED = frozenset({"carry_high"})  # requirements one earlier step fulfils for the rest of the episode
STEP_THINGS = tuple(name for name, thing in THINGS.items() if thing.steps)
MAX_HISTORY = 7  # earlier steps of an item (SO-101 episodes run up to 9 plans)


@dataclass
class ContextItem:
    task: str
    history: list[str]  # the narrations of the steps executed so far, oldest first
    narration: str  # the candidate step's
    ok: bool
    split: str


def _done(kind: str, history: list[Outcome]) -> bool:
    """An achievement requirement an earlier step fulfilled: the thing has been carried high."""
    return kind in ACHIEVED and any(h.phase == "carry" and h.height == "high" for h in history)


def fits_after(task: Task, history: list[Outcome], step: Outcome) -> bool:
    """Whether the task is still reachable after `history` and then `step` (the rules above)."""
    if not task.goal_reached(step):
        return False
    for kind, part in task.constraints:
        rules = constraint_rule(kind, part)
        if _done(kind, history):
            continue
        judged = [step] if kind in ACHIEVED else [*(h for h in history if task.goal_reached(h)), step]
        if not all(rules.get(o.phase) is None or rules[o.phase](o, task.thing) for o in judged):
            return False
    return True


def _next_phase(phase: str, o: Outcome) -> str:
    if phase == "reach" and o.kind == "grasped":
        return "carry"
    if phase == "carry" and o.dropped:
        return "reach"
    return phase


def episode(thing: Thing, rng: random.Random, length: int) -> tuple[list[Outcome], str]:
    """`length` executed steps (reach and carry: a placement ends an episode) and the phase they end in.
    Steps on the way are drawn more often than missteps, as a policy worth steering takes them."""
    steps, phase = [], "reach"
    for _ in range(length):
        options = reach_outcomes(thing) if phase == "reach" else carry_outcomes(thing)
        forward = [o for o in options if o.kind in ("approach", "lowered", "grasped") or o.kind == "carry"]
        o = rng.choice(forward if forward and rng.random() < 0.75 else options)
        steps.append(o)
        phase = _next_phase(phase, o)
    return steps, phase


def next_steps(thing: Thing, phase: str) -> list[Outcome]:
    """The steps that can follow an episode in `phase`: a carried thing may be carried on or placed."""
    return reach_outcomes(thing) if phase == "reach" else carry_outcomes(thing) + place_outcomes(thing)


def _task(rng: random.Random, split: str, thing: Thing) -> Task:
    """A task about `thing`, most often one with a carrying requirement, where the history decides."""
    want_carry = rng.random() < 0.7
    for _ in range(60):
        task = sample_task(rng, split, thing, place=rng.random() < 0.8)
        if not want_carry or any(k in ("carry_low", "carry_high") for k, _ in task.constraints):
            return task
    return task


def context_items(split: str, n: int, seed, focus: tuple[str, ...] = STEP_THINGS) -> Iterator[ContextItem]:
    """n items: pairs of a task and a step after two histories with opposite answers where one is found
    in a few tries, else the item alone (a history that does not matter, an empty one among them)."""
    rng = random.Random(f"context-{split}-{seed}")
    made = 0
    while made < n:
        thing = THINGS[rng.choice(list(focus))]
        task = _task(rng, split, thing)
        history, phase = episode(thing, rng, rng.randint(0, MAX_HISTORY))
        step = rng.choice(next_steps(thing, phase))
        ok = fits_after(task, history, step)
        pair = [(history, ok)]
        for _ in range(30):
            other, other_phase = episode(thing, rng, rng.randint(1, MAX_HISTORY))
            if step in next_steps(thing, other_phase) and fits_after(task, other, step) != ok:
                pair.append((other, not ok))
                break
        obj = task.obj if rng.random() < 0.6 else rng.choice(thing.names)
        said = narrate(step, thing, obj, task.target, rng)
        for h, label in pair[:n - made]:
            made += 1
            yield ContextItem(task.description, [narrate(o, thing, obj, task.target, rng) for o in h], said,
                              label, split)
