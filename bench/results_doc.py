"""docs/results.md from the files in bench/results: one section per result (its markdown, headed by the
file it came from), grouped by what it measures, under a table of contents; results kept as JSON alone
get a line each (a table where their rows are flat). Absolute paths of the machine a bench ran on are
shortened to their last part, so that the document names no one's folders.

    python -m bench.results_doc           # write docs/results.md (make results)
    python -m bench.results_doc --check   # exit 1 when docs/results.md is not what it would write
"""

from __future__ import annotations

import argparse
import json
import re
from fnmatch import fnmatch
from pathlib import Path

from bench.results import RESULTS, table

DOC = RESULTS.parents[1] / "docs" / "results.md"
COMMAND = "python -m bench.results_doc"
LINK = "../bench/results"  # the results folder as seen from docs/

# (title, file-name patterns) in the document's order; a result goes to the first group that matches it
GROUPS = (
    ("Service latency and load", ("decision_speed_*", "service-*", "bundle_latency_*", "episode_latency*", "load*",
                                  "capacity_*")),
    ("Cup and Fork steering", ("paper_tables_*", "monitor_*", "closed_loop_*", "scene_shift_*")),
    ("Narration", ("narration_*", "ceiling_*", "bounce_predictability*")),
    ("Requirements", ("requirements_*",)),
    ("Sensitivity", ("sensitivity_*",)),
    ("SO-101", ("so101*",)),
    ("openpi", ("openpi_*",)),
    ("World model", ("world_model*",)),
    ("Verifier", ("verifier_*", "verify_stage*")),
)
OTHER = "Other results"  # what no pattern names: a new kind of result shows up rather than vanishes

# an absolute path under a machine's own folders (not a URL's path, not an endpoint like /steer)
MACHINE_PATH = re.compile(r"(?<![\w.:/-])/(?:work|tmp|home|root|Users|mnt|var|opt|srv|scratch|private)"
                          r"(?:/[^\s`'\"()\[\]|,;]*)?")


def neutral(text: str) -> tuple[str, bool]:
    """`text` with every machine path shortened to .../<its last part>, and whether there was one."""
    out = MACHINE_PATH.sub(lambda m: ".../" + m.group().rstrip("/").rsplit("/", 1)[-1], text)
    return out, out != text


def demoted(markdown: str, by: int) -> str:
    """A result's headings `by` levels deeper (at most 6), so that they sit inside its section."""
    return re.sub(r"^(#{1,6}) ", lambda m: "#" * min(6, len(m.group(1)) + by) + " ", markdown, flags=re.M)


def slug(title: str) -> str:
    """The anchor GitHub gives a heading."""
    return re.sub(r"[^\w\- ]", "", title.lower()).replace(" ", "-")


def place(stem: str) -> tuple[int, int, str]:
    """Where a result goes: its group's index (OTHER last), the index of the pattern it matched, its name."""
    for g, (_, patterns) in enumerate(GROUPS):
        for i, pattern in enumerate(patterns):
            if fnmatch(stem, pattern):
                return g, i, stem
    return len(GROUPS), 0, stem


def cell(value) -> str:
    return f"{value:.4g}" if isinstance(value, float) else str(value)


def summary(data, most: int = 8) -> str:
    """One line for a result kept as JSON alone: its first `most` top-level scalar fields, else its keys
    or its length."""
    if isinstance(data, list):
        return f"a list of {len(data)} rows"
    scalars = [(k, v) for k, v in data.items() if isinstance(v, str | int | float | bool) and k != "markdown"]
    if not scalars:
        return "keys: " + ", ".join(data)
    return ", ".join(f"{k} {cell(v)}" for k, v in scalars[:most]) + (", ..." if len(scalars) > most else "")


def flat_rows(data) -> list[dict] | None:
    """The rows of a JSON result that a table shows whole: a list of flat objects (or its "rows")."""
    rows = data.get("rows") if isinstance(data, dict) else data
    if isinstance(rows, list) and rows and all(isinstance(r, dict) for r in rows) and all(
            not isinstance(v, dict | list) for r in rows for v in r.values()):
        return rows
    return None


def source_line(names: list[str], shortened: bool) -> str:
    line = "Source: " + ", ".join(f"[`bench/results/{n}`]({LINK}/{n})" for n in names)
    return line + (" (machine paths shortened to their last part)" if shortened else "") + "."


def sections(folder: Path) -> dict[str, list[tuple[str, str]]]:
    """Per group, (title, markdown) of each result in the folder, in order: those with markdown (a .md,
    else a JSON's "markdown"), then a list of those kept as JSON alone. Only .md and .json files count:
    the folder also holds images, one of them a test's screenshot that git ignores."""
    stems = sorted({p.stem for p in folder.iterdir() if p.is_file() and p.suffix in (".md", ".json")}, key=place)
    titles = [title for title, _ in GROUPS] + [OTHER]
    out: dict[str, list[tuple[str, str]]] = {title: [] for title in titles}
    json_only: dict[str, list[str]] = {title: [] for title in titles}
    for stem in stems:
        group = titles[place(stem)[0]]
        md, js = folder / f"{stem}.md", folder / f"{stem}.json"
        data = json.loads(js.read_text()) if js.is_file() else None
        text = md.read_text() if md.is_file() else (data.get("markdown") if isinstance(data, dict) else None)
        if text:
            text, shortened = neutral(text)
            names = [p.name for p in (md, js) if p.is_file()]
            out[group].append((stem, source_line(names, shortened) + "\n\n" + demoted(text.strip(), 3)))
        elif data is not None:
            line, shortened = neutral(f"- [`{js.name}`]({LINK}/{js.name}): {summary(data)}")
            line += " (machine paths shortened to their last part)" if shortened else ""
            rows = [{k: cell(v) for k, v in r.items()} for r in flat_rows(data) or []]
            json_only[group].append(line + ("\n\n" + neutral(table(rows))[0] + "\n" if rows else ""))
    for group in out:
        if json_only[group]:
            out[group].append((f"Kept as JSON only: {group}", "\n".join(json_only[group]).rstrip()))
    return {group: items for group, items in out.items() if items}


def build(folder: Path = RESULTS) -> str:
    groups = sections(folder)
    toc = []
    for group, items in groups.items():
        toc.append(f"- [{group}](#{slug(group)})")
        toc += [f"  - [{title}](#{slug(title)})" for title, _ in items]
    parts = ["# Results",
             f"Generated by `{COMMAND}` (`make results`) from the files in [bench/results]({LINK}): do not edit "
             "it by hand; run the command again after a bench writes a result. Each section is one result's "
             "markdown, as its bench wrote it, under the file it came from; results kept as JSON alone are "
             "listed by name.",
             "## Contents", "\n".join(toc)]
    for group, items in groups.items():
        parts.append(f"## {group}")
        parts += [f"### {title}\n\n{body}" for title, body in items]
    return "\n\n".join(parts) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--check", action="store_true", help="exit 1 when docs/results.md is stale, writing nothing")
    args = p.parse_args(argv)
    text = build(RESULTS)
    if args.check:
        if not DOC.is_file() or DOC.read_text() != text:
            print(f"{DOC.relative_to(DOC.parents[1])} is stale: run `{COMMAND}` (make results)")
            return 1
        print(f"{DOC.relative_to(DOC.parents[1])} is up to date")
        return 0
    DOC.write_text(text)
    print(f"wrote {DOC.relative_to(DOC.parents[1])}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
