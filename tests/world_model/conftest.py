"""A small dataset with real dynamics, made by the tests: a bright square on each camera follows the
commanded position (first-order lag), so the future frames depend on the actions."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest

SIZE = 32  # the encoder works at any power-of-two size; small keeps the tests fast


def render(pos: np.ndarray, colour: tuple[int, int, int], scale: float) -> np.ndarray:
    img = np.full((SIZE, SIZE, 3), 40, np.uint8)
    img[SIZE // 2:, :, :] = 70  # a "table" so there is static structure to learn
    cx, cy = ((pos * scale + 1) / 2 * (SIZE - 8) + 4).astype(int)
    img[cy - 3:cy + 3, cx - 3:cx + 3] = colour
    return img


def moving_squares_episode(rng: np.random.Generator, length: int) -> dict[str, np.ndarray]:
    pos = rng.uniform(-0.8, 0.8, 2)
    targets = np.cumsum(rng.normal(0, 0.25, (length, 2)), 0) * 0.5 + pos
    targets = np.clip(targets, -1, 1)
    front, wrist, state, actions = [], [], [], []
    for t in range(length):
        front.append(render(pos, (230, 60, 60), 1.0))
        wrist.append(render(pos, (60, 230, 60), 0.5))
        action = np.concatenate([targets[t], [0.0] * 6]).astype(np.float32)
        state.append(np.concatenate([pos, [0.0] * 6]).astype(np.float32))
        actions.append(action)
        pos = pos + 0.5 * (targets[t] - pos)
    return {"front_image": np.stack(front), "wrist_image": np.stack(wrist),
            "state": np.stack(state), "actions": np.stack(actions)}


def write_dataset(path: Path, episodes: int, length: int, seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps({"task": "moving_squares", "cameras": ["front", "wrist"]})
        for i in range(episodes):
            ep = moving_squares_episode(rng, length)
            g = data.create_group(f"demo_{i}")
            g.attrs["num_samples"] = length
            g.attrs["behavior"] = "random_walk"
            g.create_dataset("actions", data=ep["actions"])
            obs = g.create_group("obs")
            for k in ("front_image", "wrist_image", "state"):
                obs.create_dataset(k, data=ep[k])
    return path


@pytest.fixture(scope="session")
def squares_file(tmp_path_factory) -> Path:
    return write_dataset(tmp_path_factory.mktemp("data") / "squares.hdf5", episodes=24, length=24)
