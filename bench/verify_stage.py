"""The verify stage at K candidates, per reading of the cross-encoder (models/verifiers/cross_encoder.py
REQUIREMENTS), measured in one run on the same requests: each is one request as the engine verifies it
alone (check_many of one task and K narrations, the violated requirements named at the default
threshold), beside today's stage (todays_stage: the K pairs of the task read whole in one encoder pass,
no requirement named, no pair deduplicated), the task drawn from the requirement items and the
sensitivity pairs, the narrations the simulator's phrasings of one phase (a steer decision's
candidates: grasp, pick or place) or of a whole Fork episode (a text /verify of two-sentence
narrations). Readings are interleaved request by request, so a busy machine slows them alike. Writes
bench/results/verify_stage.{json,md}.

    python -m bench.verify_stage --cross-encoder bundles/fork/verifier_cross_encoder --k 6

`--encoder DIR` adds a row: the served reading on another pretrained encoder (a transformers model
directory) with a fresh head, timed on the same requests. What a bigger encoder costs does not depend on
its training, so this prices it before a retrain.
"""

from __future__ import annotations

import argparse
import random
import statistics
import time
from pathlib import Path

import torch

from bench.results import REQUIRED, RESULTS, add_arguments, document, table, write
from models.verifiers.cross_encoder import READING, REQUIREMENTS, CrossEncoder
from training import requirements_eval, sensitivity


def requests(k: int, seed: int, n: int) -> list[tuple[str, str, list[str]]]:
    """n (narration kind, task, K narrations), drawn at random."""
    rng = random.Random(seed)
    tasks = {obj: [i.text for i in requirements_eval.load_items(objects=[obj])] for obj in requirements_eval.VIEWS}
    for p in sensitivity.load_pairs():
        tasks["cup" if p.object == "cup" else "fork"] += [p.first, p.second]
    out = []
    for obj, texts in sorted(tasks.items()):
        cands = requirements_eval.sim_candidates(obj)
        for view, behaviours in requirements_eval.VIEWS[obj].items():
            kind = "episode" if view == "episode" else "one phase"
            for task in texts:
                pool = [" ".join(rng.choice(cands[c]) for c in b.categories) for b in behaviours]
                out.append((kind, task, [rng.choice(pool) for _ in range(k)]))
    return rng.sample(out, min(n, len(out)))


TODAY = "today: whole, judged"


def todays_stage(verifier: CrossEncoder, task: str, narrations: list[str]) -> torch.Tensor:
    """The stage before requirements were checked, kept fixed as the baseline: the task read whole with
    each of the K narrations, all K pairs in one encoder pass."""
    with torch.inference_mode():
        return verifier.logits([task] * len(narrations), narrations).sigmoid()


def measure(verifier: CrossEncoder, reqs, repeats: int, others: dict[str, CrossEncoder] | None = None
            ) -> dict[str, dict[str, list[float]]]:
    """Per reading (and per other verifier, read as served), the milliseconds of each request."""
    others = others or {}
    for v in (verifier, *others.values()):
        v.eval()
    times = {r: {"one phase": [], "episode": []} for r in (TODAY, *REQUIREMENTS, *others)}
    for _ in range(repeats):
        for kind, task, narrations in reqs:
            for reading in times:
                t0 = time.perf_counter()
                if reading == TODAY:
                    todays_stage(verifier, task, narrations)
                elif reading in others:
                    others[reading].check_many([(task, narrations)])
                else:
                    verifier.requirements = reading
                    verifier.check_many([(task, narrations)])
                times[reading][kind].append((time.perf_counter() - t0) * 1000)
    return times


def summary(times: dict) -> dict:
    out = {}
    for reading, kinds in times.items():
        out[reading] = {kind: {"requests": len(ms), "median_ms": round(statistics.median(ms), 2),
                               "p95_ms": round(sorted(ms)[int(0.95 * (len(ms) - 1))], 2)}
                        for kind, ms in kinds.items()}
        for kind in kinds:
            base = statistics.median(times[TODAY][kind])
            out[reading][kind]["vs_today"] = round(statistics.median(kinds[kind]) / base, 2)
    return out


BASELINE = "baseline: whole, judged"  # how the tables name TODAY's rows: the fixed stage timed beside the readings


def markdown(result: dict) -> str:
    rows = [{"reading": BASELINE if reading == TODAY else reading, "narrations": kind, "requests": s["requests"],
             "median ms": f"{s['median_ms']:.1f}", "p95 ms": f"{s['p95_ms']:.1f}",
             "median vs baseline": f"{s['vs_today']:.2f}x"}
            for reading, kinds in result["readings"].items() for kind, s in kinds.items()]
    return document(f"Verify stage, K={result['k']}, {result['threads']} torch thread(s), {result['source']}",
                    table(rows), level=3)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_arguments(p, cross_encoder=REQUIRED, k=6, requests=150)
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--encoder", type=Path, help="also time the served reading on this pretrained encoder "
                   "(a transformers model directory), with a fresh head")
    add_arguments(p, threads=1, seed=0, out=RESULTS / "verify_stage.json")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    verifier = CrossEncoder.load(args.cross_encoder)
    reqs = requests(args.k, args.seed, args.requests)
    others = {f"{READING}, encoder {args.encoder.name}": CrossEncoder.create(args.encoder)} if args.encoder else {}
    measure(verifier, reqs[:10], 1, others)  # warm-up
    result = {"k": args.k, "threads": args.threads, "source": str(args.cross_encoder), "requests": len(reqs),
              "readings": summary(measure(verifier, reqs, args.repeats, others))}
    write(args.out, result, markdown(result))


if __name__ == "__main__":
    main()
