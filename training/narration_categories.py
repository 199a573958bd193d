"""The outcome category a narration names: keyword rules that map a narration to one of the
simulator's outcome-category labels (sim/tasks/*: "handle_lift", "tines_pick", ...), and for a user's
own data, which has no rules, the category of the most similar labelled narration. Narration GT
accuracy (a narration is correct when it names its segment's true category), the narrator's model
selection, the sensitivity eval's narrator candidates and the latency bench's same-outcome counts all
read it."""

from __future__ import annotations

import difflib
import re
from collections.abc import Callable, Sequence

# Ordered (category, pattern) rules per task: the first match wins, so failures that mention a part
# ("lifts the cup by the handle but it slips out") are tested before the successes that name it.
_CATEGORY_RULES: dict[str, list[tuple[str, str]]] = {
    "cup": [
        ("knocked_over", r"knock|tips? it over|knocked down|lying on the table|onto its side"),
        ("tipped_in_grasp", r"swings sideways|hangs on its side|would spill|rotates in the fingers"),
        ("dropped", r"slips out|\bloses it|drops to the table|falls back"),
        ("grasp_failed", r"misses|does not hold|comes up empty|fails to"),
        ("rim_lift", r"\brim\b|\blip\b|finger (goes )?inside|inner surface"),
        ("handle_lift", r"handle"),
        ("body_lift", r"\bbody\b|\bwall\b|outside of the cup"),
    ],
    "fork_pick": [
        ("pick_failed", r"fails to pick|misses|comes up empty"),
        ("tines_pick", r"\b(by|on) (the |its )?(fork's )?(wide )?tines\b"),
        ("handle_pick", r"handle"),
    ],
    "fork_place": [
        ("nothing_to_place", r"empty gripper|nothing in the gripper|nothing is placed"),
        ("dropped_in_transit", r"while carrying|before the robot reaches|slips out of the gripper"),
        ("not_released", r"keeps holding"),
        ("bounced_out", r"bounces out|falls out of it"),
        ("missed_bowl", r"next to the bowl|beside the bowl|lands on the table instead"),
        ("dropped_into_bowl", r"\bhigh\b.*(lands in|drops into|into the bowl)|from \d+ cm high"),
        ("placed_in_bowl", r"rests in the bowl|stays in the bowl|lets go gently|releases it low"),
    ],
}


def narration_category(task: str, phase: str, narration: str) -> str | None:
    """The outcome category a narration names (None if it names none). `task`/`phase` as in the
    dataset: ("cup", "grasp"), ("fork", "pick"), ("fork", "place")."""
    rules = _CATEGORY_RULES.get(task) or _CATEGORY_RULES.get(f"{task}_{phase}")
    if rules is None:
        raise ValueError(f"task: no category rules for {task!r} phase {phase!r}")
    text = narration.lower()
    return next((cat for cat, pattern in rules if re.search(pattern, text)), None)


def has_rules(task: str) -> bool:
    return task in _CATEGORY_RULES or any(k.startswith(f"{task}_") for k in _CATEGORY_RULES)


def categoriser(task: str, narrations: Sequence[str], categories: Sequence[str]) -> Callable[[str, str], str | None]:
    """(phase, narration) -> category: the task's keyword rules, or for a task without any (a user's
    robot) the category of the labelled narration (`narrations`, `categories`) nearest to the text."""
    if has_rules(task):
        return lambda phase, text: narration_category(task, phase, text)
    label = dict(zip(narrations, categories, strict=True))
    vocabulary = sorted(label)

    def nearest(phase: str, text: str) -> str:
        text = text.lower()
        return label[max(vocabulary, key=lambda v: difflib.SequenceMatcher(None, text, v.lower()).ratio())]

    return nearest
