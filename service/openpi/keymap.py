"""Which keys of an openpi observation are which: the cameras (HWC or CHW, uint8 or float in [0, 1]),
the state vectors concatenated into proprio, and the prompt that is the task. Presets for openpi's
common layouts (LIBERO, DROID, ALOHA) or a JSON file of the same shape:

    {"cameras": [{"key": "observation/image"}, {"key": ["images", "cam_high"], "layout": "CHW"}],
     "proprio": ["observation/state"], "task": "prompt", "actions": "actions"}

A key is a top-level key (openpi's LIBERO keys contain "/") or a list, the path into nested maps.
`cameras` is a list in the bundle's camera order, or a map {bundle camera: source}."""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from forewarn_client.steered import square

LAYOUTS = ("HWC", "CHW")

PRESETS: dict[str, dict] = {
    # openpi's LIBERO example (pi0_libero, pi05_libero): 224x224 HWC uint8 images, an 8-d state
    "libero": {"cameras": [{"key": "observation/image"}, {"key": "observation/wrist_image"}],
               "proprio": ["observation/state"]},
    # openpi's DROID example: exterior and wrist camera, 7 joint positions + 1 gripper position
    "droid": {"cameras": [{"key": "observation/exterior_image_1_left"}, {"key": "observation/wrist_image_left"}],
              "proprio": ["observation/joint_position", "observation/gripper_position"]},
    # openpi's ALOHA example: CHW images under "images", a 14-d state
    "aloha": {"cameras": [{"key": ["images", "cam_high"], "layout": "CHW"},
                          {"key": ["images", "cam_left_wrist"], "layout": "CHW"},
                          {"key": ["images", "cam_right_wrist"], "layout": "CHW"}],
              "proprio": ["state"]},
}


class KeyMapError(ValueError):
    """A key map that does not fit the bundle, or an observation that does not fit the key map."""


def _key(value, where: str) -> tuple[str, ...]:
    if isinstance(value, str) and value:
        return (value,)
    if isinstance(value, list) and value and all(isinstance(p, str) and p for p in value):
        return tuple(value)
    raise KeyMapError(f"key map: {where} must be a key (a string) or a path (a list of strings), got {value!r}")


def _name(key: tuple[str, ...]) -> str:
    return key[0] if len(key) == 1 else json.dumps(list(key))


@dataclass(frozen=True)
class Camera:
    name: str  # the bundle's camera
    key: tuple[str, ...]
    layout: str = "HWC"


@dataclass(frozen=True)
class KeyMap:
    cameras: tuple[Camera, ...]
    proprio: tuple[tuple[str, ...], ...]
    task_key: tuple[str, ...]
    actions_key: str
    default_task: str | None

    @classmethod
    def from_doc(cls, doc: Mapping, bundle_cameras: tuple[str, ...], default_task: str | None = None) -> KeyMap:
        """Check a key map document against the bundle's cameras."""
        if not isinstance(doc, Mapping):
            raise KeyMapError("key map: expected a JSON object")
        unknown = set(doc) - {"cameras", "proprio", "task", "actions"}
        if unknown:
            raise KeyMapError(f"key map: unknown fields {sorted(unknown)} (cameras, proprio, task, actions)")
        cams = doc.get("cameras")
        if isinstance(cams, list):
            if len(cams) != len(bundle_cameras):
                raise KeyMapError(f"key map: {len(cams)} cameras for the bundle's {len(bundle_cameras)} "
                                  f"{list(bundle_cameras)}; give one per bundle camera, in its order")
            pairs = list(zip(bundle_cameras, cams, strict=True))
        elif isinstance(cams, Mapping):
            if set(cams) != set(bundle_cameras):
                raise KeyMapError(f"key map: cameras {sorted(cams)} are not the bundle's {list(bundle_cameras)}")
            pairs = [(c, cams[c]) for c in bundle_cameras]
        else:
            raise KeyMapError("key map: 'cameras' must be a list (in the bundle's camera order) or a map")
        cameras = []
        for name, src in pairs:
            src = {"key": src} if isinstance(src, str | list) else src
            if not isinstance(src, Mapping) or set(src) - {"key", "layout"}:
                raise KeyMapError(f"key map: camera {name!r} must be a key or {{'key': ..., 'layout': 'HWC'|'CHW'}}")
            layout = src.get("layout", "HWC")
            if layout not in LAYOUTS:
                raise KeyMapError(f"key map: camera {name!r} layout {layout!r} is not one of {LAYOUTS}")
            cameras.append(Camera(name, _key(src.get("key"), f"camera {name!r}"), layout))
        proprio = doc.get("proprio")
        if not isinstance(proprio, list) or not proprio:
            raise KeyMapError("key map: 'proprio' must be a non-empty list of keys, concatenated in order")
        return cls(tuple(cameras), tuple(_key(p, "a proprio key") for p in proprio),
                   _key(doc.get("task", "prompt"), "'task'"), doc.get("actions", "actions"), default_task)

    @classmethod
    def load(cls, name_or_file: str, bundle_cameras: tuple[str, ...], default_task: str | None = None) -> KeyMap:
        """A preset name or a JSON file."""
        if name_or_file in PRESETS:
            return cls.from_doc(PRESETS[name_or_file], bundle_cameras, default_task)
        path = Path(name_or_file)
        if not path.is_file():
            raise KeyMapError(f"key map: {name_or_file!r} is neither a preset {sorted(PRESETS)} nor a file")
        try:
            doc = json.loads(path.read_text())
        except (ValueError, UnicodeDecodeError) as e:
            raise KeyMapError(f"key map: {path} is not JSON: {e}") from e
        return cls.from_doc(doc, bundle_cameras, default_task)

    def apply(self, obs: Mapping, image_size: int, proprio_dim: int) -> tuple[dict, str]:
        """An openpi observation -> (steer observation {"images", "proprio"}, task)."""
        images = {c.name: _image(_get(obs, c.key, f"camera {c.name!r}"), c, image_size) for c in self.cameras}
        parts = []
        for key in self.proprio:
            value = np.asarray(_get(obs, key, "proprio"))
            if value.dtype.kind not in "biuf":
                raise KeyMapError(f"observation {_name(key)!r} (proprio): expected numbers, got {value.dtype}")
            parts.append(value.astype(np.float32).reshape(-1))
        proprio = np.concatenate(parts)
        if proprio.shape != (proprio_dim,):
            raise KeyMapError(f"proprio: {' + '.join(repr(_name(k)) for k in self.proprio)} give {proprio.size} "
                              f"numbers, the bundle expects {proprio_dim}")
        if not np.all(np.isfinite(proprio)):
            raise KeyMapError("proprio: NaN or infinite values")
        return {"images": images, "proprio": proprio}, self._task(obs)

    def _task(self, obs: Mapping) -> str:
        try:
            task = _get(obs, self.task_key, "task")
        except KeyMapError:
            task = None
        if isinstance(task, str) and task.strip():
            return task
        if self.default_task:
            return self.default_task
        raise KeyMapError(f"task: the observation has no {_name(self.task_key)!r} prompt and the proxy has no "
                          "default task (--task)")


def _get(obs: Mapping, key: tuple[str, ...], role: str):
    node = obs
    for i, part in enumerate(key):
        if not isinstance(node, Mapping) or part not in node:
            have = sorted(map(str, node)) if isinstance(node, Mapping) else type(node).__name__
            at = f" under {_name(key[:i])!r}" if i else ""
            raise KeyMapError(f"observation key {_name(key)!r} ({role}) is missing: {part!r} is not among the "
                              f"keys{at} {have}; map the robot's keys with --keymap")
        node = node[part]
    return node


def _image(value, cam: Camera, size: int) -> np.ndarray:
    img = np.asarray(value)
    if img.dtype.kind not in "uif" or img.ndim != 3:
        raise KeyMapError(f"observation {_name(cam.key)!r} (camera {cam.name!r}): expected a {cam.layout} image "
                          f"of numbers, got shape {list(img.shape)} {img.dtype}")
    if cam.layout == "CHW":
        img = img.transpose(1, 2, 0)
    if img.shape[2] != 3:
        raise KeyMapError(f"observation {_name(cam.key)!r} (camera {cam.name!r}): {cam.layout} image with "
                          f"{img.shape[2]} channels, expected 3 (is the layout right?)")
    if img.dtype.kind == "f":  # openpi's convert_to_uint8: float images are in [0, 1]
        if not np.all(np.isfinite(img)):
            raise KeyMapError(f"observation {_name(cam.key)!r}: NaN or infinite pixels")
        img = (255 * np.clip(img, 0.0, 1.0)).astype(np.uint8)
    elif img.dtype != np.uint8:
        img = np.clip(img, 0, 255).astype(np.uint8)
    if img.shape[:2] != (size, size):
        img = square(img, size)
    return img
