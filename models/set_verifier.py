"""`forewarn set-verifier`: give an existing bundle another verifier adapter, without retraining its
narrator (the verifier is trained once per backbone: `forewarn train-verifier`).

    forewarn set-verifier --bundle bundles/cup --verifier runs/verifier/verifier_adapter
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from models.bundle import Bundle, BundleError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--bundle", type=Path, required=True, help="bundle directory to start from")
    p.add_argument("--verifier", type=Path, required=True, help="verifier adapter directory (train-verifier)")
    p.add_argument("--out", type=Path, help="where to write the new bundle (default: replace --bundle)")
    p.add_argument("--choice-method", choices=["judge", "mcq"], default="judge",
                   help="how the verifier chooses: per-candidate judgement or multiple choice")


def run(args: argparse.Namespace) -> int:
    try:
        out = Bundle.with_verifier(args.bundle, args.verifier, args.out or args.bundle, args.choice_method)
    except BundleError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {out} ({Bundle.read_manifest(out)['id']}) with the verifier from {args.verifier}")
    return 0
