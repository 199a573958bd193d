"""Import a local LeRobot dataset folder into the project's robomimic-style HDF5 (training.data), so that
the whole training chain keeps one input format.

Both layouts of `meta/info.json`'s codebase_version are read:
  v2.x  one parquet file per episode (data_path with {episode_chunk}/{episode_index}), one mp4 per
        episode and camera (video_path with {video_key}); episodes listed in meta/episodes.jsonl
  v3.0  several episodes per parquet and per mp4 (data_path / video_path with {chunk_index}/{file_index});
        meta/episodes/*/*.parquet gives each episode's files and its time range in each video
Cameras are features of dtype "video" (decoded with PyAV) or "image" (encoded images in the parquet);
every frame is centre-cropped to a square and area-resized to the world model's image size by the
function a robot's client applies to its camera frames (forewarn_client.steered.square).

The dataset's task strings (meta/tasks.parquet, v2: meta/tasks.jsonl) are kept: each demo's `tasks`
attribute holds its episode's (what a labels function sees in Episode.attrs), and a dataset of a single
task names the imported data (env_args["task"]) unless a task is given."""

from __future__ import annotations

import io
import json
import time
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
from forewarn_client.steered import square
from tqdm import tqdm

from training.data import IMAGE_SUFFIX, DataFileError

CAMERA_DTYPES = ("video", "image")


@dataclass
class LeRobotEpisode:
    index: int
    length: int
    meta: dict  # the episode's row of meta/episodes (v3: its files and video time ranges)


def _need(module: str):
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError:
        raise DataFileError(f"reading LeRobot datasets needs {module.split('.')[0]}: "
                            "pip install -e '.[lerobot]'") from None


class LeRobotDataset:
    """A LeRobot dataset folder: its features, episodes and per-episode frames."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        info_path = self.root / "meta" / "info.json"
        if not info_path.is_file():
            raise DataFileError(f"{self.root}: meta/info.json missing (not a LeRobot dataset folder)")
        self.info = json.loads(info_path.read_text())
        version = str(self.info.get("codebase_version", ""))
        if not version.startswith(("v2", "v3")):
            raise DataFileError(f"{info_path}: codebase_version {version!r}; only v2.x and v3.0 are read")
        self.version = version[:2]
        for key in ("features", "fps", "data_path"):
            if key not in self.info:
                raise DataFileError(f"{info_path}: field {key!r} missing")
        self.features: dict = self.info["features"]
        self.fps = float(self.info["fps"])
        self.episodes = self._episodes()
        self.tasks = self._tasks()

    @property
    def camera_keys(self) -> list[str]:
        return [k for k, f in self.features.items() if f.get("dtype") in CAMERA_DTYPES]

    def camera_key(self, name: str) -> str:
        """The feature of a camera given by its key ("observation.images.top") or its last part ("top")."""
        matches = [k for k in self.camera_keys if name in (k, k.rsplit(".", 1)[-1])]
        if len(matches) != 1:
            why = "is ambiguous" if matches else "not found"
            raise DataFileError(f"camera {name!r} {why} in {self.root}: its cameras are {self.camera_keys}")
        return matches[0]

    def check_vector(self, key: str, what: str) -> None:
        if key not in self.features:
            vectors = [k for k, f in self.features.items() if f.get("dtype") not in (*CAMERA_DTYPES, "string")]
            raise DataFileError(f"{what} key {key!r} not in {self.root}/meta/info.json features "
                                f"(numeric features: {vectors})")

    def _episodes(self) -> list[LeRobotEpisode]:
        if self.version == "v2":
            path = self.root / "meta" / "episodes.jsonl"
            if not path.is_file():
                raise DataFileError(f"{self.root}: meta/episodes.jsonl missing")
            rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
        else:
            pq = _need("pyarrow.parquet")
            files = sorted((self.root / "meta" / "episodes").glob("*/*.parquet"))
            if not files:
                unfinished = any((self.root / "data").glob("*/*.parquet"))
                raise DataFileError(f"{self.root}: no meta/episodes/*/*.parquet files" + (
                    f" though data/ holds frames{NOT_FINALIZED} (it writes the episode metadata)"
                    if unfinished else ""))
            rows = [r for f in files for r in _read_parquet(pq, f, self.root).to_pylist()]
        for i, r in enumerate(rows):
            for key in ("episode_index", "length"):
                if key not in r:
                    raise DataFileError(f"{self.root}: episode metadata row {i} has no {key!r}")
        episodes = sorted((LeRobotEpisode(int(r["episode_index"]), int(r["length"]), r) for r in rows),
                          key=lambda e: e.index)
        for a, b in zip(episodes, episodes[1:], strict=False):
            if a.index == b.index:
                raise DataFileError(f"{self.root}: episode {a.index} is listed twice in the episode metadata")
        return episodes

    def _tasks(self) -> list[str]:
        """The dataset's task strings in task_index order (empty when it lists none)."""
        if self.version == "v2":
            path = self.root / "meta" / "tasks.jsonl"
            lines = path.read_text().splitlines() if path.is_file() else []
            rows = [json.loads(line) for line in lines if line.strip()]
        else:
            path = self.root / "meta" / "tasks.parquet"
            # LeRobotDataset writes a pandas frame indexed by the task string, with a task_index column
            rows = _read_parquet(_need("pyarrow.parquet"), path, self.root).to_pylist() if path.is_file() else []
        tasks = {}
        for i, r in enumerate(rows):
            text = r.get("task", r.get("__index_level_0__"))
            if not isinstance(text, str) or "task_index" not in r:
                raise DataFileError(f"{path}: row {i} has no task string and task_index (got {sorted(r)})")
            tasks[int(r["task_index"])] = text
        return [tasks[i] for i in sorted(tasks)]

    def episode_tasks(self, ep: LeRobotEpisode) -> list[str]:
        return [str(t) for t in ep.meta.get("tasks") or []]

    def _path(self, template_key: str, ep: LeRobotEpisode, video_key: str | None = None) -> Path:
        if self.version == "v2":
            fields = {"episode_chunk": ep.index // int(self.info.get("chunks_size", 1000)),
                      "episode_index": ep.index}
        else:
            prefix = f"videos/{video_key}" if video_key else "data"
            try:
                fields = {"chunk_index": int(ep.meta[f"{prefix}/chunk_index"]),
                          "file_index": int(ep.meta[f"{prefix}/file_index"])}
            except KeyError as e:
                raise DataFileError(f"{self.root}: episode {ep.index}'s metadata has no {e.args[0]!r}") from None
        path = self.root / self.info[template_key].format(video_key=video_key, **fields)
        if not path.is_file():
            raise DataFileError(f"episode {ep.index}: {path.relative_to(self.root)} missing")
        return path

    def read(self, ep: LeRobotEpisode, cameras: dict[str, str], proprio_key: str, action_key: str,
             image_size: int) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
        """(camera name -> uint8 [T, S, S, 3], proprio float32 [T, P], actions float32 [T, A]) of the
        `cameras` (name -> feature key)."""
        pq = _need("pyarrow.parquet")
        path = self._path("data_path", ep)
        table = _read_parquet(pq, path, self.root, filters=[("episode_index", "=", ep.index)])
        if table.num_rows != ep.length:
            raise DataFileError(f"episode {ep.index}: {table.num_rows} frames in {path.relative_to(self.root)}, "
                                f"meta/episodes says {ep.length}")
        if "frame_index" in table.column_names:
            table = table.sort_by("frame_index")
        where = f"episode {ep.index} ({path.relative_to(self.root)})"
        proprio, actions = (_vectors(table, k, where) for k in (proprio_key, action_key))
        if "timestamp" in table.column_names:
            times = table.column("timestamp").to_numpy().astype(np.float64)
        else:
            times = np.arange(table.num_rows) / self.fps
        images = {}
        for name, key in cameras.items():
            if self.features[key]["dtype"] == "image":
                images[name] = np.stack([square(_image(cell, self.root, where, key), image_size)
                                         for cell in table.column(key).to_pylist()])
            else:
                offset = float(ep.meta.get(f"videos/{key}/from_timestamp", 0.0)) if self.version == "v3" else 0.0
                images[name] = decode_video(self._path("video_path", ep, key), times + offset, self.fps, image_size)
        return images, proprio, actions


NOT_FINALIZED = ": the dataset was not finished; its writer must call LeRobotDataset.finalize()"


def _read_parquet(pq, path: Path, root: Path, **kwargs):
    """A parquet table; a file without its footer (a ParquetWriter never closed, as LeRobotDataset leaves
    its files until finalize()) is named as such."""
    try:
        return pq.read_table(path, **kwargs)
    except (OSError, _need("pyarrow").ArrowException) as e:
        raise DataFileError(f"{path.relative_to(root)}: not a complete parquet file ({e}){NOT_FINALIZED} "
                            "(it writes each file's footer there)") from None


def _vectors(table, key: str, where: str) -> np.ndarray:
    if key not in table.column_names:
        raise DataFileError(f"{where}: column {key!r} missing")
    column = table.column(key).combine_chunks()
    values = column.flatten() if hasattr(column, "flatten") else column  # list columns; a scalar column
    return np.asarray(values.to_numpy(zero_copy_only=False), dtype=np.float32).reshape(table.num_rows, -1)


def _image(cell, root: Path, where: str, key: str) -> np.ndarray:
    """An "image" feature's cell: {"bytes": encoded image, "path": ...} as datasets' Image stores it."""
    from PIL import Image

    data = cell.get("bytes") if isinstance(cell, dict) else None
    if data is None and isinstance(cell, dict) and cell.get("path"):
        data = (root / cell["path"]).read_bytes()
    if data is None:
        raise DataFileError(f"{where}: camera {key!r} has a frame with neither bytes nor path")
    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))


def decode_video(path: Path, times: np.ndarray, fps: float, size: int) -> np.ndarray:
    """The frames of an mp4 at `times` (seconds, ascending), each the decoded frame within half a frame
    period of its time, as uint8 [len(times), size, size, 3]."""
    av = _need("av")
    tol = 0.5 / fps
    frames: list[np.ndarray] = []
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        if times[0] > tol:  # v3 files hold many episodes: jump to the keyframe before this one's start
            container.seek(int((times[0] - tol) / stream.time_base), stream=stream, backward=True)
        for frame in container.decode(stream):
            if frame.time is None:
                continue
            want = times[len(frames)]
            if frame.time > want + tol:
                raise DataFileError(f"{path}: no frame within {tol:.3f} s of t={want:.3f} s")
            if frame.time >= want - tol:
                frames.append(square(frame.to_ndarray(format="rgb24"), size))
                if len(frames) == len(times):
                    break
    if len(frames) < len(times):
        raise DataFileError(f"{path}: ends before t={times[len(frames)]:.3f} s "
                            f"({len(frames)} of {len(times)} frames)")
    return np.stack(frames)


def import_lerobot(root: str | Path, out: str | Path, cameras: list[str] | None = None,
                   proprio_key: str = "observation.state", action_key: str = "action", image_size: int = 64,
                   task: str | None = None, progress: bool = True) -> dict:
    """Write the dataset as robomimic-style HDF5 at `out` (demo_<episode_index>, obs/<camera>_image,
    obs/state, actions); `cameras` defaults to all. Returns a summary."""
    ds = LeRobotDataset(root)
    keys = [ds.camera_key(name) for name in cameras] if cameras else ds.camera_keys
    if not keys:
        raise DataFileError(f"{ds.root}: no features of dtype {CAMERA_DTYPES} (no cameras)")
    names = {k.rsplit(".", 1)[-1]: k for k in keys}  # the HDF5's and the service's camera names
    if len(names) != len(keys):
        raise DataFileError(f"cameras {keys}: their last parts collide; choose cameras with distinct names")
    ds.check_vector(proprio_key, "proprio")
    ds.check_vector(action_key, "action")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.partial")
    t0, total = time.time(), 0
    try:
        with h5py.File(tmp, "w") as f:
            data = f.create_group("data")
            for ep in tqdm(ds.episodes, desc="import lerobot", unit="ep", disable=not progress):
                images, proprio, actions = ds.read(ep, names, proprio_key, action_key, image_size)
                g = data.create_group(f"demo_{ep.index}")
                for cam, frames in images.items():
                    g.create_dataset(f"obs/{cam}{IMAGE_SUFFIX}", data=frames, compression="gzip",
                                     compression_opts=4, chunks=(min(16, len(frames)), image_size, image_size, 3))
                g.create_dataset("obs/state", data=proprio)
                g.create_dataset("actions", data=actions)
                g.attrs["num_samples"] = len(actions)
                g.attrs["source"] = "lerobot"
                g.attrs["episode"] = ep.index
                g.attrs["tasks"] = json.dumps(ds.episode_tasks(ep))
                total += len(actions)
            data.attrs["env_args"] = json.dumps({
                "task": task or (ds.tasks[0] if len(ds.tasks) == 1 else ds.root.name), "tasks": ds.tasks,
                "cameras": list(names), "fps": ds.fps, "image_size": image_size,
                "source": "lerobot", "codebase_version": ds.info["codebase_version"],
                "proprio_key": proprio_key, "action_key": action_key})
            data.attrs["total"] = total
        tmp.replace(out)
    finally:
        tmp.unlink(missing_ok=True)
    return {"out": str(out), "episodes": len(ds.episodes), "frames": total, "cameras": list(names),
            "tasks": ds.tasks,
            "version": ds.info["codebase_version"], "seconds": round(time.time() - t0, 1)}
