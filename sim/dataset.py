"""Dataset writer: robomimic-style HDF5 (the layout training/data.py reads) of demonstrations followed by
base-policy rollouts. Worker processes (spawn, one llvmpipe thread each) simulate chunks of episodes
and write them to shard files; the parent copies the shards in episode order into the final file, so
the result depends only on the seed, never on the number of workers."""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import time
from pathlib import Path

import h5py
import numpy as np
from tqdm import tqdm

from sim.scene import CAMERAS, CONTROL_HZ, IMAGE_SIZE, SceneVariation

ACTION_SPACE = "ee_pos3_quat4_gripper1"
DEMO_FRACTION = 100 / 350  # the paper: 100 demonstrations + 250 rollouts per task

_worker: dict = {}


def default_demos(episodes: int) -> int:
    return round(episodes * DEMO_FRACTION)


def write_episode(group: h5py.Group, ep) -> None:
    for cam in CAMERAS:
        frames = np.concatenate([seg.images[cam] for seg in ep.segments])
        group.create_dataset(f"obs/{cam}_image", data=frames, compression="gzip", compression_opts=4,
                             chunks=(min(16, len(frames)), IMAGE_SIZE, IMAGE_SIZE, 3))
    group.create_dataset("obs/state", data=np.concatenate([seg.proprio for seg in ep.segments]))
    actions = np.concatenate([seg.actions for seg in ep.segments]).astype(np.float32)
    group.create_dataset("actions", data=actions)
    group.attrs["num_samples"] = len(actions)
    group.attrs["behavior"] = ep.behavior
    group.attrs["source"] = ep.source
    group.attrs["segments"] = json.dumps(ep.segment_meta())
    group.attrs["episode"] = ep.index


def _init_worker(task: str, variation: dict, weights: dict) -> None:
    from sim.env import TabletopEnv
    from sim.policy import BasePolicy

    env = TabletopEnv(task, SceneVariation(**variation))
    _worker.update(env=env, policy=BasePolicy(env.task, weights))


def _simulate_chunk(job: tuple[int, int, int, int, str]) -> tuple[int, str, list[tuple[str, str]]]:
    """Episodes [start, stop) into the shard file; returns (start, shard path, (behavior, categories))."""
    from sim.episode import run_demo, run_episode

    start, stop, n_demos, seed, shard = job
    env, policy = _worker["env"], _worker["policy"]
    categories = []
    with h5py.File(shard, "w") as f:
        for i in range(start, stop):
            ep = run_demo(env, seed, i) if i < n_demos else run_episode(env, policy, seed, i)
            write_episode(f.create_group(f"demo_{i}"), ep)
            categories.append((ep.behavior, "/".join(seg.category for seg in ep.segments)))
    return start, shard, categories


def generate(task: str, episodes: int, out: str | Path, seed: int = 0, workers: int = 2,
             demos: int | None = None, weights: dict | None = None, variation: SceneVariation | None = None,
             chunk: int = 5, progress: bool = True) -> dict:
    """Write the dataset; returns a summary (counts per category, seconds, episodes per minute)."""
    from sim.policy import parse_weights
    from sim.tasks import make_task

    out = Path(out)
    variation = variation or SceneVariation()
    weights = weights or parse_weights(None, make_task(task, variation))
    demos = default_demos(episodes) if demos is None else demos
    if episodes < 1 or not 0 <= demos <= episodes:
        raise ValueError(f"episodes/demos: need episodes >= 1 and 0 <= demos <= episodes, got {episodes}/{demos}")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.partial")
    shards_dir = out.with_name(f".{out.name}.shards")
    shards_dir.mkdir(exist_ok=True)
    jobs = [(s, min(s + chunk, episodes), demos, seed, str(shards_dir / f"{s:06d}.h5"))
            for s in range(0, episodes, chunk)]
    t0 = time.time()
    done: dict[int, tuple[str, list[tuple[str, str]]]] = {}
    # children inherit the environment at spawn: one software-rendering thread per worker
    saved = os.environ.get("LP_NUM_THREADS")
    os.environ["LP_NUM_THREADS"] = "1"
    pool = mp.get_context("spawn").Pool(workers, _init_worker, (task, variation.to_dict(), weights))
    try:
        with tqdm(total=episodes, desc=f"sim {task}", unit="ep", disable=not progress) as bar:
            for start, shard, cats in pool.imap_unordered(_simulate_chunk, jobs):
                done[start] = (shard, cats)
                bar.update(len(cats))
        pool.close()
        with h5py.File(tmp, "w") as f:
            data = f.create_group("data")
            for start in sorted(done):
                with h5py.File(done[start][0], "r") as shard:
                    for name in sorted(shard, key=lambda n: int(n.split("_")[1])):
                        shard.copy(shard[name], data, name=name)
            data.attrs["env_args"] = json.dumps({
                "task": task, "cameras": list(CAMERAS), "fps": CONTROL_HZ, "image_size": IMAGE_SIZE,
                "action_space": ACTION_SPACE, "seed": seed})
            data.attrs["total"] = int(sum(data[n].attrs["num_samples"] for n in data))
            data.attrs["generator"] = json.dumps({"episodes": episodes, "demos": demos, "mode_weights": weights,
                                                  "scene": variation.to_dict()})
        tmp.replace(out)
    finally:
        pool.terminate()
        pool.join()
        if saved is None:
            os.environ.pop("LP_NUM_THREADS", None)
        else:
            os.environ["LP_NUM_THREADS"] = saved
        for shard in shards_dir.glob("*.h5"):
            shard.unlink()
        shards_dir.rmdir()
        tmp.unlink(missing_ok=True)
    seconds = time.time() - t0
    counts: dict[str, dict[str, dict[str, int]]] = {"demo": {}, "rollout": {}}  # source -> behavior -> category
    for start in done:
        for offset, (behavior, cat) in enumerate(done[start][1]):
            per_mode = counts["demo" if start + offset < demos else "rollout"].setdefault(behavior, {})
            per_mode[cat] = per_mode.get(cat, 0) + 1
    return {"out": str(out), "episodes": episodes, "demos": demos, "seconds": round(seconds, 1),
            "episodes_per_min": round(episodes / seconds * 60, 1), "categories": counts}
