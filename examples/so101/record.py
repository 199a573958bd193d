"""Record demonstrations of the base policy as a LeRobot v3.0 dataset folder, with narration labels of
every executed plan computed from the simulator's state (labels.csv beside meta/, the format
`forewarn bundle build --labels` reads):

    python -m examples.so101.record --out data/so101 --episodes 120

Each decision the base policy samples one plan (its mode drawn from the prior) and the robot executes
it; an episode is a whole number of plans, so every labelled segment is one plan long. lerobot 0.6.1's
own `LeRobotDataset(repo_id, root=...)` loads the folder (frames, vectors, task strings; checked once in
the side environment of tests/lm/lerobot061/write_fixtures.py, not in CI)."""

from __future__ import annotations

import argparse
import csv
import json
import shutil
import time
from pathlib import Path

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from tqdm import tqdm

from examples.so101.env import CAMERAS, FPS, MAX_STEPS, So101
from examples.so101.outcomes import TRAINING_TASK, segment_label
from examples.so101.policy import HORIZON, ModePolicy

DATA = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
STATE_NAMES = [f"{q}_{j}" for q in ("qpos", "qvel") for j in
               ("shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll")] + \
              ["gripper_pose", "ee_x", "ee_y", "ee_z"]


def record_episode(env: So101, policy: ModePolicy) -> tuple[dict, list[dict]]:
    """(frames {"images": camera -> [T, S, S, 3], "state": [T, 14], "action": [T, 4]}, segments)."""
    observation = env.reset()
    policy.reset()
    images, states, actions, segments = {c: [] for c in CAMERAS}, [], [], []
    while not (env.ended or policy.done):
        plan = policy.sample(1)[0]
        mode = policy.executed(plan)
        observations, sim_states = env.execute(plan)
        for obs, action in zip([observation, *observations[:-1]], plan, strict=True):
            for c in CAMERAS:
                images[c].append(obs["images"][c])
            states.append(obs["proprio"])
            actions.append(action)
        observation = observations[-1]
        category, narration = segment_label(sim_states)
        segments.append({"start": len(actions) - HORIZON, "end": len(actions), "narration": narration,
                         "category": category, "mode": mode,
                         "succeeded": any(s.succeeded for s in sim_states)})
    return ({"images": {c: np.stack(v) for c, v in images.items()}, "state": np.stack(states),
             "action": np.stack(actions)}, segments)


def tasks_table(tasks: list[str]) -> pa.Table:
    """meta/tasks.parquet as LeRobotDataset writes it: a pandas frame indexed by the task string (the
    index recorded in the schema's pandas metadata, which lerobot reads back as the index)."""
    columns = [{"name": n, "field_name": n, "pandas_type": t, "numpy_type": np_t, "metadata": None}
               for n, t, np_t in (("task_index", "int64", "int64"), ("task", "unicode", "object"))]
    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()), "task": tasks})
    return table.replace_schema_metadata({"pandas": json.dumps({"index_columns": ["task"], "column_indexes": [],
                                                                "columns": columns})})


class LeRobotWriter:
    """A LeRobot v3.0 folder: one parquet of frames and one H.264 mp4 per camera for all episodes."""

    def __init__(self, root: Path, image_size: int, fps: int = FPS, task: str = TRAINING_TASK):
        self.root, self.fps, self.task, self.size = root, fps, task, image_size
        self.episodes: list[dict] = []
        self.frames = 0
        self.videos = {}
        for cam in CAMERAS:
            path = root / VIDEO.format(video_key=f"observation.images.{cam}", chunk_index=0, file_index=0)
            path.parent.mkdir(parents=True, exist_ok=True)
            container = av.open(str(path), "w")
            stream = container.add_stream("libx264", rate=fps, options={"crf": "10"})
            stream.width = stream.height = image_size
            stream.pix_fmt = "yuv420p"
            self.videos[cam] = (container, stream)
        self.tables: list[pa.Table] = []

    def add(self, episode: dict) -> None:
        index, length = len(self.episodes), len(episode["action"])
        for cam, (container, stream) in self.videos.items():
            for img in episode["images"][cam]:
                for packet in stream.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                    container.mux(packet)
        vec = lambda a: pa.array(list(a.astype(np.float32)), pa.list_(pa.float32(), a.shape[1]))  # noqa: E731
        self.tables.append(pa.table({
            "observation.state": vec(episode["state"]), "action": vec(episode["action"]),
            "timestamp": pa.array(np.arange(length, dtype=np.float32) / self.fps),
            "frame_index": pa.array(np.arange(length)), "episode_index": pa.array(np.full(length, index)),
            "index": pa.array(np.arange(self.frames, self.frames + length)),
            "task_index": pa.array(np.zeros(length, dtype=np.int64))}))
        start = self.frames / self.fps
        self.episodes.append({"episode_index": index, "tasks": [self.task], "length": length,
                              "data/chunk_index": 0, "data/file_index": 0, "dataset_from_index": self.frames,
                              "dataset_to_index": self.frames + length,
                              **{f"videos/observation.images.{c}/{k}": v for c in CAMERAS for k, v in
                                 (("chunk_index", 0), ("file_index", 0), ("from_timestamp", start),
                                  ("to_timestamp", start + length / self.fps))},
                              "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0})
        self.frames += length

    def finalize(self) -> None:
        for container, stream in self.videos.values():
            for packet in stream.encode():
                container.mux(packet)
            container.close()
        data = self.root / DATA.format(chunk_index=0, file_index=0)
        data.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.concat_tables(self.tables), data)
        meta = self.root / "meta"
        (meta / "episodes" / "chunk-000").mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_pylist(self.episodes), meta / "episodes" / "chunk-000" / "file-000.parquet")
        pq.write_table(tasks_table([self.task]), meta / "tasks.parquet")
        camera = {"dtype": "video", "shape": [self.size, self.size, 3], "names": ["height", "width", "channels"],
                  "info": {"video.fps": self.fps, "video.codec": "h264", "video.pix_fmt": "yuv420p"}}
        scalar = {"shape": [1], "names": None}
        features = {**{f"observation.images.{c}": camera for c in CAMERAS},
                    "observation.state": {"dtype": "float32", "shape": [len(STATE_NAMES)], "names": STATE_NAMES},
                    "action": {"dtype": "float32", "shape": [4], "names": ["dx", "dy", "dz", "grasp"]},
                    "timestamp": {"dtype": "float32", **scalar},
                    **{k: {"dtype": "int64", **scalar} for k in ("frame_index", "episode_index", "index",
                                                                "task_index")}}
        (meta / "info.json").write_text(json.dumps({
            "codebase_version": "v3.0", "robot_type": "so101", "total_episodes": len(self.episodes),
            "total_frames": self.frames, "total_tasks": 1, "chunks_size": 1000, "fps": self.fps,
            "splits": {"train": f"0:{len(self.episodes)}"}, "data_path": DATA, "video_path": VIDEO,
            "features": features}, indent=2))


def record(out: Path, episodes: int, seed: int = 0, image_size: int = 64, max_steps: int = MAX_STEPS,
           progress: bool = True) -> dict:
    """Write `episodes` demonstrations to the folder `out` (replaced) and its labels.csv."""
    t0 = time.time()
    shutil.rmtree(out, ignore_errors=True)
    env = So101(seed=seed, image_size=image_size, max_steps=max_steps)
    policy = ModePolicy(env, seed=seed)
    writer = LeRobotWriter(out, image_size)
    rows, categories = [], {}
    try:
        for e in tqdm(range(episodes), desc="record", unit="ep", disable=not progress):
            frames, segments = record_episode(env, policy)
            writer.add(frames)
            for s in segments:
                rows.append({"episode": e, **s})
                categories[s["category"]] = categories.get(s["category"], 0) + 1
        writer.finalize()
    finally:
        env.close()
    with (out / "labels.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["episode", "start", "end", "narration", "category", "mode",
                                           "succeeded"])
        w.writeheader()
        w.writerows(rows)
    return {"out": str(out), "episodes": episodes, "frames": writer.frames, "segments": len(rows),
            "categories": categories, "minutes_simulated": round(writer.frames / FPS / 60, 2),
            "seconds": round(time.time() - t0, 1)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, required=True, help="the LeRobot folder to write (replaced)")
    p.add_argument("--episodes", type=int, default=120)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--max-steps", type=int, default=MAX_STEPS, help="steps after which an episode ends")
    args = p.parse_args(argv)
    print(json.dumps(record(args.out, args.episodes, args.seed, args.image_size, args.max_steps), indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
