"""`forewarn bundle`: change an existing bundle without retraining it.

    forewarn bundle set-verifier --bundle bundles/cup --verifier runs/verifier/verifier_adapter
    forewarn bundle half --bundle bundles/cup        # float16 storage, half the size

set-verifier gives the bundle another verifier adapter (the verifier is trained once per backbone with
`forewarn train-verifier`, independent of the task, so a better one upgrades every bundle)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from models.bundle import Bundle, BundleError
from models.verifiers import CHOICE_METHODS
from models.verifiers.cross_encoder import CONFIG_FILE as CROSS_ENCODER_CONFIG
from models.verifiers.local import TRAINED_CHOICE_METHOD


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="action", required=True)
    sv = sub.add_parser("set-verifier", help="replace the bundle's verifier adapter")
    sv.add_argument("--verifier", type=Path, required=True,
                    help="a train-verifier adapter directory, or a train-cross-encoder verifier directory")
    sv.add_argument("--choice-method", choices=CHOICE_METHODS, default=TRAINED_CHOICE_METHOD,
                    help="how the verifier chooses: per-candidate judgement or multiple choice")
    half = sub.add_parser("half", help="store the bundle's tensors as float16")
    for s in (sv, half):
        s.add_argument("--bundle", type=Path, required=True, help="bundle directory to start from")
        s.add_argument("--out", type=Path, help="where to write the new bundle (default: replace --bundle)")


def run(args: argparse.Namespace) -> int:
    out = args.out or args.bundle
    try:
        if args.action == "set-verifier" and (args.verifier / CROSS_ENCODER_CONFIG).is_file():
            Bundle.with_cross_encoder(args.bundle, args.verifier, out)
        elif args.action == "set-verifier":
            Bundle.with_verifier(args.bundle, args.verifier, out, args.choice_method)
        else:
            Bundle.halved(args.bundle, out)
    except BundleError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    size = sum(f.stat().st_size for f in Path(out).rglob("*") if f.is_file())
    print(f"wrote {out} ({Bundle.read_manifest(out)['id']}, {size / 1e6:.1f} MB)")
    return 0
