"""Pictures of episodes: one row per camera, evenly spaced frames, upscaled, written as PNG; and the
demo's labelled figure of steering decisions."""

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


def decisions_figure(decisions: list[dict], path: str | Path, frames: int = 8) -> Path:
    """One panel per steering decision: its frames with each row labelled (real / imagined, camera),
    and beside them every candidate's narration and score, the chosen one marked.
    decision: {"title": str, "rows": {label: uint8 [T, H, W, 3]}, "candidates": [{"narration", "score",
    "chosen"}]}."""
    import textwrap

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    heights = [len(d["rows"]) for d in decisions]
    fig, axes = plt.subplots(len(decisions), 2, figsize=(15, 1.15 * sum(heights) + 0.5 * len(decisions)),
                             gridspec_kw={"width_ratios": [1.25, 1], "height_ratios": heights}, squeeze=False)
    for (ax_img, ax_txt), d in zip(axes, decisions, strict=True):
        picture = strip(d["rows"], frames, scale=1)
        ax_img.imshow(picture)
        row_h = (picture.shape[0] + GAP) / len(d["rows"])
        ax_img.set_yticks([row_h * (i + 0.5) for i in range(len(d["rows"]))], list(d["rows"]), fontsize=9)
        ax_img.set_xticks([])
        ax_img.set_title(d["title"], fontsize=10, loc="left")
        ax_txt.axis("off")
        lines = []
        for i, c in enumerate(d["candidates"]):
            mark = "-> " if c["chosen"] else "   "
            wrapped = textwrap.wrap(c["narration"], 70) or [""]
            lines.append(f"{mark}[{i}] {c['score']:.2f}  {wrapped[0]}")
            lines += [" " * 13 + w for w in wrapped[1:]]
        ax_txt.text(0, 1, "candidates (score, narration of the imagined rollout):\n" + "\n".join(lines),
                    va="top", ha="left", family="monospace", fontsize=8, transform=ax_txt.transAxes)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def save_png(image: np.ndarray, path: str | Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    plt.imsave(path, image)
    return path
