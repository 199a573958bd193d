"""How a cross-encoder judges the SO-101 example's step narrations (examples/so101/outcomes.py
NARRATIONS) under its three descriptions, against the steps that leave each description reachable
(STEP_FITS): the verifier stage's ceiling with perfect narrations, measured without a world model, a
narrator or the simulator. A diagnosis, never a selection: the descriptions are the closed loop's.

    python -m bench.so101_verdicts --cross-encoder bundles/cup/verifier_cross_encoder --name cup
"""

from __future__ import annotations

import argparse

import torch

from bench.results import REQUIRED, RESULTS, add_arguments, document, table, write
from examples.so101.outcomes import NARRATIONS, STEP_FITS
from models.verifiers.cross_encoder import CrossEncoder


def verdicts(verifier: CrossEncoder, threshold: float = 0.5) -> dict:
    steps = list(NARRATIONS)
    table = {d: dict(zip(steps, verifier.judge_many([(d, [NARRATIONS[s] for s in steps])])[0].tolist(), strict=True))
             for d in STEP_FITS}
    right = {d: sum((p >= threshold) == (s in STEP_FITS[d]) for s, p in row.items()) for d, row in table.items()}
    return {"threshold": threshold, "p_success": table, "right": right, "steps": len(steps),
            "agreement": round(sum(right.values()) / (len(steps) * len(table)), 3)}


def markdown(result: dict, source: str) -> str:
    descriptions = list(result["p_success"])
    rows = [{"step": step, **{d: f"{result['p_success'][d][step]:.3f}{' *' if step in STEP_FITS[d] else ''}"
                              for d in descriptions}} for step in NARRATIONS]
    rows.append({"step": "right", **{d: f"{result['right'][d]}/{result['steps']}" for d in descriptions}})
    return document(f"SO-101 step narrations judged by {source} (p_success; * = should fit, threshold "
                    f"{result['threshold']})", table(rows), f"Agreement: {result['agreement']:.3f}", level=3)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_arguments(p, cross_encoder=REQUIRED, name=REQUIRED, threads=1, help={
        "cross_encoder": "a cross-encoder directory (or a run's verifier/)",
        "name": "results file stem: bench/results/so101_verdicts_<name>"})
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    result = verdicts(CrossEncoder.load(args.cross_encoder))
    write(RESULTS / f"so101_verdicts_{args.name}.json", {"source": str(args.cross_encoder), **result},
          markdown(result, f"`{args.cross_encoder}`"))


if __name__ == "__main__":
    main()
