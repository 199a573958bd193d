"""Narration labels for a dataset's episodes: (episode, start, end, narration) segments, optionally with
a phase, a category and whether the episode had met its task by the segment's end (`succeeded`, what
the bundle's progress table is computed from: training/progress.py), from a CSV or JSONL file or
computed by a user's function; checked against the episodes and written as each demo's `segments`
attribute (what training.vqa.windows reads).

    episode,start,end,narration
    0,0,64,The robot grasps the mug by its handle and lifts it.

An episode is named by its index (a LeRobot episode_index; 3 means demo_3) or its HDF5 name. Every
segment must be one plan long: the service takes plans of a single horizon T, and the narrator learns
to narrate plans of that length."""

from __future__ import annotations

import csv
import importlib
import json
from collections.abc import Callable
from pathlib import Path

import h5py

from training.data import DataFileError, Episode, load_episodes

REQUIRED = ("episode", "start", "end", "narration")
OPTIONAL = ("phase", "category", "succeeded")  # succeeded: the episode met its task by this segment's end


def episode_name(value) -> str:
    text = str(value).strip()
    return f"demo_{int(text)}" if text.isdigit() else text


def read_label_file(path: str | Path) -> list[dict]:
    path = Path(path)
    if not path.is_file():
        raise DataFileError(f"{path}: no such labels file")
    if path.suffix == ".csv":
        with path.open(newline="") as f:
            rows = list(csv.DictReader(f))
    elif path.suffix in (".jsonl", ".ndjson"):
        rows = []
        for n, line in enumerate(path.read_text().splitlines(), 1):
            if line.strip():
                try:
                    rows.append(json.loads(line))
                except json.JSONDecodeError as e:
                    raise DataFileError(f"{path}:{n}: not JSON ({e})") from None
    else:
        raise DataFileError(f"{path}: labels must be a .csv or .jsonl file")
    return [_row(r, f"{path}: row {i + 1}") for i, r in enumerate(rows)]


def _row(r: dict, where: str) -> dict:
    if not isinstance(r, dict):
        raise DataFileError(f"{where}: expected an object with {list(REQUIRED)}")
    missing = [k for k in REQUIRED if r.get(k) in (None, "")]
    if missing:
        raise DataFileError(f"{where}: missing {missing}")
    try:
        start, end = int(r["start"]), int(r["end"])
    except (TypeError, ValueError):
        raise DataFileError(f"{where}: start and end must be integers, got {r['start']!r}, {r['end']!r}") from None
    return {"episode": episode_name(r["episode"]), "start": start, "end": end, "narration": str(r["narration"]),
            **{k: str(r[k]) for k in OPTIONAL if r.get(k) not in (None, "")}}


def label_function(spec: str) -> Callable[[Episode], list[dict]]:
    """"package.module:function": called with each training.data.Episode, it returns that episode's
    segments as dicts with start, end, narration (and optionally phase, category)."""
    module, _, name = spec.partition(":")
    if not module or not name:
        raise DataFileError(f"labels function: expected 'module:function', got {spec!r}")
    try:
        return getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as e:
        raise DataFileError(f"labels function {spec!r}: {e}") from None


def compute_labels(fn: Callable[[Episode], list[dict]], data: str | Path) -> list[dict]:
    return [_row({**seg, "episode": ep.name}, f"labels function on {ep.name}: segment {i}")
            for ep in load_episodes(data) for i, seg in enumerate(fn(ep) or [])]


def episode_lengths(data: str | Path) -> dict[str, int]:
    with h5py.File(data, "r") as f:
        if "data" not in f:
            raise DataFileError(f"{data}: missing group 'data'")
        return {name: len(g["actions"]) for name, g in f["data"].items() if "actions" in g}


def dataset_segments(data: str | Path) -> dict[str, list[dict]]:
    """Each demo's recorded segments (attributes only: no frames are read)."""
    with h5py.File(data, "r") as f:
        if "data" not in f:
            raise DataFileError(f"{data}: missing group 'data'")
        return {name: json.loads(g.attrs.get("segments", "[]")) for name, g in f["data"].items()}


def check_narrated(data: str | Path) -> None:
    """Every demo of `data` has segments with narrations (else it needs labels)."""
    for name, segs in dataset_segments(data).items():
        if not segs or any("narration" not in s for s in segs):
            raise DataFileError(f"{data}: {name} has no narrated segments; give narration labels (--labels)")


def check_labels(rows: list[dict], lengths: dict[str, int], skip_unlabeled: bool = False) -> dict[str, list[dict]]:
    """Segments per episode, sorted; an unknown episode, a span outside its episode, overlapping
    segments, segments of different lengths or (unless skip_unlabeled) an unlabeled episode is an error."""
    if not rows:
        raise DataFileError("labels: no segments")
    by_episode: dict[str, list[dict]] = {}
    horizon = rows[0]["end"] - rows[0]["start"]
    for r in rows:
        name, span = r["episode"], f"{r['episode']} [{r['start']}, {r['end']})"
        if name not in lengths:
            raise DataFileError(f"labels: episode {name!r} is not in the dataset ({len(lengths)} episodes, "
                                f"e.g. {sorted(lengths)[:3]})")
        if not 0 <= r["start"] < r["end"] <= lengths[name]:
            raise DataFileError(f"labels: {span} is outside the episode's {lengths[name]} steps")
        if r["end"] - r["start"] != horizon:
            raise DataFileError(f"labels: {span} is {r['end'] - r['start']} steps, the first segment {horizon}; "
                                "every segment must be one plan of the policy's horizon")
        by_episode.setdefault(name, []).append({k: v for k, v in r.items() if k != "episode"})
    for name, segs in by_episode.items():
        segs.sort(key=lambda s: s["start"])
        for a, b in zip(segs, segs[1:], strict=False):
            if b["start"] < a["end"]:
                raise DataFileError(f"labels: {name} segments [{a['start']}, {a['end']}) and "
                                    f"[{b['start']}, {b['end']}) overlap")
    unlabeled = sorted(set(lengths) - set(by_episode))
    if unlabeled and not skip_unlabeled:
        raise DataFileError(f"labels: {len(unlabeled)} episodes have no segment (e.g. {unlabeled[0]}); label "
                            "them or skip them (--skip-unlabeled)")
    return by_episode


def write_labelled(src: str | Path, out: str | Path, segments: dict[str, list[dict]]) -> Path:
    """A copy of the dataset `src` holding the labelled episodes only, each with its `segments`."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.partial")
    try:
        with h5py.File(src, "r") as f, h5py.File(tmp, "w") as g:
            data = g.create_group("data")
            for k, v in f["data"].attrs.items():
                data.attrs[k] = v
            for name, segs in segments.items():
                f.copy(f["data"][name], data, name=name)
                data[name].attrs["segments"] = json.dumps(segs)
            data.attrs["total"] = sum(len(data[name]["actions"]) for name in segments)
        tmp.replace(out)
    finally:
        tmp.unlink(missing_ok=True)
    return out
