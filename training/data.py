"""Reader for robomimic-style HDF5 datasets (data/demo_N/obs/<camera>_image, obs/state, actions) with
checks that name the demo and the key, and the length-weighted window sampler used for training."""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

IMAGE_SUFFIX = "_image"


class DataFileError(ValueError):
    """A dataset file that does not follow the expected layout; the message names the demo and key."""


@dataclass
class Episode:
    name: str
    images: dict[str, np.ndarray]  # camera -> uint8 [T, H, W, 3]
    proprio: np.ndarray  # float32 [T, P]
    actions: np.ndarray  # float32 [T, A]
    attrs: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.actions)

    @property
    def segments(self) -> list[dict]:
        """One entry per plan executed in the episode; the whole episode when none are recorded."""
        return self.attrs.get("segments") or [{"start": 0, "end": len(self)}]


def _demo_order(name: str) -> tuple[int, str]:
    m = re.fullmatch(r"demo_(\d+)", name)
    return (int(m.group(1)) if m else 1 << 30, name)


def _attrs(node: h5py.HDFObject) -> dict:
    out = {}
    for k, v in node.attrs.items():
        if isinstance(v, bytes):
            v = v.decode()
        if isinstance(v, str) and v[:1] in "[{":
            try:
                v = json.loads(v)
            except json.JSONDecodeError:
                pass
        elif isinstance(v, np.generic):
            v = v.item()
        out[k] = v
    return out


def _read(group: h5py.Group, key: str, demo: str, dtype=None) -> np.ndarray:
    if key not in group:
        raise DataFileError(f"{demo}: missing key '{key}'")
    node = group[key]
    if not isinstance(node, h5py.Dataset):
        raise DataFileError(f"{demo}: '{key}' is a group, expected an array")
    return node[()] if dtype is None else node[()].astype(dtype, copy=False)


def dataset_info(path: str | Path) -> dict:
    """The file-level attributes (data.attrs, e.g. env_args) without reading any demo."""
    with h5py.File(path, "r") as f:
        if "data" not in f:
            raise DataFileError(f"{path}: missing group 'data'")
        return _attrs(f["data"])


def load_episodes(path: str | Path, cameras: list[str] | None = None) -> list[Episode]:
    """Read every demo; `cameras` defaults to all `<camera>_image` keys of the first demo."""
    path = Path(path)
    if not path.is_file():
        raise DataFileError(f"{path}: no such file")
    episodes = []
    with h5py.File(path, "r") as f:
        if "data" not in f:
            raise DataFileError(f"{path}: missing group 'data'")
        names = sorted(f["data"].keys(), key=_demo_order)
        if not names:
            raise DataFileError(f"{path}: 'data' holds no demos")
        for name in names:
            demo = f["data"][name]
            where = f"data/{name}"
            if "obs" not in demo:
                raise DataFileError(f"{where}: missing key 'obs'")
            obs = demo["obs"]
            if cameras is None:
                cameras = sorted(k[: -len(IMAGE_SUFFIX)] for k in obs if k.endswith(IMAGE_SUFFIX))
                if not cameras:
                    raise DataFileError(f"{where}: no '<camera>{IMAGE_SUFFIX}' arrays under 'obs'")
            actions = _read(demo, "actions", where, np.float32)
            proprio = _read(obs, "state", where + "/obs", np.float32)
            images = {c: _read(obs, c + IMAGE_SUFFIX, where + "/obs") for c in cameras}
            _check(where, actions, proprio, images)
            episodes.append(Episode(name, images, proprio, actions, _attrs(demo)))
    return episodes


def _check(where: str, actions: np.ndarray, proprio: np.ndarray, images: dict[str, np.ndarray]) -> None:
    if actions.ndim != 2:
        raise DataFileError(f"{where}/actions: expected rank 2 [T, A], got shape {list(actions.shape)}")
    if proprio.ndim != 2:
        raise DataFileError(f"{where}/obs/state: expected rank 2 [T, P], got shape {list(proprio.shape)}")
    t = len(actions)
    if t == 0:
        raise DataFileError(f"{where}/actions: empty")
    if len(proprio) != t:
        raise DataFileError(f"{where}/obs/state: length {len(proprio)} != actions length {t}")
    for cam, img in images.items():
        key = f"{where}/obs/{cam}{IMAGE_SUFFIX}"
        if img.ndim != 4 or img.shape[-1] != 3:
            raise DataFileError(f"{key}: expected rank 4 [T, H, W, 3], got shape {list(img.shape)}")
        if img.dtype != np.uint8:
            raise DataFileError(f"{key}: expected uint8 pixels, got {img.dtype}")
        if len(img) != t:
            raise DataFileError(f"{key}: length {len(img)} != actions length {t}")
    for key, arr in ((f"{where}/actions", actions), (f"{where}/obs/state", proprio)):
        if not np.isfinite(arr).all():
            raise DataFileError(f"{key}: contains NaN or Inf")


def split_episodes(episodes: list[Episode], val_fraction: float, seed: int) -> tuple[list[Episode], list[Episode]]:
    """Hold out whole episodes (never windows of a training episode) for validation."""
    order = np.random.default_rng(seed).permutation(len(episodes))
    n_val = int(round(len(episodes) * val_fraction)) if len(episodes) > 1 else 0
    n_val = min(max(n_val, 1 if val_fraction > 0 and len(episodes) > 1 else 0), len(episodes) - 1)
    val = {int(i) for i in order[:n_val]}
    return ([e for i, e in enumerate(episodes) if i not in val], [e for i, e in enumerate(episodes) if i in val])


SPLIT_FRACTIONS = {"val": 0.1, "test": 0.15}


def dataset_splits(episodes: list[Episode], seed: int = 0, val_fraction: float = SPLIT_FRACTIONS["val"],
                   test_fraction: float = SPLIT_FRACTIONS["test"]) -> dict[str, list[Episode]]:
    """The one train / val / test split of a dataset by whole episodes, shared by the world model and the
    narrator: the test episodes that narration is evaluated on never train either of them."""
    rest, test = split_episodes(episodes, test_fraction, seed)
    train, val = split_episodes(rest, val_fraction / max(1e-9, 1 - test_fraction), seed + 1)
    return {"train": train, "val": val, "test": test}


class WindowSampler:
    """Random [L]-step windows; an episode is picked in proportion to its number of windows, so every
    window in the dataset is equally likely (long episodes are not under-sampled)."""

    def __init__(self, episodes: list[Episode], length: int, seed: int = 0):
        self.episodes = [e for e in episodes if len(e) >= length]
        if not self.episodes:
            longest = max((len(e) for e in episodes), default=0)
            raise DataFileError(f"no episode is at least {length} steps long (longest: {longest})")
        self.length = length
        counts = np.array([len(e) - length + 1 for e in self.episodes], dtype=np.float64)
        self.weights = counts / counts.sum()
        self.rng = np.random.default_rng(seed)

    def sample(self, batch: int) -> dict[str, np.ndarray | dict[str, np.ndarray]]:
        picks = self.rng.choice(len(self.episodes), size=batch, p=self.weights)
        windows = [self.window(self.episodes[i], int(self.rng.integers(0, len(self.episodes[i]) - self.length + 1)))
                   for i in picks]
        return stack_windows(windows)

    def window(self, ep: Episode, start: int) -> dict:
        sl = slice(start, start + self.length)
        return {"images": {c: v[sl] for c, v in ep.images.items()}, "proprio": ep.proprio[sl],
                "actions": ep.actions[sl]}


def stack_windows(windows: list[dict]) -> dict:
    return {
        "images": {c: np.stack([w["images"][c] for w in windows]) for c in windows[0]["images"]},
        "proprio": np.stack([w["proprio"] for w in windows]),
        "actions": np.stack([w["actions"] for w in windows]),
    }
