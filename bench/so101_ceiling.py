"""The SO-101 closed loop's ceilings: each decision's candidate plans are executed from a copy of the
simulator's state and narrated with the truth (examples/so101/outcomes.py), so no world model and no
narrator stand between a plan and its narration. Choosers:

  fits      a random candidate whose step leaves the description reachable (STEP_FITS), else a random one
  verifier  the candidate whose true narration a cross-encoder judges best, as the service chooses
            (the policy's first sample when none reaches the threshold, as SteeredPolicy falls back)

`fits` bounds what judging steps by whether they fit can do with this base policy; `verifier` is the
verifier stage's closed loop with perfect narrations. A diagnosis, never a selection.

    python -m bench.so101_ceiling --cross-encoder runs/ce_block/verifier --name block_finetune
"""

from __future__ import annotations

import argparse
import json
from collections import Counter
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from examples.so101.env import So101
from examples.so101.outcomes import DESCRIPTIONS, NARRATIONS, STEP_FITS, segment_category
from examples.so101.policy import ModePolicy
from examples.so101.run import episode

RESULTS = Path(__file__).parent / "results"


def true_steps(env: So101, plans: np.ndarray) -> list[str]:
    """The category of each plan, executed from the current state (restored afterwards)."""
    snap = env.snapshot()
    steps = []
    for plan in plans:
        steps.append(segment_category(env.execute(plan, render=False)[1]))
        env.restore(snap)
    return steps


def closed_loop(description: str, chooser: str, p_success: dict[str, float] | None, trials: int, samples: int,
                seed: int, threshold: float = 0.5) -> dict:
    env = So101(seed=seed)
    policy = ModePolicy(env, seed=seed)
    rng = np.random.default_rng(seed)
    picked, results = Counter(), []

    def choose(_observation) -> np.ndarray:
        plans = policy.sample(samples)
        steps = true_steps(env, plans)
        if chooser == "fits":
            fitting = [i for i, s in enumerate(steps) if s in STEP_FITS[description]]
            i = int(rng.choice(fitting)) if fitting else int(rng.integers(len(plans)))
        else:
            p = [p_success[s] for s in steps]
            i = int(np.argmax(p)) if max(p) >= threshold else 0
        picked[f"{policy.candidates[i][0]}->{steps[i]}"] += 1
        return plans[i]

    try:
        for _ in tqdm(range(trials), desc=f"{chooser}: {description[:40]}", leave=False):
            states, _ = episode(env, policy, choose, see=False)
            results.append(bool(DESCRIPTIONS[description](states)))
    finally:
        env.close()
    return {"success_rate": sum(results) / trials, "successes": sum(results), "trials": trials,
            "picked": dict(picked.most_common())}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cross-encoder", type=Path, help="a cross-encoder directory; without it only `fits` runs")
    p.add_argument("--name", required=True, help="results file: bench/results/so101_ceiling_<name>.json")
    p.add_argument("--trials", type=int, default=20)
    p.add_argument("--samples", type=int, default=8)
    p.add_argument("--seed", type=int, default=1000, help="the closed loop's seeds, as examples.so101.run")
    args = p.parse_args()
    torch.set_num_threads(1)
    judged = None
    if args.cross_encoder:
        from models.verifiers.cross_encoder import CrossEncoder

        verifier = CrossEncoder.load(args.cross_encoder)
        steps = list(NARRATIONS)
        judged = {d: dict(zip(steps, verifier.judge_many([(d, [NARRATIONS[s] for s in steps])])[0].tolist(),
                              strict=True)) for d in DESCRIPTIONS}
    result = {"source": str(args.cross_encoder), "trials": args.trials, "samples": args.samples, "seed": args.seed,
              "descriptions": {}}
    for d in DESCRIPTIONS:
        row = {"fits": closed_loop(d, "fits", None, args.trials, args.samples, args.seed)}
        if judged:
            row["verifier"] = closed_loop(d, "verifier", judged[d], args.trials, args.samples, args.seed)
        result["descriptions"][d] = row
        print(d, {k: v["success_rate"] for k, v in row.items()}, flush=True)
    (RESULTS / f"so101_ceiling_{args.name}.json").write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
