"""Where benchmarks put what they measure: the results folder, the command-line arguments benches share
(spelled alike in every bench), a result written as JSON with its markdown beside it, and the markdown
those files hold (a heading, paragraphs, tables of rows)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"
REQUIRED = object()  # the default of an argument that must be given

SHARED = {
    "bundle": {"type": Path, "help": "a bundle directory"},
    "cross_encoder": {"type": Path, "help": "a trained cross-encoder directory"},
    "name": {"help": "results file stem under bench/results"},
    "out": {"type": Path, "help": "JSON output; its markdown goes beside it (.md)"},
    "threads": {"type": int, "help": "torch threads"},
    "seed": {"type": int, "help": "random seed"},
    "trials": {"type": int, "help": "closed-loop trials"},
    "requests": {"type": int, "help": "requests measured"},
    "samples": {"type": int, "help": "plans the policy samples per decision (N)"},
    "k": {"type": int, "help": "behaviour modes steered between (K)"},
}


def add_arguments(parser: argparse.ArgumentParser, help: dict[str, str] | None = None,
                  **defaults) -> argparse.ArgumentParser:
    """The shared arguments named by the keywords (SHARED; `cross_encoder` is --cross-encoder), each
    with the keyword's value as its default (REQUIRED: it must be given); `help` replaces an
    argument's help where a bench says more about it."""
    for name, default in defaults.items():
        spec = {**SHARED[name], **({"help": help[name]} if help and name in help else {})}
        spec |= {"required": True} if default is REQUIRED else {"default": default}
        parser.add_argument("--" + name.replace("_", "-"), **spec)
    return parser


def write(out: Path, result, markdown: str | None = None, indent: int = 2) -> Path:
    """`result` as JSON at `out` and its markdown beside it (.md, also printed); returns `out`. A value
    JSON has no type for (a Path, an exception) is written as its text rather than lost with the run."""
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=indent, default=str))
    if markdown is not None:
        out.with_suffix(".md").write_text(markdown)
        print(markdown)
    return out


def kept(out: Path, rows: list[dict], key: str) -> list[dict]:
    """A bench's --keep: the rows already in `out` that no new row replaces (the same `key`), then the new
    ones, so that slow rows can be measured in separate runs."""
    new = {r[key] for r in rows}
    return [r for r in json.loads(out.read_text()) if r[key] not in new] + rows if out.is_file() else rows


def table(rows: list[dict]) -> str:
    """Rows of {column: cell} as a markdown table; the columns are the rows' keys in their first order
    (a row without one leaves its cell empty)."""
    columns = list(dict.fromkeys(k for r in rows for k in r))
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(str(r.get(c, "")) for c in columns) + " |" for r in rows]
    return "\n".join(lines)


def document(title: str | None, *parts: str, level: int = 1) -> str:
    """A result's markdown: a heading of `level` (none without a title), then the parts (paragraphs,
    tables), a blank line between each; empty parts are left out."""
    blocks = ([f"{'#' * level} {title}"] if title else []) + [p.strip("\n") for p in parts if p.strip()]
    return "\n\n".join(blocks) + "\n"
