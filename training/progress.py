"""How far each outcome class brings the task: the progress table a bundle carries for steering long
tasks step by step (models.steering weighs each candidate's foreseen progress).

It is read off the labelled demonstrations: in each episode that met its task (a segment labelled
`succeeded`), every plan up to that one still needed some plans to finish. A class's progress is one
minus the plans still needed after a plan of that class, on average, over the most any plan needed
(plus one): the plan that finishes scores 1, a grasp scores above the approach before it, and a
misstep that sends the robot back (a drop, moving away) scores as low as the start. A class seen on the
way to a success in fewer than MIN_EPISODES episodes scores 0: one stray label (a plan that moved away
just before the placement) is no evidence of progress. Like the readout itself, only the narrator's
training episodes count."""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable, Mapping, Sequence

TRUE = frozenset({"1", "true", "yes"})
MIN_EPISODES = 3


def succeeded(segment: Mapping) -> bool:
    return str(segment.get("succeeded", "")).strip().lower() in TRUE


def progress_table(segments: Mapping[str, Sequence[Mapping]], classes: Sequence[str],
                   episodes: Iterable[str] | None = None) -> dict | None:
    """{"classes", "progress" (one per class, in [0, 1]), "episodes" (the succeeded ones it read)} from
    each episode's segments (with category and succeeded), the readout's classes and the episodes to
    read (None: all); None when no episode read met its task."""
    keep = None if episodes is None else set(episodes)
    needed: dict[str, list[int]] = defaultdict(list)
    seen_in: dict[str, set[str]] = defaultdict(set)
    longest, read = 0, 0
    for name, segs in segments.items():
        if keep is not None and name not in keep:
            continue
        done = next((i for i, s in enumerate(segs) if succeeded(s)), None)
        if done is None:
            continue
        read += 1
        longest = max(longest, done)
        for i, s in enumerate(segs[:done + 1]):
            needed[s.get("category", "")].append(done - i)
            seen_in[s.get("category", "")].add(name)
    if not read:
        return None
    progress = [round(1 - sum(needed[c]) / len(needed[c]) / (longest + 1), 4) if len(seen_in[c]) >= MIN_EPISODES
                else 0.0 for c in classes]
    return {"classes": list(classes), "progress": progress, "episodes": read}
