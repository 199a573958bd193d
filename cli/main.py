"""The `forewarn` command. Each subcommand is a module with `add_arguments(parser)` and `run(args)`:
a training step's own module, or one of this package where a command composes several layers. Modules
are imported lazily so that `forewarn --help` stays fast and a missing optional part only breaks its
own subcommand."""

from __future__ import annotations

import argparse
import importlib
import os
import sys

# subcommand name -> module that defines `add_arguments(parser)` and `run(args)`; help text
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "train-world-model": ("training.train_world_model", "train the RSSM world model on an HDF5 dataset"),
    "train-narrator": ("training.train_narrator", "train projector + LoRA narrator and write a bundle"),
    "train-verifier": ("training.train_verifier", "LoRA-tune the choose/judge verifier on the procedural corpus"),
    "train-task-verifier": ("training.train_task_verifier",
                            "train a cross-encoder verifier on contrasting tasks (the task decides its answer)"),
    "bundle": ("cli.bundle", "build a bundle from a dataset, or change one (verifier, float16 storage)"),
    "eval": ("cli.evaluate", "evaluate a bundle (narration accuracy, choice accuracy)"),
    "sim": ("cli.sim", "simulated tabletop world: generate, evaluate, render"),
    "serve": ("service.serve", "serve a bundle over HTTP and zenoh"),
    "openpi-proxy": ("service.openpi.proxy", "steer an openpi robot: a proxy in front of its openpi policy server"),
    "openapi": ("cli.openapi", "print the OpenAPI document of the HTTP app as YAML"),
}


def short_openmp_spins() -> None:
    """Before torch loads (OpenMP reads it once): idle OpenMP threads spin briefly, then sleep. GNU
    OpenMP's default of 300000 spins made every stage of a decision several times slower beside
    another busy process (narrate 1.8 s -> 8-10 s at 2 threads on a 2-core machine beside a training
    job); OMP_WAIT_POLICY=PASSIVE (no spinning) cures that but costs as much when the machine is quiet
    (0.8 s -> 1.2-1.4 s); 10000 spins keeps both. An explicit GOMP_SPINCOUNT wins."""
    os.environ.setdefault("GOMP_SPINCOUNT", "10000")


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    short_openmp_spins()
    parser = argparse.ArgumentParser(prog="forewarn", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (_, help_text) in SUBCOMMANDS.items():
        sub.add_parser(name, help=help_text, add_help=False)
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in SUBCOMMANDS:
        parser.parse_args(argv)  # prints help or the unknown-command error and exits
        return 2
    module = importlib.import_module(SUBCOMMANDS[argv[0]][0])
    cmd_parser = argparse.ArgumentParser(prog=f"forewarn {argv[0]}", description=SUBCOMMANDS[argv[0]][1])
    module.add_arguments(cmd_parser)
    args = cmd_parser.parse_args(argv[1:])
    try:
        return int(module.run(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
