"""Choice items from a simulated dataset, for `forewarn eval choice --data`: the candidates are the
dataset's own ground-truth narrations, labelled by the shipped task specs' success rules."""

from __future__ import annotations

import random
from pathlib import Path

from sim.spec import shipped_specs
from training.corpus.items import ChoiceItem
from training.data import dataset_info, load_episodes


def spec_choice_items(data: Path, n: int, seed: int, k_range: tuple[int, int] = (2, 6)) -> dict[str, list]:
    """Per shipped sim spec of the dataset's task: choice items whose candidates are real ground-truth
    narrations of the dataset's segments, labelled by the spec's success rule. A candidate is
    acceptable when the rule is not already false on the fields known after its phase (a good pick
    still needs a good place); place-phase candidates come from episodes whose pick was acceptable,
    as at the second steering point of an episode."""
    task = (dataset_info(data).get("env_args") or {}).get("task", "")
    segments = [(ep.name, seg) for ep in load_episodes(data) for seg in ep.segments]
    out = {}
    for spec in shipped_specs(task):
        rng = random.Random(f"sim-{spec.name}-{seed}")
        ok = {(name, seg["start"]): spec.evaluate(seg["outcome"]) is not False for name, seg in segments}
        first_ok = {name for name, seg in segments if seg["start"] == 0 and ok[(name, 0)]}
        by_phase: dict[str, list] = {}
        for name, seg in segments:
            if seg["start"] == 0 or name in first_ok:
                by_phase.setdefault(seg["phase"], []).append((seg, ok[(name, seg["start"])]))
        items = []
        for _ in range(100 * n):
            if len(items) == n:
                break
            pool = by_phase[rng.choice(sorted(by_phase))]
            cands = rng.sample(pool, min(rng.randint(*k_range), len(pool)))
            good = [i for i, (_, accepted) in enumerate(cands) if accepted]
            if good and len(good) < len(cands) and len({c["narration"] for c, _ in cands}) == len(cands):
                items.append(ChoiceItem(spec.description, [c["narration"] for c, _ in cands], good, spec.split,
                                        spec.name))
        out[spec.name] = items
    return out
