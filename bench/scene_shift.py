"""Scene shift: how a bundle narrates and steers in scenes its training data never had (another object
colour, a larger object, another table texture), beside the same measurements in the training scene.

Per variation it generates a held-out dataset with the simulator's scene variations (seed 1000, cached
under data/scene/), scores the bundle's narrations of every episode (forewarn eval narration
--episodes all) and runs closed-loop steering trials of the task's training description with the
bundle in this process (loaded as `forewarn serve` loads it). The in-distribution row is a dataset of
the same seed in the training scene, so every row narrates the same episodes and only the scene
differs; its steering trials are the same seeded trials too. Writes
bench/results/scene_shift_<task>.{json,md}.

    python -m bench.scene_shift --task cup --bundle bundles/cup --trials 20
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from bench.harness import load_bundle
from bench.results import REQUIRED, RESULTS, add_arguments, document, table, write

SCENE_DATA = Path("data/scene")
DATA_SEED = 1000  # the training data is seed 0: other episodes, other initial poses
IN_DISTRIBUTION = "training scene"

# at least three appearance/size changes per task that no training episode had
VARIATIONS: dict[str, dict[str, list[str]]] = {
    "cup": {"red cup": ["cup_rgb=0.80,0.20,0.18"], "larger cup (x1.15)": ["cup_scale=1.15"],
            "checker table": ["table_texture=checker"]},
    "fork": {"gold fork": ["fork_rgb=0.85,0.65,0.20"], "larger fork (x1.15)": ["fork_scale=1.15"],
             "checker table": ["table_texture=checker"]},
}


def scene_dataset(task: str, name: str, scene: list[str], episodes: int, workers: int) -> Path:
    from sim.dataset import generate
    from sim.scene import SceneVariation

    slug = "".join(c if c.isalnum() else "_" for c in name).strip("_")
    path = SCENE_DATA / f"{task}-{slug}-s{DATA_SEED}-n{episodes}.hdf5"
    if not path.is_file():
        generate(task, episodes, path, seed=DATA_SEED, workers=workers, variation=SceneVariation.parse(scene))
    return path


def steering_success(task: str, bundle, spec, scene: list[str], trials: int, seed: int) -> dict:
    from sim.closed_loop import BundleChooser, evaluate
    from sim.env import TabletopEnv
    from sim.scene import SceneVariation

    chooser = BundleChooser(bundle)
    r = evaluate(task, spec, chooser, trials=trials, seed=seed, env=TabletopEnv(task, SceneVariation.parse(scene)))
    return {"successes": r["successes"], "trials": r["trials"], "success_rate": r["success_rate"], "ci95": r["ci95"]}


def markdown(result: dict) -> str:
    rows = result["rows"]
    base = rows[0]
    cells = []
    for r in rows:
        n, s = r["narration"], r.get("steering")
        cells.append({
            "scene": r["scene"], "variation": " ".join(r["variation"]) or "default", "narration windows": n["windows"],
            "narration accuracy": f"{n['gt_accuracy']:.2f}",
            "narration delta": f"{n['gt_accuracy'] - base['narration']['gt_accuracy']:+.2f}" if r is not base else "",
            "per class": ", ".join(f"{c} {a:.2f} ({n['counts'][c]})" for c, a in n["per_category"].items()),
            "steering": f"{s['successes']}/{s['trials']} = {s['success_rate']:.2f}" if s else "-",
            "steering delta": (f"{s['success_rate'] - base['steering']['success_rate']:+.2f}"
                               if s and base.get("steering") and r is not base else "")})
    return document(f"Scene shift, {result['task']} ({result['bundle']})",
                    f"Narration: GT accuracy of the bundle's narrations from imagined latents on every episode of a "
                    f"dataset generated with seed {DATA_SEED} in each scene (the same episodes; training data: seed "
                    f"0). Steering: closed-loop success of `{result['spec']}`, {result['trials']} trials, FOREWARN in "
                    "process. Deltas: against the training scene.", table(cells))


def main(argv: list[str] | None = None) -> int:
    from sim.spec import shipped_specs
    from training.eval_narration import narration_report

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", choices=sorted(VARIATIONS), required=True)
    add_arguments(p, bundle=REQUIRED)
    p.add_argument("--episodes", type=int, default=60, help="episodes per shifted dataset")
    add_arguments(p, trials=20, seed=0, help={"trials": "closed-loop trials per scene (0: narration only)",
                                              "seed": "closed-loop trial seed (the same in every scene)"})
    p.add_argument("--workers", type=int, default=1, help="simulator processes generating the datasets")
    p.add_argument("--only", nargs="+", help="these variations only (names as in VARIATIONS)")
    add_arguments(p, threads=1, out=None, help={"threads": "torch threads (1: two tasks can share 2 cores)",
                                                "out": "JSON result (default bench/results/scene_shift_<task>.json)"})
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)

    spec = next(s for s in shipped_specs(args.task) if s.split == "training")
    bundle = load_bundle(args.bundle)
    scenes = {IN_DISTRIBUTION: []} | {k: v for k, v in VARIATIONS[args.task].items() if not args.only or k in args.only}
    rows = []
    for name, scene in scenes.items():
        path = scene_dataset(args.task, name, scene, args.episodes, args.workers)
        narration = narration_report(args.bundle, path, episodes="all")
        row = {"scene": name, "variation": scene, "narration": {k: narration["imagined"][k] for k in
                                                                 ("gt_accuracy", "per_category", "counts")}
               | {"windows": narration["windows"]}}
        if args.trials:
            row["steering"] = steering_success(args.task, bundle, spec, scene, args.trials, args.seed)
        rows.append(row)
        print(json.dumps(row), flush=True)
    result = {"task": args.task, "bundle": bundle.bundle_id, "spec": spec.name, "trials": args.trials, "rows": rows}
    result["markdown"] = markdown(result)
    write(args.out or RESULTS / f"scene_shift_{args.task}.json", result, result["markdown"])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
