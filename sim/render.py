"""A picture of an episode: one row per camera, evenly spaced frames, upscaled, written as PNG."""

from __future__ import annotations

from pathlib import Path

import numpy as np

GAP = 2  # pixels of white between frames


def strip(images: dict[str, np.ndarray], frames: int = 8, scale: int = 3) -> np.ndarray:
    """images: cam -> uint8 [T, H, W, 3]; returns uint8 [rows, cols, 3]."""
    if not images:
        raise ValueError("images: no camera frames to draw")
    length = min(len(v) for v in images.values())
    picks = np.linspace(0, length - 1, min(frames, length)).round().astype(int)
    rows = []
    for cam in images:
        tiles = [np.kron(images[cam][t], np.ones((scale, scale, 1), np.uint8)) for t in picks]
        h = tiles[0].shape[0]
        gap = np.full((h, GAP, 3), 255, np.uint8)
        rows.append(np.concatenate([x for tile in tiles for x in (tile, gap)][:-1], axis=1))
    gap = np.full((GAP, rows[0].shape[1], 3), 255, np.uint8)
    return np.concatenate([x for row in rows for x in (row, gap)][:-1], axis=0)


def save_png(image: np.ndarray, path: str | Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    plt.imsave(path, image)
    return path
