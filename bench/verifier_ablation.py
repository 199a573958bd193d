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

RESULTS = Path(__file__).parent / "results"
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
    out = ["| run | lr | contrast groups + judge items / step (judge from) | steps (s) | best @ | "
           "contrast seen | contrast unseen | judge unseen | dev sensitivity | last: contrast unseen / dev sens. |",
           "|" + "---|" * 10]
    for r in rows:
        s, b, last = r["settings"], r["best"], r["last"]
        mix = f"{s.get('groups_per_step')} + {s.get('judge_per_step')} ({s.get('judge_from', 0)})"
        out.append(f"| {r['run']} | {s.get('lr')} | {mix} | {r['steps']} ({r['train_seconds']}) | {r['best_step']} | "
                   f"{b['contrast_seen']} | {b['contrast_unseen']} | {b['judge_unseen']} | {b['sensitivity_dev']} | "
                   f"{last['contrast_unseen']} / {last['sensitivity_dev']} |")
    return "\n".join(out) + "\n"


def write_table(out: Path, rows: list[dict], md: str) -> None:
    """rows as JSON at `out`, the markdown table beside it (.md), and the table on stdout."""
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(rows, indent=2))
    out.with_suffix(".md").write_text(md)
    print(md)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", help="LABEL=RUN_DIR")
    p.add_argument("--out", type=Path, default=RESULTS / "verifier_ablation.json")
    p.add_argument("--keep", action="store_true", help="add to the rows in --out (a row of the same run directory "
                   "is replaced): runs whose directories are gone stay in the table")
    args = p.parse_args()
    rows = [row(label, Path(path)) for label, _, path in (r.rpartition("=") for r in args.runs)]
    if args.keep and args.out.is_file():
        dirs = {r["dir"] for r in rows}
        rows = [r for r in json.loads(args.out.read_text()) if r["dir"] not in dirs] + rows
    write_table(args.out, rows, markdown(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
