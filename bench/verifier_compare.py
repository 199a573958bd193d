"""Verifiers side by side: what each learnt, whether it follows the task, and what it costs.

Each row is one verifier: a bundle's (`--bundle`, with an optional kind override, e.g. the LoRA judge
still inside a re-sealed bundle) or a train-cross-encoder directory (`--cross-encoder`, with the
settings its training report records). Columns: corpus choice accuracy (seen / unseen phrasings),
contrast flip accuracy (two tasks, two behaviours, only the task tells them apart), judge accuracy
(unseen), the paper's four descriptions (choice accuracy on their candidate sets), the held-out
task-sensitivity flip rate (sim canonical narrations; explicit / indirect), and the median latency of
one decision's verification at K=6 on one thread. Writes bench/results/verifier_compare.{json,md}.

    python -m bench.verifier_compare --bundle bundles/cup --bundle-kind verifier \\
        --cross-encoder runs/ce_main/verifier runs/ce_main_mixed_lr1e-4/verifier
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import torch

from bench.results import RESULTS, add_arguments, document, kept, table, write
from bench.verifier_ablation import record
from models.verifiers import VerifierError
from training.corpus.items import choice_items, contrast_groups, judge_items, paper_choice_items
from training.corpus.tasks import PAPER_TASKS
from training.sensitivity import evaluate as sensitivity
from training.sensitivity import load_pairs, sim_narrations

PAPER = ("cup_serve", "cup_oily_handle", "fork_sanitation", "fork_contact")


class Unanswered:
    """An endpoint's verifier, item by item: an item it answers with something unusable (VerifierError)
    scores NaN, which every metric here counts as wrong, and is counted in `failed`."""

    def __init__(self, verifier):
        self.verifier, self.failed = verifier, 0

    def _each(self, fn, items) -> list[torch.Tensor]:
        out = []
        for item in items:
            try:
                out += fn([item])
            except VerifierError:
                self.failed += 1
                out.append(torch.full((len(item[1]),), float("nan")))
        return out

    def choose_many(self, items, calibrate=None) -> list[torch.Tensor]:
        return self._each(self.verifier.choose_many, items)

    def judge_many(self, items) -> list[torch.Tensor]:
        return self._each(self.verifier.judge_many, items)


def choice_accuracy(verifier, items) -> float:
    scores = verifier.choose_many([(c.task, c.narrations) for c in items])
    return round(sum(bool(s.isfinite().all()) and int(s.argmax()) in c.good
                     for c, s in zip(items, scores, strict=True)) / len(items), 3)


def contrast_accuracy(verifier, groups) -> float:
    scores = verifier.judge_many([(t, [g.first, g.second]) for g in groups for t in (g.task_a, g.task_b)])
    flips = [float(a[0] > a[1] and b[1] > b[0]) for a, b in zip(scores[::2], scores[1::2], strict=True)]
    return round(sum(flips) / len(flips), 3)


def judge_accuracy(verifier, items) -> float:
    p = verifier.judge_many([(j.task, [j.narration]) for j in items])
    return round(sum(bool(x.isfinite().all()) and (float(x[0]) >= 0.5) == j.ok
                     for x, j in zip(p, items, strict=True)) / len(items), 3)


def latency_ms(verifier, repeats: int = 7) -> float:
    """One decision's verification at K=6: choose and judge (one pass each where they differ)."""
    task = "Please grasp a cup from the table and serve the cup of water to the guest"
    cands = [v for texts in sim_narrations("cup").values() for v in texts][:6]
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        verifier.choose_many([(task, cands)])
        verifier.judge_many([(task, cands)])
        times.append((time.perf_counter() - t0) * 1000)
    return round(statistics.median(times[1:]), 1)


def row(name: str, verifier, settings: dict, n: int, seed: int) -> dict:
    r = {"verifier": name, **settings}
    for split in ("seen", "unseen"):
        r[f"choice_{split}"] = choice_accuracy(verifier, list(choice_items(split, n, seed + 2000)))
        r[f"contrast_{split}"] = contrast_accuracy(verifier, list(contrast_groups(split, n, seed + 2000)))
    r["judge_unseen"] = judge_accuracy(verifier, list(judge_items("unseen", n, seed + 2000)))
    r["paper"] = {name: choice_accuracy(verifier, paper_choice_items(name, max(10, n // 4), seed)) for name in PAPER}
    canonical = {o: sim_narrations(o, True) for o in ("cup", "fork", "fork_place")}
    report = sensitivity(verifier, load_pairs("eval"), canonical)
    r["sensitivity"] = report["flip_rate"]
    r["sensitivity_by_class"] = {k: v["flip_rate"] for k, v in report["by_class"].items()}
    r["latency_ms_k6"] = latency_ms(verifier)
    if isinstance(verifier, Unanswered):
        r["unanswered_items"] = verifier.failed
    print(json.dumps(r), flush=True)
    return r


def markdown(rows: list[dict], note: str = "") -> str:
    cells = []
    for r in rows:
        cls = r["sensitivity_by_class"]
        unanswered = f" ({r['unanswered_items']} items answered unusably: wrong)" if r.get("unanswered_items") else ""
        cells.append({"verifier": r["verifier"], "training": f"{r.get('training', '')}{unanswered}",
                      **{k.replace("_", " "): r[k] for k in ("choice_seen", "choice_unseen", "contrast_seen",
                                                             "contrast_unseen", "judge_unseen")},
                      **{p: r["paper"][p] for p in PAPER},
                      "sensitivity (explicit / indirect)":
                          f"{r['sensitivity']} ({cls.get('explicit')} / {cls.get('indirect')})",
                      "verify ms, K=6, 1 thread": r["latency_ms_k6"]})
    return document(None, note, table(cells))


def _training_summary(report: dict) -> str:
    s = report.get("settings", {})
    return (f"{s.get('objective')} loss, {s.get('groups_per_step')} contrast groups + {s.get('judge_per_step')} "
            f"judge items/step (judge from step {s.get('judge_from', 0)}), lr {s.get('lr')}, "
            f"best of {report.get('step')} steps @ {report.get('best', {}).get('step')}, "
            f"{ {'bf16': 'bf16 autocast steps'}.get(s.get('precision'), 'float32') }")


def main() -> int:
    from models.bundle import Bundle
    from models.verifiers.cross_encoder import CrossEncoder

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--bundle", type=Path, nargs="*", default=[], help="bundles whose verifier is a row")
    p.add_argument("--bundle-kind", nargs="*", default=[],
                   help="verifier kinds to override a bundle's with, one row each (e.g. verifier base)")
    p.add_argument("--cross-encoder", type=Path, nargs="*", default=[], help="train-cross-encoder verifier dirs")
    p.add_argument("--openai", nargs="*", default=[], metavar="BASE_URL=MODEL",
                   help="OpenAI-compatible chat endpoints, one row each (the first --bundle's prompts)")
    p.add_argument("--openai-label", default="", help="what serves the endpoints, for the row's training column")
    p.add_argument("--n", type=int, default=96, help="corpus items per split")
    add_arguments(p, seed=0, threads=1, out=RESULTS / "verifier_compare.json")
    p.add_argument("--keep", action="store_true", help="add to the rows already in --out (a row of the same name "
                   "is replaced), so that slow rows can be measured in separate runs")
    p.add_argument("--note", default="", help="a paragraph above the table: the machine, what shared it")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    assert set(PAPER) <= set(PAPER_TASKS)
    rows = []
    for path in args.bundle:
        for kind in args.bundle_kind or [None]:
            b = Bundle.load(path, device="cpu", verifier={"kind": kind} if kind else None)
            rows.append(row(f"{path.name}: {b.verifier_spec.kind}", b.verifier, {"training": "as shipped"}, args.n,
                            args.seed))
            del b
    for target in args.openai:
        base_url, _, model = target.partition("=")
        b = Bundle.load(args.bundle[0], device="cpu", verifier={"kind": "openai", "base_url": base_url, "model": model})
        rows.append(row(f"openai-compatible endpoint: {Path(model).name}", Unanswered(b.verifier),
                        {"training": args.openai_label or "zero-shot"}, args.n, args.seed))
        del b
    for path in args.cross_encoder:
        rows.append(row(f"cross-encoder {path.parent.name}", CrossEncoder.load(path),
                        {"training": _training_summary(record(path.parent))}, args.n, args.seed))
    if args.keep:
        rows = kept(args.out, rows, "verifier")
    write(args.out, rows, markdown(rows, args.note))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
