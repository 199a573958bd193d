"""What the cross-encoder verifier learns from: one row per training run, from the run's own record
(report.json, or checkpoint/state.json of a run stopped early). Columns: the settings that differ
(head, adaptation, objective, the corpus mix: contrast groups and judge items per step and when judge
items join, lr, threads), steps run, and the validation at its best and at its last step: contrast
flip accuracy (seen / unseen phrasings), judge accuracy (unseen), flip rate on the dev sensitivity
pairs. Writes bench/results/verifier_ablation.{json,md}.

    python -m bench.verifier_ablation "late interaction, focus=runs/ce_focus" "pooled head=runs/ce_main"
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from bench.results import RESULTS, add_arguments, document, kept, table, write

KEYS = ("contrast_seen", "contrast_unseen", "judge_unseen", "sensitivity_dev")


def record(run: Path) -> dict:
    for path in (run / "report.json", run / "checkpoint" / "state.json"):
        if path.is_file():
            data = json.loads(path.read_text())
            return data.get("meta", data)  # state.json nests the training state under "meta"
    raise FileNotFoundError(f"{run}: neither report.json nor checkpoint/state.json")


def row(label: str, run: Path) -> dict:
    rec = record(run)
    vals = [h for h in rec["history"] if "contrast_seen" in h]
    last = vals[-1] if vals else {}
    best = max(vals, key=lambda h: h.get("score", 0)) if vals else {}
    return {"run": label, "dir": run.name, "settings": rec["settings"], "steps": rec["step"],
            "train_seconds": round(rec.get("train_seconds", 0)), "best_step": best.get("step"),
            "best": {k: best.get(k) for k in KEYS}, "last": {k: last.get(k) for k in KEYS}}


def markdown(rows: list[dict]) -> str:
    cells = []
    for r in rows:
        s, b, last = r["settings"], r["best"], r["last"]
        cells.append({"run": r["run"], "lr": s.get("lr"),
                      "contrast groups + judge items / step (judge from)":
                          f"{s.get('groups_per_step')} + {s.get('judge_per_step')} ({s.get('judge_from', 0)})",
                      "steps (s)": f"{r['steps']} ({r['train_seconds']})", "best @": r["best_step"],
                      "contrast seen": b["contrast_seen"], "contrast unseen": b["contrast_unseen"],
                      "judge unseen": b["judge_unseen"], "dev sensitivity": b["sensitivity_dev"],
                      "last: contrast unseen / dev sens.": f"{last['contrast_unseen']} / {last['sensitivity_dev']}"})
    return document(None, table(cells))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", help="LABEL=RUN_DIR")
    add_arguments(p, out=RESULTS / "verifier_ablation.json")
    p.add_argument("--keep", action="store_true", help="add to the rows in --out (a row of the same run directory "
                   "is replaced): runs whose directories are gone stay in the table")
    args = p.parse_args()
    rows = [row(label, Path(path)) for label, _, path in (r.rpartition("=") for r in args.runs)]
    if args.keep:
        rows = kept(args.out, rows, "dir")
    write(args.out, rows, markdown(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
