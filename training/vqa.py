"""VQA dataset for narrator training: (16 world-model latents of a 64-step plan window, ground-truth
narration) pairs built from a dataset file and a frozen world model.

FOREWARN (default): the latents the service will see, i.e. the posterior of the window's first
observation followed by the prior along the window's actions (`imagine_plans`). Oracle (ablation):
posterior latents of the real frames of the window (`posterior_latents`). Both are downsampled to 16
evenly spaced states. Train / validation / test are split by whole episodes."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from models.steering import imagine
from models.world_model import WorldModel, downsample
from training.data import DataFileError, Episode, dataset_splits, load_episodes


@dataclass
class VQASet:
    latents: torch.Tensor  # [N, n, D] float32 (cpu)
    narrations: list[str]
    categories: list[str]
    phases: list[str]
    episodes: list[str]  # the episode each window comes from
    task: str = ""
    extra: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.narrations)


@dataclass
class Window:
    episode: Episode
    start: int
    end: int
    narration: str
    category: str
    phase: str


def windows(episodes: list[Episode]) -> list[Window]:
    """One window per recorded segment (a plan of T steps) with its ground-truth narration: the
    segment's canonical phrasing where the dataset has one (see sim.outcome.phrase), else its narration."""
    out = []
    for ep in episodes:
        for i, seg in enumerate(ep.segments):
            if "narration" not in seg:
                raise DataFileError(f"{ep.name}: segment {i} has no 'narration'")
            start, end = int(seg["start"]), int(seg["end"])
            if not 0 <= start < end <= len(ep):
                raise DataFileError(f"{ep.name}: segment {i} spans [{start}, {end}), "
                                    f"outside the episode's {len(ep)} steps")
            text = seg.get("canonical_narration") or seg["narration"]
            out.append(Window(ep, start, end, text, seg.get("category", ""), seg.get("phase", "")))
    return out


@torch.no_grad()
def window_latents(wm: WorldModel, items: list[Window], oracle: bool = False, n: int = 16,
                   batch: int = 32, progress: bool = True) -> torch.Tensor:
    """[N, n, D] latents of windows: imagined from the first frame (default) or posterior (oracle)."""
    out = []
    cams = wm.cfg.cameras
    for i in tqdm(range(0, len(items), batch), desc="oracle latents" if oracle else "imagined latents",
                  disable=not progress, unit="batch"):
        chunk = items[i:i + batch]
        lengths = {w.end - w.start for w in chunk}
        if len(lengths) != 1:  # windows in one batch must share T; group them
            out += [window_latents(wm, [w], oracle, n, 1, False) for w in chunk]
            continue
        if oracle:
            plans = torch.from_numpy(np.stack([w.episode.actions[w.start:w.end] for w in chunk]))
            images = {c: torch.from_numpy(np.stack([w.episode.images[c][w.start:w.end] for w in chunk])) for c in cams}
            proprio = torch.from_numpy(np.stack([w.episode.proprio[w.start:w.end] for w in chunk]))
            out.append(downsample(wm.posterior_latents(images, proprio, plans), n).float().cpu())
        else:  # each window's plan from its first observation
            observations = [{"images": {c: w.episode.images[c][w.start] for c in cams},
                             "proprio": w.episode.proprio[w.start]} for w in chunk]
            out += imagine(wm, observations, [w.episode.actions[w.start:w.end][None] for w in chunk], n)
    return torch.cat(out) if out else torch.zeros(0, n, wm.latent_dim)


def build_vqa(data: Path, wm: WorldModel, oracle: bool = False, split_seed: int = 0, n: int = 16,
              splits: tuple[str, ...] = ("train", "val", "test")) -> dict[str, VQASet]:
    """{"train", "val", "test"} VQA sets on the dataset's episode split (`dataset_splits`, the one the
    world model trained on); the latents are computed for `splits` only."""
    from training.data import dataset_info

    episodes = load_episodes(data, list(wm.cfg.cameras))
    task = (dataset_info(data).get("env_args") or {}).get("task", "")
    sets = {}
    for name, eps in dataset_splits(episodes, split_seed).items():
        if name not in splits:
            continue
        ws = windows(eps)
        sets[name] = VQASet(window_latents(wm, ws, oracle, n), [w.narration for w in ws], [w.category for w in ws],
                            [w.phase for w in ws], [w.episode.name for w in ws], task,
                            {"oracle": oracle, "episodes": sorted({w.episode.name for w in ws}),
                             "horizon": ws[0].end - ws[0].start if ws else 0})
    return sets


def held_out_narrated(bundle, data: Path, batch: int = 8) -> tuple[VQASet, list[str]]:
    """The test set of `data` as the bundle's narrator training split it, and the bundle's narrations of
    its imagined latents. Bundles written before `split_seed` was recorded split with their seed."""
    training = bundle.manifest.get("training", {})
    split_seed = int(training.get("split_seed", training.get("seed", 0)))
    test = build_vqa(data, bundle.world_model, split_seed=split_seed, splits=("test",))["test"]
    with torch.no_grad():
        texts = [t for i in range(0, len(test), batch) for t in bundle.narrator.narrate(test.latents[i:i + batch])]
    return test, texts
