"""`forewarn bundle`: build a bundle from a dataset, or change an existing one without retraining it.

    forewarn bundle build --data data/cup.hdf5 --out bundles/cup --verifier-from bundles/cup
    forewarn bundle build --data ~/datasets/my_arm --labels labels.csv --camera top wrist --out bundles/my_arm
    forewarn bundle set-verifier --bundle bundles/cup --verifier runs/verifier/verifier_adapter
    forewarn bundle half --bundle bundles/cup        # float16 storage, half the size

build runs the whole chain (training.bundle_build; rerun the same command to resume). set-verifier gives
the bundle another verifier adapter (the verifier is trained once per backbone with `forewarn
train-verifier`, independent of the task, so a better one upgrades every bundle)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from models.bundle import Bundle, BundleError
from models.verifiers import CHOICE_METHODS
from models.verifiers.cross_encoder import CONFIG_FILE as CROSS_ENCODER_CONFIG
from models.verifiers.local import TRAINED_CHOICE_METHOD


def _build_arguments(b: argparse.ArgumentParser) -> None:
    from models.backbone import DEFAULT_BACKBONE
    from models.world_model import PRESETS

    b.add_argument("--data", type=Path, required=True, help="a robomimic-style HDF5 file or a LeRobot dataset folder")
    b.add_argument("--out", type=Path, required=True, help="the bundle directory to write")
    b.add_argument("--work", type=Path, help="intermediate files, checkpoints, report (default: runs/<out name>, "
                   "or runs/<out name>.work when that is --out itself)")
    lab = b.add_mutually_exclusive_group()
    lab.add_argument("--labels", type=Path, help="narration segments: a .csv or .jsonl of episode,start,end,narration")
    lab.add_argument("--labels-from", metavar="MODULE:FUNCTION",
                     help="a function that returns an episode's segments (called with a training.data.Episode)")
    b.add_argument("--skip-unlabeled", action="store_true", help="leave episodes without segments out")
    b.add_argument("--camera", dest="cameras", nargs="+", help="LeRobot cameras by key or last part (default: all)")
    b.add_argument("--proprio-key", default="observation.state", help="LeRobot feature of the proprio state")
    b.add_argument("--action-key", default="action", help="LeRobot feature of the actions")
    b.add_argument("--task", help="the dataset's task name (default: the LeRobot folder's name)")
    b.add_argument("--preset", choices=sorted(PRESETS), default="small", help="world-model preset")
    b.add_argument("--wm-steps", type=int, help="world-model gradient steps (default: the preset's)")
    b.add_argument("--wm-minutes", type=float, help="world-model time budget")
    b.add_argument("--wm-patience", type=int, help="stop the world model after N validations without improvement")
    b.add_argument("--world-model", type=Path,
                   help="use this trained world model (forewarn train-world-model --out DIR) instead of training one")
    b.add_argument("--backbone", default=DEFAULT_BACKBONE, help="narrator LM: built-in name or a local HF directory")
    b.add_argument("--narrator-epochs", type=int, default=10)
    b.add_argument("--narrator-minutes", type=float, default=15.0, help="narrator time budget (training only)")
    b.add_argument("--narrator-batch", type=int, default=8)
    b.add_argument("--val-every", type=int, help="narrator validation every N steps (default: once per epoch)")
    b.add_argument("--narrator-patience", type=int, help="stop the narrator after N validations without a better one")
    b.add_argument("--balance", type=float, default=0.5,
                   help="narrator class-balanced sampling: window weight count(category)**-BALANCE")
    b.add_argument("--verifier-from", type=Path, nargs="+", default=[],
                   help="reuse a verifier: a bundle (its verifier adapter and cross-encoder), a train-task-verifier "
                        "run, or a train-verifier adapter")
    b.add_argument("--train-verifier", action="store_true", help="train a cross-encoder verifier (slow: ~70 min CPU)")
    b.add_argument("--verifier-steps", type=int, default=3000)
    b.add_argument("--verifier-minutes", type=float, default=60.0)
    b.add_argument("--seed", type=int, default=0, help="seed of every training stage")
    b.add_argument("--split-seed", type=int, default=0,
                   help="seed of the train/val/test episode split (keep it when varying --seed)")
    b.add_argument("--threads", type=int, help="torch CPU threads")
    b.add_argument("--device", help="cpu or cuda (default: cuda when available)")


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="action", required=True)
    _build_arguments(sub.add_parser("build", help="dataset + labels -> world model, narrator, verifier, bundle"))
    sv = sub.add_parser("set-verifier", help="replace the bundle's verifier adapter")
    sv.add_argument("--verifier", type=Path, required=True,
                    help="a train-verifier adapter directory, or a train-cross-encoder verifier directory")
    sv.add_argument("--choice-method", choices=CHOICE_METHODS, default=TRAINED_CHOICE_METHOD,
                    help="how the verifier chooses: per-candidate judgement or multiple choice")
    sn = sub.add_parser("set-narrator", help="replace the bundle's narrator (adapter and projector)")
    sn.add_argument("--narrator", type=Path, required=True,
                    help="a train-narrator bundle trained on this bundle's world model")
    sn.add_argument("--with-world-model", action="store_true",
                    help="take the narrator bundle's world model too (a re-trained world model and its narrator)")
    half = sub.add_parser("half", help="store the bundle's tensors as float16")
    for s in (sv, sn, half):
        s.add_argument("--bundle", type=Path, required=True, help="bundle directory to start from")
        s.add_argument("--out", type=Path, help="where to write the new bundle (default: replace --bundle)")


def work_dir(out: Path, work: Path | None) -> Path:
    """--work, or runs/<out name>; never the bundle's own directory (or one inside it), which writing the
    bundle replaces: a default that would be gets the suffix .work."""
    def inside(a: Path, b: Path) -> bool:
        return a.resolve().is_relative_to(b.resolve())

    if work is not None:
        if inside(work, out):
            raise ValueError(f"--work {work}: inside --out {out}, which writing the bundle replaces; give another")
        return work
    work = Path("runs") / out.name
    return work.with_name(f"{out.name}.work") if inside(work, out) else work


def run_build(args: argparse.Namespace) -> int:
    from training.bundle_build import BuildOptions, build, summary

    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    options = {k: v for k, v in vars(args).items() if k not in ("action", "threads")}
    try:
        options["work"] = work_dir(args.out, args.work)
        report = build(BuildOptions(**options))
    except (ValueError, FileNotFoundError) as e:  # DataFileError, BundleError, a checkpoint of other settings
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(summary(report))
    print(f"report: {options['work']}/report.json; serve it: forewarn serve --bundle {args.out}")
    return 0


def run(args: argparse.Namespace) -> int:
    if args.action == "build":
        return run_build(args)
    out = args.out or args.bundle
    try:
        if args.action == "set-verifier" and (args.verifier / CROSS_ENCODER_CONFIG).is_file():
            Bundle.with_cross_encoder(args.bundle, args.verifier, out)
        elif args.action == "set-verifier":
            Bundle.with_verifier(args.bundle, args.verifier, out, args.choice_method)
        elif args.action == "set-narrator":
            Bundle.with_narrator(args.bundle, args.narrator, out, world_model=args.with_world_model)
        else:
            Bundle.halved(args.bundle, out)
    except BundleError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    size = sum(f.stat().st_size for f in Path(out).rglob("*") if f.is_file())
    print(f"wrote {out} ({Bundle.read_manifest(out)['id']}, {size / 1e6:.1f} MB)")
    return 0
