"""`forewarn bundle build`: the whole chain from a dataset and narration labels to a bundle to serve:
data (a robomimic-style HDF5 file, or a LeRobot folder imported to one) -> labels -> world model ->
verifier (reused or trained) -> VQA set + narrator, written as the bundle -> report.

Every stage records its inputs and result in <work>/build.json; a rerun of the same command skips the
finished stages, and the world model and a trained verifier resume from their checkpoints."""

from __future__ import annotations

import hashlib
import json
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from models.backbone import DEFAULT_BACKBONE
from models.bundle import Bundle, BundleError
from models.verifiers.cross_encoder import BUNDLE_DIR as CROSS_ENCODER_DIR
from models.verifiers.cross_encoder import CONFIG_FILE as CROSS_ENCODER_CONFIG
from models.verifiers.local import META_FILE
from training import labels as labelling
from training.data import DataFileError


@dataclass
class BuildOptions:
    data: Path  # HDF5 file or LeRobot folder
    out: Path  # the bundle directory
    work: Path  # intermediate files, checkpoints, build.json, report.json
    labels: Path | None = None
    labels_from: str | None = None  # "module:function"
    skip_unlabeled: bool = False
    cameras: list[str] | None = None
    proprio_key: str = "observation.state"
    action_key: str = "action"
    task: str | None = None
    preset: str = "small"
    wm_steps: int | None = None
    wm_minutes: float | None = None
    wm_patience: int | None = None
    world_model: Path | None = None  # a trained world model to use instead of training one
    backbone: str = DEFAULT_BACKBONE
    narrator_epochs: int = 10
    narrator_minutes: float = 15.0
    narrator_batch: int = 8
    val_every: int | None = None
    narrator_patience: int | None = None
    balance: float = 0.5
    verifier_from: list[Path] = field(default_factory=list)
    train_verifier: bool = False
    verifier_steps: int = 3000
    verifier_minutes: float = 60.0
    seed: int = 0
    split_seed: int = 0
    device: str | None = None
    progress: bool = True


class Stages:
    """build.json: per stage the inputs it ran with and its result; a stage whose inputs are unchanged
    is not run again."""

    def __init__(self, path: Path):
        self.path = path
        self.state = json.loads(path.read_text()) if path.is_file() else {}

    def run(self, name: str, inputs: dict, fn):
        done = self.state.get(name)
        if done and done["inputs"] == inputs:
            print(f"== {name}: done in an earlier run, reused", flush=True)
            return done["result"]
        print(f"== {name}", flush=True)
        t0 = time.time()
        result = fn()
        self.state[name] = {"inputs": inputs, "result": result, "seconds": round(time.time() - t0, 1)}
        self.path.write_text(json.dumps(self.state, indent=2, default=str))
        return result


def _digest(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _file_digest(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:16]


def _size_mb(path: Path) -> float:
    files = [path] if path.is_file() else [f for f in path.rglob("*") if f.is_file()]
    return round(sum(f.stat().st_size for f in files) / 1e6, 1)


def prepare_data(o: BuildOptions, stages: Stages) -> Path:
    """The labelled HDF5 file the trainers read."""
    from models.world_model import WorldModelConfig

    src = Path(o.data)
    if src.is_dir():
        from training.lerobot import import_lerobot

        imported = o.work / "imported.hdf5"
        settings = {"data": str(src.resolve()), "cameras": o.cameras, "proprio_key": o.proprio_key,
                    "action_key": o.action_key, "task": o.task,
                    "image_size": WorldModelConfig.preset(o.preset).image_size}
        stages.run("import", settings, lambda: import_lerobot(src, imported, progress=o.progress,
                                                             **{k: v for k, v in settings.items() if k != "data"}))
        src = imported
    elif not src.is_file():
        raise DataFileError(f"{src}: no such file or folder")
    if o.labels is None and o.labels_from is None:
        labelling.check_narrated(src)
        return src
    rows = (labelling.read_label_file(o.labels) if o.labels is not None
            else labelling.compute_labels(labelling.label_function(o.labels_from), src))
    segments = labelling.check_labels(rows, labelling.episode_lengths(src), o.skip_unlabeled)
    labelled = o.work / "data.hdf5"
    stages.run("labels", {"data": _file_digest(src), "segments": _digest(segments)},
               lambda: {"episodes": len(segments), "segments": sum(map(len, segments.values())),
                        "file": str(labelling.write_labelled(src, labelled, segments))})
    return labelled


def resolve_verifier(o: BuildOptions, stages: Stages) -> tuple[Path | None, Path | None]:
    """(train-verifier LoRA adapter directory or None, cross-encoder directory or None) from the
    --verifier-from sources (a bundle, a train-task-verifier run or its verifier/, a train-verifier
    adapter) and, when asked, a cross-encoder trained here."""
    lora, cross = None, None
    for source in map(Path, o.verifier_from):
        if (source / "bundle.json").is_file():
            manifest = Bundle.read_manifest(source)
            if manifest["lm"].get("verifier_adapter"):
                lora = _adapter_with_prompts(source / manifest["lm"]["verifier_adapter"], manifest,
                                             o.work / "verifier_adapter")
            if manifest["verifier"].get("kind") == "cross_encoder":
                cross = source / manifest["verifier"].get("dir", CROSS_ENCODER_DIR)
        elif (source / CROSS_ENCODER_CONFIG).is_file() or (source / "verifier" / CROSS_ENCODER_CONFIG).is_file():
            cross = source if (source / CROSS_ENCODER_CONFIG).is_file() else source / "verifier"
        elif (source / META_FILE).is_file():
            lora = source
        else:
            raise BundleError(f"--verifier-from {source}: not a bundle, a train-task-verifier run or a "
                              f"train-verifier adapter (no bundle.json, {CROSS_ENCODER_CONFIG} or {META_FILE})")
    if o.train_verifier:
        from training import train_task_verifier

        run_dir = o.work / "verifier"

        def train() -> dict:
            report = train_task_verifier.train(out=run_dir, steps=o.verifier_steps, minutes=o.verifier_minutes,
                                               seed=o.seed, device=o.device or "cpu")
            if report["step"] < o.verifier_steps and report["train_seconds"] < o.verifier_minutes * 60 - 1:
                raise KeyboardInterrupt  # stopped early by the user: resume on the next run
            return {"step": report["step"], "best": report["best"]}

        stages.run("verifier", {"steps": o.verifier_steps, "minutes": o.verifier_minutes, "seed": o.seed}, train)
        cross = run_dir / "verifier"
    return lora, cross


def _adapter_with_prompts(adapter: Path, manifest: dict, out: Path) -> Path:
    """A bundle's verifier adapter as a train-verifier directory: the adapter and the prompts it was
    trained with (the narrator must share them), which the bundle keeps in its manifest."""
    shutil.rmtree(out, ignore_errors=True)
    shutil.copytree(adapter, out)
    prompts = manifest["lm"].get("prompts") or {}
    prior = manifest["verifier"].get("position_prior", {}) if manifest["verifier"]["kind"] == "verifier" else {}
    (out / META_FILE).write_text(json.dumps({"prompts": prompts, "position_prior": prior}))
    return out


def add_progress(bundle_dir: Path, data: Path) -> dict | None:
    """The bundle's progress table (training/progress.py) from its narrator's training episodes, written
    into it; None where the labels say no episode succeeded or the narrator has no readout (the bundle
    then steers every step without weighing progress)."""
    from training.progress import progress_table

    training = Bundle.read_manifest(bundle_dir).get("training") or {}
    classes = (training.get("readout_probe") or {}).get("classes")
    table = classes and progress_table(labelling.dataset_segments(data), classes, training["split"]["train"])
    if table:
        Bundle.with_progress(bundle_dir, table, bundle_dir)
    return table or None


def narration_accuracy(bundle_dir: Path, data: Path, max_episodes: int | None = None) -> dict:
    """Held-out narration accuracy of the bundle on its test episodes (as `forewarn eval narration`: the
    simulator's outcome categories for its tasks, the nearest labelled narration for any other data),
    and the latent probe's on the same windows, fitted on the train split: the narrator's ceiling."""
    from training.eval_narration import narration_report

    report = narration_report(bundle_dir, data, max_episodes, train_data=data)
    return {"metric": report["metric"], "windows": report["windows"], "imagined": report["imagined"]["gt_accuracy"],
            "oracle": report["oracle"]["gt_accuracy"], "per_category": report["imagined"]["per_category"],
            "probe": {kind: {"gt_accuracy": report[kind]["probe"]["gt_accuracy"],
                             "per_category": report[kind]["probe"]["per_category"]} for kind in ("imagined", "oracle")}
            if "probe" in report["imagined"] else report["probe"],
            "examples": report["imagined"]["examples"][:4]}


def build(o: BuildOptions) -> dict:
    from training import train_narrator, train_world_model

    t0 = time.time()
    o.work.mkdir(parents=True, exist_ok=True)
    stages = Stages(o.work / "build.json")
    data = prepare_data(o, stages)
    data_id = _file_digest(data)
    wm_dir = o.world_model or o.work / "world_model"

    def world_model() -> dict:
        if o.world_model is not None:  # trained elsewhere (e.g. on a GPU): its own report says how
            report = json.loads((wm_dir / "training_report.json").read_text())
        else:
            report = train_world_model.train(data=data, out=wm_dir, preset=o.preset, steps=o.wm_steps, seed=o.seed,
                                             split_seed=o.split_seed, minutes=o.wm_minutes, patience=o.wm_patience,
                                             device=o.device, progress=o.progress)
        best = report.get("best") or {}
        return {"steps": report.get("steps_run"), "val_loss": best.get("val_loss"), "best_step": best.get("step"),
                "stopped": report.get("stopped"), "open_loop_mse": report.get("open_loop_mean")}

    inputs = ({"reused": str(o.world_model), "weights": _file_digest(wm_dir / "world_model.safetensors")}
              if o.world_model is not None else
              {"data": data_id, "preset": o.preset, "steps": o.wm_steps, "minutes": o.wm_minutes,
               "patience": o.wm_patience, "seed": o.seed, "split_seed": o.split_seed})
    wm = stages.run("world model", inputs, world_model)
    lora, cross = resolve_verifier(o, stages)

    def narrator() -> dict:
        info = train_narrator.train(data=data, world_model=wm_dir, out=o.out, verifier=lora, backbone=o.backbone,
                                    minutes=o.narrator_minutes, epochs=o.narrator_epochs, batch=o.narrator_batch,
                                    seed=o.seed, split_seed=o.split_seed, device=o.device, val_every=o.val_every,
                                    patience=o.narrator_patience, balance=o.balance,
                                    checkpoint=o.work / "narrator_checkpoint")
        if info["stopped"] == "interrupted":  # the bundle holds the best so far; a rerun resumes
            raise KeyboardInterrupt
        if cross is not None:
            Bundle.with_cross_encoder(o.out, cross, o.out)
        return {"best": info["best"], "steps": info["steps"], "stopped": info["stopped"],
                "episodes": {k: len(v) for k, v in info["split"].items()}}

    narr = stages.run("narrator", {"data": data_id, "world_model": wm, "backbone": o.backbone,
                                   "epochs": o.narrator_epochs, "minutes": o.narrator_minutes,
                                   "batch": o.narrator_batch, "seed": o.seed, "split_seed": o.split_seed,
                                   "patience": o.narrator_patience, "balance": o.balance, "out": str(o.out),
                                   "verifier": [str(lora), str(cross)]}, narrator)
    progress = add_progress(o.out, data)
    accuracy = stages.run("narration accuracy", {"bundle": Bundle.read_manifest(o.out)["id"], "data": data_id},
                          lambda: narration_accuracy(o.out, data))
    manifest = Bundle.read_manifest(o.out)
    report = {"bundle": str(o.out), "bundle_id": f"{manifest['name']}@{manifest['id']}",
              "world_model": wm, "narrator": narr, "progress": progress, "narration_accuracy": accuracy,
              "verifier": manifest["verifier"], "sizes_mb": {"data": _size_mb(data), "bundle": _size_mb(o.out)},
              "stage_seconds": {k: v["seconds"] for k, v in stages.state.items()},
              "seconds": round(time.time() - t0, 1), "options": asdict(o)}
    (o.work / "report.json").write_text(json.dumps(report, indent=2, default=str))
    return report


def _probe_line(acc: dict) -> str:
    probe = acc["probe"]
    if "imagined" not in probe:
        return f"no latent probe ceiling: {probe['missing']}"
    imagined = probe["imagined"]["gt_accuracy"]
    return (f"latent probe ceiling (fitted on the train split): imagined {imagined:.3f}, posterior "
            f"{probe['oracle']['gt_accuracy']:.3f}; narrator - imagined probe {acc['imagined'] - imagined:+.3f}")


def summary(report: dict) -> str:
    wm, narr, acc = report["world_model"], report["narrator"], report["narration_accuracy"]
    lines = [f"bundle {report['bundle']} ({report['bundle_id']}, {report['sizes_mb']['bundle']} MB; "
             f"data {report['sizes_mb']['data']} MB)",
             f"world model: {wm['steps']} steps, validation loss {wm['val_loss']:.4g}",
             f"narrator: {narr['steps']} steps ({narr['stopped']}), best on validation "
             + ", ".join(f"{k} {v:.3g}" for k, v in narr["best"].items()) + f"; episodes {narr['episodes']}",
             f"held-out narration accuracy ({acc['metric']}, {acc['windows']} windows): imagined "
             f"{acc['imagined']:.3f}" + (f", oracle {acc['oracle']:.3f}" if "oracle" in acc else ""),
             _probe_line(acc),
             f"verifier: {report['verifier'].get('kind')}",
             "stages (s): " + ", ".join(f"{k} {v}" for k, v in report["stage_seconds"].items())]
    return "\n".join(lines)
