"""The items built from tasks and narrated outcomes: candidate sets to choose from, single behaviours to
judge, contrast groups (only the task tells two behaviours apart) and requirement groups (every one of
two requirements counts), for training and evaluation."""

from __future__ import annotations

import random
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

from training.corpus.narrations import narrate
from training.corpus.outcomes import Outcome, carry_outcomes, pick_outcomes, place_outcomes, reach_outcomes
from training.corpus.tasks import Task, paper_task, sample_task
from training.corpus.vocabulary import THINGS, Thing


@dataclass
class ChoiceItem:
    task: str
    narrations: list[str]
    good: list[int]  # indices of the candidates that fulfil the task
    split: str
    source: str


@dataclass
class JudgeItem:
    task: str
    narration: str
    ok: bool
    split: str
    source: str


def _narrated_name(task: Task, rng: random.Random) -> str:
    """Narrations need not use the task's word for the object ("a cup" in the task, "the mug" in the
    narration), as the simulator's narrations do not."""
    return task.obj if rng.random() < 0.6 else rng.choice(task.thing.names)


def _outcomes(task: Task, phase: str) -> list[Outcome]:
    return {"reach": reach_outcomes, "pick": pick_outcomes, "carry": carry_outcomes,
            "place": place_outcomes}[phase](task.thing)


def _candidates(task: Task, rng: random.Random, k: int, phase: str) -> ChoiceItem | None:
    outcomes = _outcomes(task, phase)
    good = [o for o in outcomes if task.success(o)]
    bad = [o for o in outcomes if not task.success(o)]
    if not good or not bad:
        return None
    n_good = rng.randint(1, max(1, min(len(good), k - 1, 2 if rng.random() < 0.8 else 3)))
    n_bad = min(k - n_good, len(bad))
    # the constraint violations go in first: a clumsy failure (a drop, a miss) is easy to reject
    # without reading the task, and a verifier trained on those alone ignores the constraints
    hard = [o for o in bad if task.goal_reached(o)]
    rng.shuffle(hard)
    easy = [o for o in bad if o not in hard]
    picked = rng.sample(good, n_good) + hard[:n_bad] + rng.sample(easy, max(0, n_bad - len(hard)))
    rng.shuffle(picked)
    narrations = [narrate(o, task.thing, _narrated_name(task, rng), task.target, rng) for o in picked]
    return ChoiceItem(task.description, narrations, [i for i, o in enumerate(picked) if task.success(o)],
                      task.split, task.source)


def _phase(task: Task, rng: random.Random) -> str:
    if task.thing.steps:  # a thing moved in short plans is judged one step at a time
        return rng.choice(("reach", "carry", "place") if task.place else ("reach", "carry"))
    return "place" if task.place and rng.random() < 0.5 else "pick"


def choice_items(split: str, n: int, seed: int, k_range: tuple[int, int] = (2, 6)) -> Iterator[ChoiceItem]:
    rng = random.Random(f"choice-{split}-{seed}")
    made = 0
    while made < n:
        task = sample_task(rng, split)
        item = _candidates(task, rng, rng.randint(*k_range), _phase(task, rng))
        if item:
            made += 1
            yield item


def _judged(task: Task, o: Outcome, ok: bool, rng: random.Random) -> JudgeItem:
    return JudgeItem(task.description, narrate(o, task.thing, _narrated_name(task, rng), task.target, rng), ok,
                     task.split, task.source)


def _focused(rng: random.Random, focus: Sequence[str], focus_rate: float) -> Thing | None:
    """One of the `focus` things `focus_rate` of the time, else None (any thing)."""
    return THINGS[rng.choice(list(focus))] if focus and rng.random() < focus_rate else None


def judge_items(split: str, n: int, seed: int, focus: Sequence[str] = (), focus_rate: float = 0.0
                ) -> Iterator[JudgeItem]:
    """Balanced success/failure narrations in contrasting groups, so that neither the narration nor the
    task alone gives the answer away: under one task a success and a failure, most often a constraint
    violation (a clumsy failure, a drop or a miss, is easy to reject without reading the task); then
    that same violating behaviour under another task about the same object, which it fulfils, with a
    failure of that task. `focus`, `focus_rate` as for contrast_groups."""
    rng = random.Random(f"judge-{split}-{seed}")
    made = 0
    while made < n:
        task = sample_task(rng, split, _focused(rng, focus, focus_rate))
        phase = _phase(task, rng)
        outcomes = _outcomes(task, phase)
        good = [o for o in outcomes if task.success(o)]
        bad = [o for o in outcomes if not task.success(o)]
        if not good or not bad:
            continue
        hard = [o for o in bad if task.goal_reached(o)]
        o_bad = rng.choice(hard if hard and rng.random() < 0.75 else bad)
        group = [_judged(task, rng.choice(good), True, rng), _judged(task, o_bad, False, rng)]
        for _ in range(20):  # another task on the same object that this behaviour fulfils
            other = sample_task(rng, split, task.thing)
            if phase == "place" and not other.place or not other.success(o_bad):
                continue
            fails = [o for o in _outcomes(other, phase) if not other.success(o)]
            if fails:
                group += [_judged(other, o_bad, True, rng), _judged(other, rng.choice(fails), False, rng)]
                break
        for item in group[:n - made]:
            made += 1
            yield item


def paper_choice_items(name: str, n: int, seed: int, k: int = 6) -> list[ChoiceItem]:
    """Candidate sets for one of the paper's descriptions (never in the training corpus)."""
    rng = random.Random(f"paper-{name}-{seed}")
    task = paper_task(name)
    items = []
    while len(items) < n:
        item = _candidates(task, rng, rng.randint(2, k), _phase(task, rng))
        if item:
            items.append(item)
    return items


@dataclass
class ContrastGroup:
    """Two tasks about the same object and two behaviours that both reach its goal: `first` fulfils
    task_a and violates task_b, `second` the other way round. Only the task tells them apart, so a
    verifier that ignores the task cannot score above chance on these."""
    task_a: str
    task_b: str
    first: str
    second: str
    split: str


def contrast_groups(split: str, n: int, seed: int, focus: Sequence[str] = (), focus_rate: float = 0.0
                    ) -> Iterator[ContrastGroup]:
    """`focus`: things drawn `focus_rate` of the time (the rest from all THINGS), to spend more of a
    short training run on the objects a deployment handles."""
    rng = random.Random(f"contrast-{split}-{seed}")
    made = 0
    while made < n:
        task = sample_task(rng, split, _focused(rng, focus, focus_rate))
        phase = _phase(task, rng)
        reached = [o for o in _outcomes(task, phase) if task.goal_reached(o)]
        good = [o for o in reached if task.success(o)]
        bad = [o for o in reached if not task.success(o)]
        if not good or not bad:
            continue
        x, y = rng.choice(good), rng.choice(bad)
        for _ in range(30):  # another task on the same object that wants y and not x
            other = sample_task(rng, split, task.thing)
            if (phase != "place" or other.place) and other.success(y) and not other.success(x):
                first, second = (narrate(o, task.thing, _narrated_name(task, rng), task.target, rng) for o in (x, y))
                made += 1
                yield ContrastGroup(task.description, other.description, first, second, split)
                break


def _task_with(rng: random.Random, split: str, thing: Thing, place: bool, constraint: tuple[str, str | None],
               tries: int = 80) -> Task | None:
    """A task of one constraint, this one, about `thing` (a fresh phrasing), or None."""
    for _ in range(tries):
        task = sample_task(rng, split, thing, 1, place)
        if task.constraints == [constraint]:
            return task
    return None


def requirement_groups(split: str, seed: int, focus: Sequence[str] = (), focus_rate: float = 0.0
                       ) -> Iterator[list[tuple[Task, Outcome, bool]]]:
    """Every requirement counts: a task with two constraints (A and B), a behaviour that fulfils both
    (a success) and goal-reaching behaviours that break one of them (failures, whichever one they
    break). Where one behaviour x fulfils A and breaks B and another y the reverse, the group adds them
    under A alone and under B alone (x succeeds under A, y under B; each fails the other), so that a
    verifier that reads one requirement and ignores the other cannot fit the group. (task, behaviour,
    fulfils) rows, endlessly."""
    rng = random.Random(f"requirements-{split}-{seed}")
    while True:
        task = sample_task(rng, split, _focused(rng, focus, focus_rate), 2, rng.random() < 0.5)
        reached = [o for o in _outcomes(task, _phase(task, rng)) if task.goal_reached(o)]
        good = [o for o in reached if task.success(o)]
        single = [Task("", task.thing, task.obj, task.target, task.place, [c]) for c in task.constraints]
        breaks = {o: tuple(not s.success(o) for s in single) for o in reached if not task.success(o)}
        x = [o for o, b in breaks.items() if b == (False, True)]  # fulfils A, breaks B
        y = [o for o, b in breaks.items() if b == (True, False)]
        if not breaks or not good and not (x and y):
            continue
        bad = sorted(breaks, key=lambda o: (sum(breaks[o]), rng.random()))[:2]  # one requirement broken first
        group = [(task, rng.choice(good), True)] if good else []
        group += [(task, o, False) for o in bad]
        if x and y:
            x, y = rng.choice(x), rng.choice(y)
            a, b = (_task_with(rng, split, task.thing, task.place, c) for c in task.constraints)
            if a and b:
                group += [(a, x, True), (a, y, False), (b, y, True), (b, x, False)]
        yield group


def requirement_items(split: str, n: int, seed: int, focus: Sequence[str] = (), focus_rate: float = 0.0
                      ) -> Iterator[JudgeItem]:
    """The rows of requirement_groups, narrated: n judge items."""
    rng = random.Random(f"requirement-narrations-{split}-{seed}")
    made = 0
    for group in requirement_groups(split, seed, focus, focus_rate):
        for task, o, ok in group[:n - made]:
            made += 1
            yield _judged(task, o, ok, rng)
        if made >= n:
            return
