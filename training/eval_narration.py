"""`forewarn eval narration`: the paper's narration table. A generated narration counts as correct when it
names the window's true outcome category (training.narration_categories: the simulator's keyword
rules, or the nearest labelled narration for a user's data); each bundle is scored on
its held-out test episodes (or on every episode of a file it never saw, e.g. unseen scenes), from
imagined latents (what the service sees) and from posterior latents of the real frames, with per-class
accuracy and a confusion matrix.

Beside each narrator, its ceiling: a latent probe (training.latent_probe) fitted on the train split of
the bundle's own training data only and scored on the same windows, on imagined and on posterior
latents. What the narrator loses is narrator - imagined probe; what the world model's imagination
loses is imagined probe - posterior probe."""

from __future__ import annotations

import statistics
from collections import Counter
from pathlib import Path

import torch

from training.narration_categories import categoriser, has_rules

EPISODE_SETS = ("test", "all")
LATENT_KINDS = {"imagined": "imagined latents", "oracle": "posterior latents"}
NO_CATEGORY = "(none)"  # a narration that names no outcome category


def _episodes(bundle, data: Path, which: str) -> list:
    from models.backbone import sha256_file
    from training.data import load_episodes

    training = bundle.manifest.get("training") or {}
    episodes = load_episodes(data, list(bundle.world_model.cfg.cameras))
    if which == "all":
        if training.get("data_sha256") == sha256_file(data):
            raise ValueError(f"{data}: this is the bundle's training data; use --episodes test")
        return episodes
    test_names = set((training.get("split") or {}).get("test") or [])
    if not test_names:
        raise ValueError("bundle.json has no training.split.test episodes")
    episodes = [e for e in episodes if e.name in test_names]
    if not episodes:
        raise ValueError(f"{data}: none of the bundle's test episodes are in this file (another dataset?)")
    return episodes


def _scores(ws: list, predicted: list[str]) -> dict:
    confusion: dict[str, Counter] = {}
    for w, p in zip(ws, predicted, strict=True):
        confusion.setdefault(w.category, Counter())[p] += 1
    return {"gt_accuracy": sum(p == w.category for p, w in zip(predicted, ws, strict=True)) / len(ws),
            "per_category": {c: round(row[c] / row.total(), 3) for c, row in sorted(confusion.items())},
            "counts": {c: row.total() for c, row in sorted(confusion.items())},
            "confusion": {c: dict(row.most_common()) for c, row in sorted(confusion.items())}}


def training_data(bundle, override: Path | None = None) -> Path | str:
    """The bundle's training data file (or `override`), or why there is none to fit a probe on. A
    regenerated copy (`sim generate` with the same seed) holds the same episodes in other bytes, so the
    file is taken by its recorded path, and its split by the bundle's split seed."""
    training = bundle.manifest.get("training") or {}
    path = override or (Path(training["data"]) if training.get("data") else None)
    if path is None or not Path(path).is_file():
        return f"the bundle's training data ({path or 'not recorded'}) is not here; pass --train-data"
    return Path(path)


def fit_ceiling_probe(bundle, train_data: Path, oracle: bool):
    """The probe on the train split of the bundle's training data, its weight decay chosen on the
    validation split; it records those episodes so that scoring it on one of them fails."""
    training = bundle.manifest.get("training") or {}
    split_seed = int(training.get("split_seed", training.get("seed", 0)))
    return fit_world_model_probe(bundle.world_model, train_data, split_seed, oracle)


def fit_world_model_probe(world_model, train_data: Path, split_seed: int, oracle: bool):
    from models.backbone import sha256_file
    from training.latent_probe import fit_probe
    from training.vqa import build_vqa

    sets = build_vqa(train_data, world_model, oracle=oracle, split_seed=split_seed, splits=("train", "val"))
    train, val = sets["train"], sets["val"]
    return fit_probe(train.latents, train.categories, val.latents, val.categories,
                     seen={sha256_file(train_data): set(train.episodes) | set(val.episodes)})


@torch.no_grad()
def ceiling_report(world_model_dir: Path, train_data: Path, data: Path | None = None, split_seed: int = 0) -> dict:
    """What one world model's latents carry of the outcome, before any narrator is trained on it: the
    latent probe fitted on the train split of its training data, scored on imagined and on posterior
    latents of `data`'s every episode (a file it never saw) or, without `data`, of the test split."""
    from models.backbone import sha256_file
    from models.world_model import WorldModel
    from training.data import dataset_splits, load_episodes
    from training.vqa import window_latents, windows

    wm = WorldModel.load(world_model_dir)
    scored = data or train_data
    scored_sha = sha256_file(scored)  # hashed once: the files run to hundreds of MB
    if data is not None and scored_sha == sha256_file(train_data):
        raise ValueError(f"{data}: this is the training data; leave out --data to score its test split")
    episodes = (load_episodes(data, list(wm.cfg.cameras)) if data is not None else
                dataset_splits(load_episodes(train_data, list(wm.cfg.cameras)), split_seed)["test"])
    ws = windows(episodes)
    out = {"world_model": str(world_model_dir), "train_data": str(train_data), "split_seed": split_seed,
           "data": str(scored), "episodes": "all" if data is not None else "test", "windows": len(ws)}
    for kind in LATENT_KINDS:
        probe = fit_world_model_probe(wm, train_data, split_seed, oracle=kind == "oracle")
        probe.check_unseen(scored_sha, [w.episode.name for w in ws])
        out[kind] = {**_scores(ws, probe.predict(window_latents(wm, ws, oracle=kind == "oracle"))),
                     "weight_decay": probe.decay}
    return out


def ceiling_markdown(reports: list[dict]) -> str:
    r0 = reports[0]
    classes = sorted({c for r in reports for k in LATENT_KINDS for c in r[k]["counts"]})
    lines = [f"# Latent-probe ceiling of world models ({r0['windows']} windows of {Path(r0['data']).name}, "
             f"{r0['episodes']} episodes; probe fitted on the train split of {Path(r0['train_data']).name})", "",
             "| world model | latents | accuracy | " + " | ".join(f"{c} ({r0['imagined']['counts'].get(c, 0)})"
                                                          for c in classes) + " |",
             "|---|---|---|" + "---|" * len(classes)]
    for r in reports:
        for kind, words in LATENT_KINDS.items():
            per = r[kind]["per_category"]
            lines.append(f"| {r['world_model']} | {words} | {r[kind]['gt_accuracy']:.3f} | "
                         + " | ".join(f"{per[c]:.2f}" if c in per else "-" for c in classes) + " |")
    return "\n".join(lines) + "\n"


def run_ceiling(args) -> dict:
    reports = [ceiling_report(p, args.train_data, args.data, args.split_seed) for p in args.world_model]
    markdown = ceiling_markdown(reports)
    print(markdown)
    return {"world_models": reports, "markdown": markdown}


@torch.no_grad()
def narration_report(bundle_path: Path, data: Path, max_episodes: int | None = None, episodes: str = "test",
                     batch: int = 16, train_data: Path | None = None, probe: bool = True,
                     probes: dict | None = None) -> dict:
    """GT accuracy of one bundle's narrations, overall, per class and as a confusion matrix, and beside
    it the latent probe's (unless `probe` is False or the bundle's training data is not at hand).
    `probes` keeps fitted probes across calls: narrators of one world model share their ceiling."""
    from models.backbone import sha256_file
    from models.bundle import Bundle
    from training.data import dataset_info
    from training.vqa import window_latents, windows

    b = Bundle.load(bundle_path)
    training = b.manifest.get("training") or {}
    task = (dataset_info(data).get("env_args") or {}).get("task") or training.get("task", "")
    ws = windows(_episodes(b, data, episodes)[:max_episodes])
    categorise = categoriser(task, [w.narration for w in ws], [w.category for w in ws])
    fit_data = training_data(b, train_data) if probe else "not asked for"
    out = {"bundle": b.bundle_id, "trained_on": "oracle" if training.get("oracle") else "imagined",
           "task": task, "data": str(data), "episodes": episodes, "windows": len(ws),
           "metric": "category" if has_rules(task) else "nearest label",
           "probe": {"fitted_on": str(fit_data), "split": "train"} if isinstance(fit_data, Path) else
                    {"missing": fit_data}}
    data_sha = sha256_file(data)
    for kind in LATENT_KINDS:
        latents = window_latents(b.world_model, ws, oracle=kind == "oracle")
        texts = [t for i in range(0, len(ws), batch) for t in b.narrator.narrate(latents[i:i + batch])]
        predicted = [categorise(w.phase, t) or NO_CATEGORY for w, t in zip(ws, texts, strict=True)]
        out[kind] = {**_scores(ws, predicted),
                     "examples": [{"true": w.narration, "predicted": t, "category": w.category, "matched": p}
                                  for w, t, p in list(zip(ws, texts, predicted, strict=True))[:6]]}
        if isinstance(fit_data, Path):
            key = (b.manifest["files"][b.manifest["world_model"]["weights"]], str(fit_data),
                   training.get("split_seed", training.get("seed", 0)), kind)
            probes = {} if probes is None else probes
            if key not in probes:
                try:
                    probes[key] = fit_ceiling_probe(b, fit_data, oracle=kind == "oracle")
                except ValueError as e:  # e.g. one outcome in the train split
                    probes[key] = str(e)
            ceiling = probes[key]
            if isinstance(ceiling, str):
                out["probe"] = {"missing": ceiling}
                continue
            ceiling.check_unseen(data_sha, [w.episode.name for w in ws])
            out[kind]["probe"] = {**_scores(ws, ceiling.predict(latents)), "weight_decay": ceiling.decay}
    return out


def _name(trained_on: str) -> str:
    return {"imagined": "FOREWARN", "oracle": "FOREWARN-Oracle"}[trained_on]


def markdown_tables(reports: list[dict]) -> tuple[dict, str]:
    """The overall table (mean, std over seeds), per-class accuracy (mean over seeds) and the confusion
    matrix of each narrator kind on imagined latents (summed over seeds)."""
    r0 = reports[0]
    where = "held-out test windows" if r0["episodes"] == "test" else f"windows of {Path(r0['data']).name}"
    table: dict = {}
    lines = [f"# Narration GT accuracy, {r0['task']} ({r0['windows']} {where} per bundle)", "",
             "| method | mean | std | seeds | per seed |", "|---|---|---|---|---|"]
    classes = sorted({c for r in reports for k in LATENT_KINDS for c in r[k]["counts"]})
    class_lines = ["", "Per class (mean over seeds; windows per class in brackets):", "",
                   "| method | " + " | ".join(f"{c} ({r0['imagined']['counts'].get(c, 0)})" for c in classes) + " |",
                   "|---|" + "---|" * len(classes)]
    def add_row(row: str, scores: list[dict]) -> None:
        """One method's overall and per-class rows: the mean over its reports' scores."""
        accs = [sc["gt_accuracy"] for sc in scores]
        per_class = {c: statistics.mean(sc["per_category"][c] for sc in scores) for c in classes
                     if all(c in sc["per_category"] for sc in scores)}
        table[row] = {"mean": statistics.mean(accs), "std": statistics.pstdev(accs), "seeds": len(accs),
                      "per_category": per_class}
        lines.append(f"| {row} | {table[row]['mean']:.3f} | {table[row]['std']:.3f} | {len(accs)} | "
                     + ", ".join(f"{a:.2f}" for a in accs) + " |")
        class_lines.append(f"| {row} | " + " | ".join(f"{per_class[c]:.2f}" if c in per_class else "-"
                                                     for c in classes) + " |")

    for trained in ("imagined", "oracle"):
        group = [r for r in reports if r["trained_on"] == trained]
        for kind, words in LATENT_KINDS.items():
            if group:
                add_row(f"{_name(trained)} (trained on {LATENT_KINDS[trained]}, evaluated on {words})",
                        [r[kind] for r in group])
    for kind, words in LATENT_KINDS.items():  # the ceiling: the same for every narrator of one world model
        if all("probe" in r[kind] for r in reports):
            add_row(f"latent probe, fitted on the training data's train split (ceiling on {words})",
                    [r[kind]["probe"] for r in reports])
    if "missing" in r0["probe"]:
        lines.append(f"\nNo latent-probe ceiling: {r0['probe']['missing']}.")
    for trained in ("imagined", "oracle"):
        group = [r for r in reports if r["trained_on"] == trained]
        if not group:
            continue
        total: dict[str, Counter] = {}
        for r in group:
            for c, row in r["imagined"]["confusion"].items():
                total.setdefault(c, Counter()).update(row)
        predicted = sorted({p for row in total.values() for p in row} | set(total))
        class_lines += ["", f"Confusion, {_name(trained)} on imagined latents (rows: true, columns: narrated; "
                        f"{len(group)} seed(s) summed):", "",
                        "| true \\ narrated | " + " | ".join(predicted) + " |", "|---|" + "---|" * len(predicted)]
        class_lines += [f"| {c} | " + " | ".join(str(total[c][p]) for p in predicted) + " |" for c in sorted(total)]
    return table, "\n".join(lines + class_lines) + "\n"


def run_narration(args) -> dict:
    probes: dict = {}
    reports = [narration_report(p, args.data, args.max_episodes, args.episodes, train_data=args.train_data,
                                probe=args.probe, probes=probes) for p in args.bundle]
    table, markdown = markdown_tables(reports)
    print(markdown)
    return {"table": table, "bundles": reports, "markdown": markdown}
