"""The SO-101 closed loop's ceilings: each decision's candidate plans are executed from a copy of the
simulator's state and narrated with the truth (examples/so101/outcomes.py), so no world model and no
narrator stand between a plan and its narration. Choosers:

  random    a random candidate: the base policy with N samples (random of N)
  fits      a random candidate whose step leaves the description reachable (STEP_FITS), else a random one
  furthest  of those, the one furthest along (PROGRESS; ties drawn at random)
  context   the furthest along of the candidates that leave it reachable after the episode's executed steps
            (fits_in_context), the chooser of a verifier that reads the episode
  verifier  the candidate whose true narration a cross-encoder judges best, as the service chooses
            (the policy's first sample when none reaches the threshold, as SteeredPolicy falls back)
  verifier_context  of the candidates whose true narration the cross-encoder accepts after the episode's
            true narrations so far, the one furthest along (PROGRESS), as the service chooses in an episode

`fits` bounds what judging steps by whether they fit can do with this base policy; `verifier` is the
verifier stage's closed loop with perfect narrations. A diagnosis, never a selection.

    python -m bench.so101_ceiling --cross-encoder runs/ce_block/verifier --name block_finetune
"""

from __future__ import annotations

import argparse
from collections import Counter

import numpy as np
import torch
from tqdm import tqdm

from bench.results import REQUIRED, RESULTS, add_arguments, write
from examples.so101.env import MAX_STEPS, So101
from examples.so101.outcomes import NARRATIONS, PROGRESS, SCORED, STEP_FITS, fits_in_context, segment_category
from examples.so101.policy import ModePolicy
from examples.so101.run import episode


def true_steps(env: So101, plans: np.ndarray) -> list[str]:
    """The category of each plan, executed from the current state (restored afterwards)."""
    snap = env.snapshot()
    steps = []
    for plan in plans:
        steps.append(segment_category(env.execute(plan, render=False)[1]))
        env.restore(snap)
    return steps


CHOOSERS = ("random", "fits", "furthest", "context")
JUDGED = ("verifier", "verifier_context")  # these read --cross-encoder


def pick(chooser: str, description: str, history: list[str], steps: list[str], rng: np.random.Generator) -> int:
    """Which candidate a truth-reading chooser executes, given the executed steps and each candidate's step."""
    if chooser == "random":
        return int(rng.integers(len(steps)))
    if chooser == "context":
        fitting = [i for i, s in enumerate(steps) if fits_in_context(description, history, s)]
    else:
        fitting = [i for i, s in enumerate(steps) if s in STEP_FITS[description]]
    if not fitting:
        return int(rng.integers(len(steps)))
    if chooser != "fits":
        best = max(PROGRESS[steps[i]] for i in fitting)
        fitting = [i for i in fitting if PROGRESS[steps[i]] == best]
    return int(rng.choice(fitting))


def judged_in_context(verifier, description: str, history: list[str], steps: list[str]) -> list[float]:
    """p_success of each candidate's true narration after the executed steps' true narrations."""
    distinct = list(dict.fromkeys(steps))
    p = verifier.judge_many([(description, [NARRATIONS[s] for s in distinct])], [[NARRATIONS[h] for h in history]])
    return [dict(zip(distinct, p[0].tolist(), strict=True))[s] for s in steps]


def closed_loop(description: str, chooser: str, p_success: dict[str, float] | None, trials: int, samples: int,
                seed: int, threshold: float = 0.5, max_steps: int = MAX_STEPS, verifier=None,
                record_fallback: bool = True) -> dict:
    """`record_fallback` False: a step the policy chose because the verifier accepted none is left out of
    the history the verifier reads next, as the service's episode leaves out what it did not choose."""
    env = So101(seed=seed, max_steps=max_steps)
    policy = ModePolicy(env, seed=seed)
    rng = np.random.default_rng(seed)
    picked, results, episodes = Counter(), [], []
    history: list[str] = []
    carried: list[str] = []  # the history the verifier reads
    offered: list[dict[str, int]] = []  # each decision's candidate steps: what a trace needs

    def choose(_observation) -> np.ndarray:
        plans = policy.sample(samples)
        steps = true_steps(env, plans)
        fell_back = False
        if chooser == "verifier":
            p = [p_success[s] for s in steps]
            fell_back = max(p) < threshold
            i = 0 if fell_back else int(np.argmax(p))
        elif chooser == "verifier_context":
            p = judged_in_context(verifier, description, carried, steps)
            ok = [n for n, x in enumerate(p) if x >= threshold]
            fell_back = not ok
            i = max(ok, key=lambda n: (PROGRESS[steps[n]], p[n])) if ok else 0
        else:
            i = pick(chooser, description, history, steps, rng)
        picked[f"{policy.candidates[i][0]}->{steps[i]}"] += 1
        history.append(steps[i])
        if record_fallback or not fell_back:
            carried.append(steps[i])
        offered.append(dict(Counter(steps)))
        return plans[i]

    try:
        for _ in tqdm(range(trials), desc=f"{chooser}: {description[:40]}", leave=False):
            history.clear()
            carried.clear()
            offered.clear()
            states, _ = episode(env, policy, choose, see=False)
            results.append(bool(SCORED[description](states)))
            episodes.append({"success": results[-1], "steps": list(history), "offered": list(offered)})
    finally:
        env.close()
    return {"success_rate": sum(results) / trials, "successes": sum(results), "trials": trials,
            "decisions_per_episode": round(float(np.mean([len(e["steps"]) for e in episodes])), 2),
            "picked": dict(picked.most_common()), "episodes": episodes}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_arguments(p, cross_encoder=None, name=REQUIRED, trials=20, samples=8, seed=1000, help={
        "cross_encoder": "a cross-encoder directory; without it only the truth-reading choosers run",
        "name": "results file: bench/results/so101_ceiling_<name>.json",
        "seed": "the closed loop's seeds, as examples.so101.run"})
    p.add_argument("--choosers", nargs="+", choices=CHOOSERS + JUDGED,
                   help="default: the truth-reading ones, and with --cross-encoder both judged ones")
    p.add_argument("--descriptions", nargs="+", default=list(SCORED)[:3], choices=list(SCORED))
    p.add_argument("--max-steps", type=int, default=MAX_STEPS, help="an episode's step budget")
    p.add_argument("--unrecorded-fallback", action="store_true",
                   help="the judged choosers' fallback steps stay out of the history they read, as in the service")
    args = p.parse_args()
    torch.set_num_threads(1)
    choosers = args.choosers or list(CHOOSERS) + (list(JUDGED) if args.cross_encoder else [])
    if set(choosers) & set(JUDGED) and not args.cross_encoder:
        p.error(f"{', '.join(JUDGED)} need --cross-encoder")
    judged, verifier = None, None
    if args.cross_encoder:
        from models.verifiers.cross_encoder import CrossEncoder

        verifier = CrossEncoder.load(args.cross_encoder)
        steps = list(NARRATIONS)
        judged = {d: dict(zip(steps, verifier.judge_many([(d, [NARRATIONS[s] for s in steps])])[0].tolist(),
                              strict=True)) for d in args.descriptions}
    result = {"source": str(args.cross_encoder), "trials": args.trials, "samples": args.samples, "seed": args.seed,
              "max_steps": args.max_steps, "fallback_recorded": not args.unrecorded_fallback, "descriptions": {}}
    for d in args.descriptions:
        row = {c: closed_loop(d, c, judged and judged[d], args.trials, args.samples, args.seed,
                              max_steps=args.max_steps, verifier=verifier, record_fallback=not args.unrecorded_fallback)
               for c in choosers}
        result["descriptions"][d] = row
        print(d, {k: v["success_rate"] for k, v in row.items()}, flush=True)
    write(RESULTS / f"so101_ceiling_{args.name}.json", result)


if __name__ == "__main__":
    main()
