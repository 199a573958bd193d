"""How the cross-encoder should read an instruction with several requirements: the same trained verifier
read whole, requirement by requirement (clauses) and both, on the requirement items
(training/requirements_eval.py) and the sensitivity pairs (single requirements, training/sensitivity.py),
simulator phrasings. Every (text, narration) pair is scored once and shared by the readings. Selection
reads the dev split; the eval split is reported beside it. Writes bench/results/requirements_ablation.{json,md}.

    python -m bench.requirements_ablation --cross-encoder bundles/fork/verifier_cross_encoder --split dev eval
"""

from __future__ import annotations

import argparse

import torch

from bench.results import REQUIRED, RESULTS, add_arguments, document, write
from models.options import DEFAULT_OPTIONS
from models.verifiers.cross_encoder import REQUIREMENTS, CrossEncoder
from training import requirements_eval, sensitivity

CHUNK = 256  # pairs per forward pass


class Memoised(CrossEncoder):
    """A cross-encoder that scores each (text, narration) pair once, whatever reading asks for it."""

    cache: dict[tuple[str, str], float]

    def _scored(self, items):
        pairs = [(t, n) for t, cands in items for n in cands]
        todo = sorted({p for p in pairs if p not in self.cache})
        for s in range(0, len(todo), CHUNK):
            chunk = todo[s:s + CHUNK]
            logits = torch.cat(super()._scored([(t, [n]) for t, n in chunk]))
            self.cache.update(zip(chunk, logits.tolist(), strict=True))
        return [torch.tensor([self.cache[(t, n)] for n in cands]) for t, cands in items]


def measure(verifier: Memoised, splits: list[str], combinations: int) -> list[dict]:
    objects = sorted(requirements_eval.VIEWS)
    texts = {obj: requirements_eval.sim_candidates(obj) for obj in objects}
    pair_objects = sorted({obj for objs in sensitivity.OBJECTS_OF_TASK.values() for obj in objs})
    rows = []
    for reading in REQUIREMENTS:
        verifier.requirements = reading
        for split in splits:
            report = requirements_eval.evaluate(verifier, requirements_eval.load_items(split, objects), texts,
                                                DEFAULT_OPTIONS.abstain_threshold, combinations)
            pairs = sensitivity.evaluate(verifier, sensitivity.load_pairs(split, pair_objects))
            rows.append({"reading": reading, "split": split, "requirements": report,
                         "sensitivity": {"flip_rate": pairs["flip_rate"], "by_class": pairs["by_class"]}})
            print(_row(rows[-1]), flush=True)
    return rows


def _row(r: dict) -> str:
    q, s = r["requirements"], r["sensitivity"]
    per = " | ".join(f"{q['by_object'][o]['accuracy']:.3f}" for o in sorted(q["by_object"]))
    kinds = " | ".join(f"{q['by_kind'].get(k, {}).get('accuracy', float('nan')):.3f}"
                       for k in requirements_eval.KINDS)
    return (f"| {r['reading']} | {r['split']} | {q['accuracy']:.3f} | {per} | {kinds} | "
            f"{q['forbidden_chosen']:.3f} | {q['violations_rejected']:.3f} | {q['fulfilling_accepted']:.3f} | "
            f"{s['flip_rate']:.3f} |")


def markdown(rows: list[dict], source: str) -> str:
    # rows are built by _row, which also prints each as it is measured
    head = ["| reading | split | requirements: accuracy | cup | fork | " + " | ".join(requirements_eval.KINDS)
            + " | forbidden part chosen | violations p < thr | fulfilling p >= thr | sensitivity flip rate |",
            "|---" * (9 + len(requirements_eval.KINDS)) + "|"]
    return document(f"How the verifier reads an instruction ({source}, simulator phrasings)",
                    "\n".join(head + [_row(r) for r in rows]), level=3)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_arguments(p, cross_encoder=REQUIRED)
    p.add_argument("--split", nargs="+", choices=requirements_eval.SPLITS, default=["dev"])
    p.add_argument("--combinations", type=int, default=8)
    add_arguments(p, threads=1, out=RESULTS / "requirements_ablation.json")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    verifier = Memoised.load(args.cross_encoder)
    verifier.cache = {}
    rows = measure(verifier, args.split, args.combinations)
    write(args.out, {"cross_encoder": str(args.cross_encoder), "rows": rows}, markdown(rows, str(args.cross_encoder)))


if __name__ == "__main__":
    main()
