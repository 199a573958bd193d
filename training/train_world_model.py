"""`forewarn train-world-model`: fit the RSSM on a robomimic-style HDF5 file with DreamerV3 losses,
checkpointing as it goes, then write the model and an open-loop validation report."""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from models.normalize import MinMax
from models.world_model import PRESETS, WorldModel, WorldModelConfig
from training.checkpoint import load_checkpoint, save_checkpoint
from training.data import DataFileError, Episode, WindowSampler, dataset_info, dataset_splits, load_episodes


@dataclass
class TrainConfig:
    steps: int
    batch: int
    seq_len: int = 64
    lr: float = 1e-4
    eps: float = 1e-8
    clip: float = 1000.0


# DreamerV3 / FOREWARN optimiser settings; the CPU preset trades batch size for a higher rate so that
# it converges within a session.
TRAIN_PRESETS = {
    "paper": TrainConfig(steps=100_000, batch=16, lr=1e-4),
    "small": TrainConfig(steps=1500, batch=4, lr=3e-4),
    "tiny": TrainConfig(steps=200, batch=4, lr=1e-3),
}


def to_torch(batch: dict, device: torch.device) -> tuple[dict[str, torch.Tensor], torch.Tensor, torch.Tensor]:
    images = {c: torch.from_numpy(v).to(device) for c, v in batch["images"].items()}
    return images, torch.from_numpy(batch["proprio"]).to(device), torch.from_numpy(batch["actions"]).to(device)


def train_step(model: WorldModel, optimizer: torch.optim.Optimizer, batch: dict, clip: float) -> dict[str, float]:
    images, proprio, actions = to_torch(batch, model.device)
    is_first = torch.zeros(proprio.shape[:2], dtype=torch.bool)
    is_first[:, 0] = True  # every window starts from the initial state
    with torch.autocast("cuda", dtype=torch.bfloat16, enabled=model.device.type == "cuda"):
        loss, terms = model.loss(images, proprio, actions, is_first)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    terms["grad_norm"] = float(torch.nn.utils.clip_grad_norm_(model.parameters(), clip))
    optimizer.step()
    terms["loss"] = loss.item()
    return terms


@torch.no_grad()
def validation_loss(model: WorldModel, episodes: list[Episode], seq_len: int, batch: int = 8,
                    windows: int = 32) -> float:
    model.eval()
    sampler = WindowSampler(episodes, seq_len, seed=1234)  # fixed windows: comparable across steps
    losses = []
    for _ in range(max(1, windows // batch)):
        images, proprio, actions = to_torch(sampler.sample(batch), model.device)
        is_first = torch.zeros(proprio.shape[:2], dtype=torch.bool)
        is_first[:, 0] = True
        losses.append(float(model.loss(images, proprio, actions, is_first)[0]))
    model.train()
    return float(np.mean(losses))


@torch.no_grad()
def open_loop_errors(model: WorldModel, episodes: list[Episode], horizon: int, context: int = 1,
                     max_windows: int = 32) -> dict[str, list[float]]:
    """Per-step image MSE (pixels in [0, 1]) of decoded imagined frames vs. the real ones, from `context`
    observed frames then `horizon` - `context` imagined steps, next to copying the last observed frame."""
    model.eval()
    eps = [e for e in episodes if len(e) >= horizon][:max_windows]
    if not eps:
        raise ValueError(f"no validation episode has {horizon} steps")
    cams = model.cfg.cameras
    images = {c: torch.from_numpy(np.stack([e.images[c][:horizon] for e in eps])) for c in cams}
    proprio = torch.from_numpy(np.stack([e.proprio[:horizon] for e in eps]))
    actions = torch.from_numpy(np.stack([e.actions[:horizon] for e in eps]))
    latents = model.imagine_plans({c: v[:, :context] for c, v in images.items()}, proprio[:, :context],
                                  actions[:, context - 1:], obs_index=torch.arange(len(eps)),
                                  history_actions=actions[:, :context - 1])
    decoded = model.decode(latents[:, 1:])
    real = torch.cat([images[c][:, context:] for c in cams], -1).float() / 255
    imagined = torch.cat([decoded[c].cpu() for c in cams], -1).float() / 255
    last = torch.cat([images[c][:, context - 1:context] for c in cams], -1).float() / 255
    mse = (imagined - real).square().mean((0, 2, 3, 4))
    copy = (last - real).square().mean((0, 2, 3, 4))
    model.train()
    return {"step": list(range(context, horizon)), "model_mse": mse.tolist(), "copy_last_mse": copy.tolist()}


def plot_open_loop(errors: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(errors["step"], errors["model_mse"], label="world model (imagined)")
    ax.plot(errors["step"], errors["copy_last_mse"], label="copy last frame", linestyle="--")
    ax.set_xlabel("steps ahead of the observed frame")
    ax.set_ylabel("image MSE")
    ax.set_title("Open-loop prediction error, held-out episodes")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_curve(history: list[dict], path: Path) -> None:
    """Training loss (mean since the previous validation) and validation loss against the step."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = [h["step"] for h in history]
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(steps, [h["train_loss"] for h in history], label="train (mean since last validation)")
    ax.plot(steps, [h["val_loss"] for h in history], label="validation (held-out episodes)", marker="o", ms=3)
    ax.set_yscale("log")
    ax.set_xlabel("gradient step")
    ax.set_ylabel("world-model loss")
    ax.set_title("World-model training")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def train(data: Path, out: Path, preset: str = "small", steps: int | None = None, batch: int | None = None,
          lr: float | None = None, seq_len: int | None = None, split_seed: int = 0, seed: int = 0,
          checkpoint_every: int = 250, device: str | None = None, resume: bool = True,
          progress: bool = True, minutes: float | None = None, patience: int | None = None,
          init: Path | None = None) -> dict:
    """Train on the dataset's train split, validate on its val split every `checkpoint_every` steps and
    keep the best validated weights in `out`; stop at `steps`, at the `minutes` budget (a rerun resumes)
    or after `patience` validations without improvement (converged). The test split is never read.
    `init` warm-starts from a trained world model (a bundle's or a run's, same config, its own
    normalisation): more steps for an undertrained model without repeating the ones it had."""
    tc = TRAIN_PRESETS[preset]
    tc = TrainConfig(steps or tc.steps, batch or tc.batch, seq_len or tc.seq_len, lr or tc.lr, tc.eps, tc.clip)
    dev = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    torch.manual_seed(seed)
    splits = dataset_splits(load_episodes(data), split_seed)
    train_eps, val_eps = splits["train"], splits["val"] or splits["train"]
    if seq_len is None:  # short episodes (a 10 Hz arm's few seconds): windows as long as the shortest one
        tc.seq_len = min(tc.seq_len, *(len(e) for e in train_eps + val_eps))
    first = train_eps[0]
    info = dataset_info(data)
    image_size = next(iter(first.images.values())).shape[1]
    cfg = WorldModelConfig.preset(preset, cameras=tuple(first.images), image_size=image_size,
                                  proprio_dim=first.proprio.shape[1], action_dim=first.actions.shape[1])
    if init is not None:
        model = WorldModel.load(init, dev)
        if model.cfg.to_json() != cfg.to_json():
            raise ValueError(f"--init {init}: its config {model.cfg.to_json()} is not the {preset!r} preset's for this "
                             f"dataset ({cfg.to_json()})")
    else:
        model = WorldModel(cfg, MinMax.fit(np.concatenate([e.proprio for e in train_eps])),
                           MinMax.fit(np.concatenate([e.actions for e in train_eps]))).to(dev)
    optimizer = torch.optim.Adam(model.parameters(), lr=tc.lr, eps=tc.eps)
    out.mkdir(parents=True, exist_ok=True)
    ckpt = out / "checkpoint"
    start_step, history, best, stopped = 0, [], {"val_loss": float("inf"), "step": 0}, "steps"
    if resume and (ckpt / "state.json").exists():
        meta = load_checkpoint(ckpt, model, optimizer)
        if meta["config"] != cfg.to_json() or meta.get("split_seed", 0) != split_seed:
            raise ValueError(f"{ckpt} was written for a different config or split; use another --out or --no-resume")
        start_step, history, best = meta["step"], meta["history"], meta.get("best", best)
    sampler = WindowSampler(train_eps, tc.seq_len, seed=seed + start_step)

    def checkpoint(step: int) -> None:
        save_checkpoint(ckpt, model, optimizer, {"step": step, "config": cfg.to_json(), "history": history,
                                                 "best": best, "split_seed": split_seed, "data": str(data),
                                                 "preset": preset, "init": str(init) if init else None})

    deadline = time.time() + minutes * 60 if minutes else float("inf")
    model.train()
    bar = tqdm(range(start_step, tc.steps), initial=start_step, total=tc.steps, disable=not progress,
               desc="world model", dynamic_ncols=True)
    step, since = start_step, []
    try:
        for step in bar:
            terms = train_step(model, optimizer, sampler.sample(tc.batch), tc.clip)
            since.append(terms["loss"])
            bar.set_postfix({k: f"{terms[k]:.3g}" for k in ("loss", "image", "proprio", "dyn", "rep")})
            last = step + 1 == tc.steps or time.time() > deadline
            if (step + 1) % checkpoint_every == 0 or last:
                val = validation_loss(model, val_eps, tc.seq_len)
                history.append({"step": step + 1, "train": terms, "train_loss": float(np.mean(since)),
                                "val_loss": val})
                since = []
                if val < best["val_loss"]:
                    best = {"val_loss": val, "step": step + 1}
                    model.eval()
                    model.save(out)  # the best validated weights so far are always the written model
                    model.train()
                checkpoint(step + 1)
                if patience and len(history) - 1 - _best_index(history) >= patience:
                    stopped = "converged"
                    break
                if time.time() > deadline:
                    stopped = "time budget"
                    break
    except KeyboardInterrupt:
        checkpoint(step)
        bar.close()
        print(f"interrupted at step {step}; checkpoint in {ckpt} (rerun the same command to resume)")
        raise
    bar.close()
    model = WorldModel.load(out, dev)
    errors = open_loop_errors(model, val_eps, min(tc.seq_len, min(len(e) for e in val_eps)))
    plot_open_loop(errors, out / "open_loop.png")
    plot_curve(history, out / "validation_curve.png")
    report = {"preset": preset, "init": str(init) if init else None, "steps": tc.steps, "seq_len": tc.seq_len,
              "steps_run": history[-1]["step"] if history else start_step,
              "stopped": stopped, "best": best, "train_episodes": len(train_eps), "val_episodes": len(splits["val"]),
              "split": {"seed": split_seed, **{k: [e.name for e in v] for k, v in splits.items() if k != "test"}},
              "dataset": info.get("env_args", {}), "history": history, "open_loop": errors,
              "open_loop_mean": {"model": float(np.mean(errors["model_mse"])),
                                 "copy_last": float(np.mean(errors["copy_last_mse"]))}}
    (out / "training_report.json").write_text(json.dumps(report, indent=2))
    return report


def _best_index(history: list[dict]) -> int:
    return min(range(len(history)), key=lambda i: history[i]["val_loss"])


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", type=Path, required=True, help="robomimic-style HDF5 dataset")
    p.add_argument("--out", type=Path, required=True, help="output directory (model, checkpoints, report)")
    p.add_argument("--preset", choices=sorted(PRESETS), default="small")
    p.add_argument("--steps", type=int, help="gradient steps (default: the preset's)")
    p.add_argument("--batch", type=int, help="windows per batch (default: the preset's)")
    p.add_argument("--seq-len", type=int, help="window length (default 64, or the shortest episode's length)")
    p.add_argument("--lr", type=float, help="Adam learning rate (default: the preset's)")
    p.add_argument("--split-seed", type=int, default=0,
                   help="seed of the dataset's train/val/test episode split (the narrator must use the same)")
    p.add_argument("--checkpoint-every", type=int, default=250, help="validate and checkpoint every N steps")
    p.add_argument("--minutes", type=float, help="time budget for this run; rerun the command to resume")
    p.add_argument("--patience", type=int,
                   help="stop after this many validations without a better validation loss (converged)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", help="cpu or cuda (default: cuda when available)")
    p.add_argument("--threads", type=int, help="torch CPU threads (default: torch's; 1 on a shared machine)")
    p.add_argument("--no-resume", dest="resume", action="store_false", help="ignore an existing checkpoint")
    p.add_argument("--init", type=Path,
                   help="warm-start from a trained world model directory (a bundle's or a run's; same preset)")


def run(args: argparse.Namespace) -> int:
    t0 = time.time()
    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        report = train(args.data, args.out, args.preset, args.steps, args.batch, args.lr, args.seq_len,
                       args.split_seed, args.seed, args.checkpoint_every, args.device, args.resume,
                       minutes=args.minutes, patience=args.patience, init=args.init)
    except DataFileError as e:
        print(f"error: bad dataset: {e}", file=sys.stderr)
        return 2
    except (ValueError, FileNotFoundError) as e:  # a checkpoint or --init that does not fit this run
        print(f"error: {e}", file=sys.stderr)
        return 2
    ol = report["open_loop_mean"]
    print(f"{report['stopped']} after {report['steps_run']} steps ({time.time() - t0:.0f} s this run); best "
          f"validation loss {report['best']['val_loss']:.4g} at step {report['best']['step']}; open-loop image MSE: "
          f"model {ol['model']:.5f} vs copy-last {ol['copy_last']:.5f}; wrote {args.out}/world_model.safetensors, "
          "validation_curve.png, open_loop.png, training_report.json")
    return 0
