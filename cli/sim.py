"""`forewarn sim generate | evaluate | render | specs`: datasets, closed-loop steering evaluation,
pictures of episodes, and the shipped task specs."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from models.options import DEFAULT_K
from sim.tasks import task_names


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="sim_command", required=True,
                                metavar="{generate,evaluate,render,specs,train-classifier}")

    def scene_args(p):
        p.add_argument("--task", choices=task_names(), default="cup")
        p.add_argument("--mode-weights", default=None, metavar="MODE=W,...",
                       help="base-policy mixture, e.g. handle=0.25,rim=0.5,knock=0.25 (default: the task's)")
        p.add_argument("--scene", action="append", default=[], metavar="KEY=VALUE",
                       help="scene variation, e.g. cup_rgb=0.9,0.2,0.2 or table_texture=checker (repeatable)")
        p.add_argument("--seed", type=int, default=0)

    g = sub.add_parser("generate", help="write an HDF5 dataset of demonstrations and base-policy rollouts")
    scene_args(g)
    g.add_argument("--episodes", type=int, default=350)
    g.add_argument("--demos", type=int, default=None, help="how many of them are demonstrations (default 100/350)")
    g.add_argument("--out", type=Path, required=True)
    g.add_argument("--workers", type=int, default=2)
    g.add_argument("--quiet", action="store_true", help="no progress bar")

    e = sub.add_parser("evaluate", help="closed-loop success rate of a chooser under a task spec")
    scene_args(e)
    e.add_argument("--spec", default=None, help="shipped spec name or a JSON file (default: the task's training spec)")
    e.add_argument("--steer", default="base",
                   help="base | oracle | classifier:DIR | bundle:DIR (FOREWARN in this process) | "
                        "http(s)://HOST:PORT | zenoh[:ENDPOINT]")
    e.add_argument("--trials", type=int, default=20)
    e.add_argument("--samples", type=int, default=100, help="plans sampled from the base policy per decision")
    e.add_argument("--k", type=int, default=DEFAULT_K, help="modes FOREWARN aggregates the plans into")
    e.add_argument("--out", type=Path, default=None, help="JSON result (default runs/sim_eval/<...>.json)")
    e.add_argument("--quiet", action="store_true")

    r = sub.add_parser("render", help="PNG strip (front and wrist cameras) of one episode")
    scene_args(r)
    r.add_argument("--modes", default=None, help="mode per phase, comma separated (default: drawn from the policy)")
    r.add_argument("--from", dest="from_file", type=Path, default=None, help="draw demo_<episode> of this HDF5 file")
    r.add_argument("--episode", type=int, default=0)
    r.add_argument("--frames", type=int, default=8)
    r.add_argument("--scale", type=int, default=3)
    r.add_argument("--out", type=Path, default=Path("episode.png"))

    c = sub.add_parser("train-classifier", help="train the Classifier-Dyn-Latent baseline on a spec's labels")
    c.add_argument("--data", type=Path, required=True)
    c.add_argument("--world-model", type=Path, required=True, help="world model directory (or a bundle)")
    c.add_argument("--spec", required=True, help="shipped spec name or a JSON file (the training description)")
    c.add_argument("--out", type=Path, required=True)
    c.add_argument("--epochs", type=int, default=60)
    c.add_argument("--seed", type=int, default=0)

    s = sub.add_parser("specs", help="list the shipped task specs, or check spec files")
    s.add_argument("files", nargs="*", type=Path, help="spec JSON files to check")


def run(args: argparse.Namespace) -> int:
    try:
        commands = {"generate": _generate, "evaluate": _evaluate, "render": _render, "specs": _specs,
                    "train-classifier": _train_classifier}
        return commands[args.sim_command](args)
    except ValueError as e:  # bad input: SpecError, bad weights or scene keys, bad files
        print(f"error: {e}", file=sys.stderr)
        return 2


def _setup(args):
    from sim.env import TabletopEnv
    from sim.policy import BasePolicy, parse_weights
    from sim.scene import SceneVariation

    env = TabletopEnv(args.task, SceneVariation.parse(args.scene))
    return env, BasePolicy(env.task, parse_weights(args.mode_weights, env.task))


def _generate(args) -> int:
    from sim.dataset import generate
    from sim.policy import parse_weights
    from sim.scene import SceneVariation
    from sim.tasks import make_task

    variation = SceneVariation.parse(args.scene)
    weights = parse_weights(args.mode_weights, make_task(args.task, variation))
    summary = generate(args.task, args.episodes, args.out, seed=args.seed, workers=args.workers, demos=args.demos,
                       weights=weights, variation=variation, progress=not args.quiet)
    print(json.dumps(summary, indent=1))
    return 0


def _evaluate(args) -> int:
    from sim.closed_loop import evaluate, make_chooser
    from sim.spec import load_spec, shipped_specs

    if args.spec is None:
        spec = next(s for s in shipped_specs(args.task) if s.split == "training")
    else:
        spec = load_spec(args.spec)
    env, policy = _setup(args)
    chooser = make_chooser(args.steer, args.k)
    try:
        result = evaluate(args.task, spec, chooser, trials=args.trials, seed=args.seed, samples=args.samples,
                          policy=policy, env=env, progress=not args.quiet)
    finally:
        chooser.close()
    steer_name = args.steer.split(":")[0] if args.steer.startswith(("base", "oracle", "classifier", "bundle")) \
        else "service"
    out = args.out or Path("runs/sim_eval") / f"{args.task}_{spec.name}_{steer_name}_s{args.seed}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1))
    lo, hi = result["ci95"]
    print(f"{args.task} | {spec.name} ({spec.split}) | steer={args.steer}: success {result['successes']}/"
          f"{result['trials']} = {result['success_rate']:.2f} (95% Wilson CI {lo:.2f}-{hi:.2f}); wrote {out}")
    return 0


def _train_classifier(args) -> int:
    from sim.classifier_baseline import describe, train
    from sim.spec import load_spec

    report = train(args.data, args.world_model, load_spec(args.spec), args.out, args.epochs, args.seed)
    print(f"{describe(report)}; wrote {args.out}")
    return 0


def _render(args) -> int:
    import numpy as np

    from sim.render import save_png, strip
    from sim.scene import CAMERAS

    if args.from_file:
        import h5py

        with h5py.File(args.from_file, "r") as f:
            key = f"data/demo_{args.episode}"
            if key not in f:
                raise ValueError(f"episode: {args.from_file} has no group {key}")
            images = {cam: f[f"{key}/obs/{cam}_image"][()] for cam in CAMERAS if f"{cam}_image" in f[f"{key}/obs"]}
            captions = [s["narration"] for s in json.loads(f[key].attrs["segments"])]
    else:
        from sim.episode import run_episode

        env, policy = _setup(args)
        modes = args.modes.split(",") if args.modes else None
        ep = run_episode(env, policy, args.seed, args.episode, "render", modes)
        images = {cam: np.concatenate([seg.images[cam] for seg in ep.segments]) for cam in CAMERAS}
        captions = ep.narrations
    path = save_png(strip(images, args.frames, args.scale), args.out)
    for caption in captions:
        print(caption)
    print(f"wrote {path}")
    return 0


def _specs(args) -> int:
    from sim.spec import load_spec, shipped_specs

    if args.files:
        for path in args.files:
            spec = load_spec(path)
            print(f"{path}: ok ({spec.task}, {spec.split}): {spec.description}")
        return 0
    for spec in shipped_specs():
        print(f"{spec.name:18s} {spec.task:5s} {spec.split:8s} {spec.description}")
    return 0
