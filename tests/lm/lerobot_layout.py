"""Write small datasets in LeRobot's on-disk layouts (v2.1: a parquet and an mp4 per episode; v3.0:
several episodes per parquet and per mp4, located by meta/episodes), the way LeRobot lays them out.
Each frame carries its own (frame, episode) index in coarse colour levels, so a reader that returns the
wrong frame is caught even through a lossy video codec."""

from __future__ import annotations

import io
import json
from pathlib import Path

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image

LEVEL = 28  # colour step between index values: far above the codecs' error on flat frames


def level(value: float) -> int:
    return int(round((value - 20) / LEVEL))


def frame(t: int, episode: int, height: int, width: int) -> np.ndarray:
    """Red and green: t % 8 and t // 8; blue: the episode."""
    rgb = [20 + LEVEL * (t % 8), 20 + LEVEL * (t // 8), 20 + LEVEL * (episode % 8)]
    return np.broadcast_to(np.array(rgb, np.uint8), (height, width, 3)).copy()


def frame_index(img: np.ndarray) -> tuple[int, int]:
    """(t, episode) that frame() coloured `img` with."""
    r, g, b = (float(img[..., c].mean()) for c in range(3))
    return level(r) + 8 * level(g), level(b)


def _encode(path: Path, frames: list[np.ndarray], fps: int, codec: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    options = {"crf": "0"} if codec == "libx264" else {"crf": "20", "preset": "12"}
    with av.open(str(path), "w") as c:
        s = c.add_stream(codec, rate=fps, options=options)
        s.width, s.height, s.pix_fmt = frames[0].shape[1], frames[0].shape[0], "yuv420p"
        for f in frames:
            for packet in s.encode(av.VideoFrame.from_ndarray(f, format="rgb24")):
                c.mux(packet)
        for packet in s.encode():
            c.mux(packet)


def _png(img: np.ndarray) -> dict:
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG")
    return {"bytes": buf.getvalue(), "path": None}


def write_lerobot(root: Path, version: str = "v2.1", episodes: int = 4, length: int = 64, fps: int = 15,
                  height: int = 48, width: int = 64, state_dim: int = 8, action_dim: int = 8,
                  per_file: int = 2, codec: str = "libx264", seed: int = 0) -> dict:
    """A dataset with a video camera "observation.images.front" and an image camera
    "observation.images.wrist"; returns {"state": [...], "action": [...]} per episode."""
    rng = np.random.default_rng(seed)
    root = Path(root)
    (root / "meta").mkdir(parents=True, exist_ok=True)
    vec = {"dtype": "float32", "names": None}
    features = {"observation.images.front": {"dtype": "video", "shape": [height, width, 3],
                                             "names": ["height", "width", "channel"]},
                "observation.images.wrist": {"dtype": "image", "shape": [height, width, 3],
                                             "names": ["height", "width", "channel"]},
                "observation.state": {**vec, "shape": [state_dim]}, "action": {**vec, "shape": [action_dim]},
                **{k: {"dtype": "int64", "shape": [1], "names": None}
                   for k in ("frame_index", "episode_index", "index", "task_index")},
                "timestamp": {"dtype": "float32", "shape": [1], "names": None}}
    v3 = version.startswith("v3")
    paths = ({"data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
              "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"} if v3 else
             {"data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
              "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"})
    (root / "meta" / "info.json").write_text(json.dumps({
        "codebase_version": version, "robot_type": "test_arm", "fps": fps, "total_episodes": episodes,
        "total_frames": episodes * length, "chunks_size": 1000, **paths, "features": features}, indent=2))
    expected = {"state": [], "action": []}
    per_file = per_file if v3 else 1
    groups = [list(range(i, min(i + per_file, episodes))) for i in range(0, episodes, per_file)]
    meta_rows = []
    for file_index, group in enumerate(groups):
        tables, frames = [], []
        for e in group:
            state = rng.normal(size=(length, state_dim)).astype(np.float32)
            action = rng.normal(size=(length, action_dim)).astype(np.float32)
            expected["state"].append(state)
            expected["action"].append(action)
            imgs = [frame(t, e, height, width) for t in range(length)]
            meta_rows.append({"episode_index": e, "tasks": ["pick up the mug"], "length": length,
                              "dataset_from_index": e * length, "dataset_to_index": (e + 1) * length,
                              "data/chunk_index": 0, "data/file_index": file_index,
                              "videos/observation.images.front/chunk_index": 0,
                              "videos/observation.images.front/file_index": file_index,
                              "videos/observation.images.front/from_timestamp": len(frames) / fps,
                              "videos/observation.images.front/to_timestamp": (len(frames) + length) / fps})
            frames += imgs
            tables.append(pa.table({
                "observation.state": pa.array(list(state), pa.list_(pa.float32(), state_dim)),
                "action": pa.array(list(action), pa.list_(pa.float32(), action_dim)),
                "observation.images.wrist": pa.array([_png(i) for i in imgs],
                                                     pa.struct({"bytes": pa.binary(), "path": pa.string()})),
                "timestamp": pa.array(np.arange(length, dtype=np.float32) / fps),
                "frame_index": pa.array(np.arange(length)), "episode_index": pa.array(np.full(length, e)),
                "index": pa.array(np.arange(e * length, (e + 1) * length)), "task_index": pa.array(np.zeros(length,
                                                                                                           int))}))
        fields = ({"chunk_index": 0, "file_index": file_index} if v3 else
                  {"episode_chunk": 0, "episode_index": group[0]})
        data_path = root / paths["data_path"].format(**fields)
        data_path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.concat_tables(tables), data_path)
        _encode(root / paths["video_path"].format(video_key="observation.images.front", **fields), frames, fps, codec)
    if v3:
        (root / "meta" / "episodes" / "chunk-000").mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_pylist(meta_rows), root / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
        pq.write_table(pa.table({"task_index": [0], "task": ["pick up the mug"]}), root / "meta" / "tasks.parquet")
    else:
        (root / "meta" / "episodes.jsonl").write_text("".join(
            json.dumps({"episode_index": r["episode_index"], "tasks": r["tasks"], "length": r["length"]}) + "\n"
            for r in meta_rows))
        (root / "meta" / "tasks.jsonl").write_text(json.dumps({"task_index": 0, "task": "pick up the mug"}) + "\n")
    return expected
