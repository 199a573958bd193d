"""`forewarn eval`: training's evaluations of a bundle, with the simulator's own narrations added to
`eval choice --data` (training reads no simulator code, so the two meet here)."""

from __future__ import annotations

import argparse
import sys

from training import evaluate


def add_arguments(parser: argparse.ArgumentParser) -> None:
    evaluate.add_arguments(parser)


def run(args: argparse.Namespace) -> int:
    sim_sets = None
    if args.what == "choice" and args.data:
        from sim.choice_items import spec_choice_items

        try:
            sim_sets = spec_choice_items(args.data, max(10, args.n // 2), args.seed)
        except ValueError as e:  # a dataset that does not fit: a message, as evaluate.run answers it
            print(f"error: {e}", file=sys.stderr)
            return 2
    return evaluate.run(args, sim_sets=sim_sets)
