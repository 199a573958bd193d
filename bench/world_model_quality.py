"""World-model quality before and after a retraining: validation loss and open-loop image error
against copying the last frame, on episodes that neither model trained on.

"Before" is a bundle's world model, trained by the previous trainer, which held out its own 10% of
the episodes (split_episodes(episodes, 0.1, seed 0)); "after" is a `forewarn train-world-model` run
on the shared train / val / test split (training.data.dataset_splits), which never trains on the test
split. The previous held-out 10% lies inside today's test split, so those episodes are unseen by both.
Writes bench/results/world_model_quality.{json,md} and copies each run's validation curve beside it.

    python -m bench.world_model_quality --task cup --before bundles/cup --after runs/cup/wm2
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import numpy as np
import torch

from bench.results import RESULTS, document, table, write

PREVIOUS_VAL_FRACTION = 0.1  # the previous trainer's held-out share (split seed 0)


def unseen_by_both(data: Path) -> list:
    from training.data import dataset_splits, load_episodes, split_episodes

    episodes = load_episodes(data)
    test = {e.name for e in dataset_splits(episodes, 0)["test"]}
    _, previous_val = split_episodes(episodes, PREVIOUS_VAL_FRACTION, 0)
    if not all(e.name in test for e in previous_val):
        raise ValueError("the previous held-out episodes are not all in today's test split")
    return previous_val


@torch.no_grad()
def quality(model_dir: Path, episodes: list) -> dict:
    from models.world_model import WorldModel
    from training.train_world_model import open_loop_errors, validation_loss

    wm = WorldModel.load(model_dir)
    errors = open_loop_errors(wm, episodes, min(64, min(len(e) for e in episodes)))
    return {"val_loss": validation_loss(wm, episodes, 64), "open_loop_model": float(np.mean(errors["model_mse"])),
            "open_loop_copy_last": float(np.mean(errors["copy_last_mse"]))}


def markdown(rows: list[dict]) -> str:
    cells = [{"task": r["task"], "model": f"{r['model']} ({r['dir']})", "episodes": r["episodes"],
              "validation loss": f"{r['val_loss']:.1f}", "open-loop MSE": f"{r['open_loop_model']:.5f}",
              "copy-last-frame MSE": f"{r['open_loop_copy_last']:.5f}",
              "ratio": f"{r['open_loop_model'] / r['open_loop_copy_last']:.2f}"} for r in rows]
    return document("World model before / after (episodes neither trained on)", table(cells))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", action="append", required=True, help="cup, fork (repeatable)")
    p.add_argument("--before", action="append", type=Path, required=True, help="per task: a bundle or model dir")
    p.add_argument("--after", action="append", type=Path, required=True, help="per task: a train-world-model run")
    args = p.parse_args(argv)
    rows = []
    for task, before, after in zip(args.task, args.before, args.after, strict=True):
        episodes = unseen_by_both(Path(f"data/{task}.hdf5"))
        report = json.loads((after / "training_report.json").read_text())
        for label, path in (("before", before), ("after", after)):
            rows.append({"task": task, "model": label, "dir": str(path), "episodes": len(episodes),
                         **quality(path, episodes)})
        rows[-1] |= {"steps": report["steps_run"], "best_step": report["best"]["step"], "stopped": report["stopped"]}
        shutil.copyfile(after / "validation_curve.png", RESULTS / f"world_model_curve_{task}.png")
    write(RESULTS / "world_model_quality.json", rows, markdown(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
