"""Offline, on the bundle's held-out SO-101 episodes: does the served chooser judge each executed step in
its episode as the simulator does, and does its progress rise and fall with the true progress?

For every step of every test episode the step is imagined from the observation at its start (as the
service imagines a candidate), narrated, and judged under each scored description after the narrations
the service gave the episode's earlier steps (`verdict`: the candidate's check, as `ok` in /steer;
`expected`: the class posterior weighed by each class's in-context verdict, what the choice reads).
The truth is examples.so101.outcomes.fits_in_context over the simulator's step labels. `observed`
judges the same narration after the earlier steps narrated from posterior latents (their recorded
frames: what a history of observed steps would give, where the service's history is of imagined ones);
`oracle` judges the true narrations after the true history: the verifier's own share of the errors. Progress:
the bundle's table under the step's class posterior against PROGRESS of the true label, as a Spearman
rank correlation over each episode's steps (episodes whose true progress varies).

    python -m bench.so101_context --bundle bundles/so101 --data runs/so101/data.hdf5 --name so101
"""

from __future__ import annotations

import argparse
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch

from bench.results import REQUIRED, RESULTS, add_arguments, document, table, write
from examples.so101.outcomes import NARRATIONS, PROGRESS, SCORED, fits_in_context
from models.bundle import Bundle
from models.options import DEFAULT_OPTIONS
from models.steering import _posterior


def spearman(a: list[float], b: list[float]) -> float:
    ra, rb = (np.argsort(np.argsort(x, kind="stable"), kind="stable").astype(float) for x in (a, b))
    for r, x in ((ra, a), (rb, b)):  # ties share their mean rank
        x = np.asarray(x)
        for v in np.unique(x):
            r[x == v] = r[x == v].mean()
    return float(np.corrcoef(ra, rb)[0, 1])


def evaluate(bundle: Bundle, data: Path, threshold: float = DEFAULT_OPTIONS.abstain_threshold) -> dict:
    from training.eval_narration import _episodes
    from training.vqa import window_latents, windows

    episodes = _episodes(bundle, data, "test")
    ws = windows(episodes)
    latents = window_latents(bundle.world_model, ws)
    texts = [t for i in range(0, len(ws), 16) for t in bundle.narrator.narrate(latents[i:i + 16])]
    seen = window_latents(bundle.world_model, ws, oracle=True)
    observed = [t for i in range(0, len(ws), 16) for t in bundle.narrator.narrate(seen[i:i + 16])]
    posterior = _posterior(bundle, latents)
    outcomes = bundle.narrator.outcome_narrations(DEFAULT_OPTIONS.narration_tokens)
    by_episode = defaultdict(list)
    for n, w in enumerate(ws):
        by_episode[w.episode.name].append(n)
    verifier = bundle.verifier
    right = {d: defaultdict(int) for d in SCORED}
    steps = 0
    for idx in by_episode.values():
        for j, n in enumerate(idx):
            history = [texts[m] for m in idx[:j]]
            true_history = [ws[m].category for m in idx[:j]]
            for d in SCORED:
                truth = fits_in_context(d, true_history, ws[n].category)
                said = float(verifier.check_many([(d, [texts[n]])], threshold, [history])[0].p_success[0])
                after_seen = float(verifier.check_many([(d, [texts[n]])], threshold,
                                                       [[observed[m] for m in idx[:j]]])[0].p_success[0])
                fits = verifier.check_many([(d, list(outcomes))], threshold, [history])[0].p_success.float()
                expected = float(posterior[n] @ fits)
                oracle = float(verifier.check_many([(d, [NARRATIONS[ws[n].category]])], threshold,
                                                   [[NARRATIONS[c] for c in true_history]])[0].p_success[0])
                right[d]["verdict"] += (said >= threshold) == truth
                right[d]["observed"] += (after_seen >= threshold) == truth
                right[d]["expected"] += (expected >= threshold) == truth
                right[d]["oracle"] += (oracle >= threshold) == truth
                right[d]["fits"] += truth
        steps += len(idx)
    agreement = {d: {k: round(v / steps, 3) for k, v in r.items()} for d, r in right.items()}
    result = {"bundle": bundle.bundle_id, "episodes": len(by_episode), "steps": steps, "threshold": threshold,
              "agreement": agreement,
              "agreement_mean": {k: round(float(np.mean([a[k] for a in agreement.values()])), 3)
                                 for k in ("verdict", "observed", "expected", "oracle")}}
    if bundle.progress is not None:
        predicted = (posterior @ bundle.progress).tolist()
        rhos = [spearman([predicted[n] for n in idx], [PROGRESS[ws[n].category] for n in idx])
                for idx in by_episode.values() if len({PROGRESS[ws[n].category] for n in idx}) > 1]
        result["progress"] = {"episodes": len(rhos), "spearman_median": round(float(np.median(rhos)), 3),
                              "spearman_mean": round(float(np.mean(rhos)), 3),
                              "all_steps": round(spearman(predicted, [PROGRESS[w.category] for w in ws]), 3)}
    return result


def markdown(result: dict) -> str:
    columns = {"verdict": "verdict (narration)", "observed": "verdict, observed history",
               "expected": "expected (class posterior)", "oracle": "oracle (true narrations)"}
    rows = [{"description": d, "steps that fit (truth)": f"{a['fits']:.3f}",
             **{title: f"{a[k]:.3f}" for k, title in columns.items()}} for d, a in result["agreement"].items()]
    rows.append({"description": "mean", "steps that fit (truth)": "",
                 **{title: f"{result['agreement_mean'][k]:.3f}" for k, title in columns.items()}})
    progress = ""
    if "progress" in result:
        p = result["progress"]
        progress = (f"Progress against the true progress, Spearman over each of {p['episodes']} episodes: median "
                    f"{p['spearman_median']:.3f}, mean {p['spearman_mean']:.3f}; over all steps {p['all_steps']:.3f}.")
    return document(f"In-context verdicts on {result['episodes']} held-out episodes ({result['steps']} steps), "
                    f"`{result['bundle']}`", table(rows), progress, level=3)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_arguments(p, bundle=REQUIRED)
    p.add_argument("--data", type=Path, required=True, help="the bundle's labelled training data (its test split)")
    add_arguments(p, name=REQUIRED, threads=1, help={"name": "results file stem: bench/results/so101_context_<name>"})
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    with torch.no_grad():  # not inference_mode: the LM's prefix cache tracks its weights' versions
        result = evaluate(Bundle.load(args.bundle, "cpu"), args.data)
    write(RESULTS / f"so101_context_{args.name}.json", result, markdown(result))


if __name__ == "__main__":
    main()
