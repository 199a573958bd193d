"""Write the pinned LeRobot fixtures next to this file with the real library: lerobot 0.6.1's
`LeRobotDataset` (codebase v3.0), in a side environment of its own (lerobot needs Python >= 3.12 and
torch < 2.12, which the service's environment is not; lerobot is never a dependency of the service):

    python3.12 -m venv /tmp/lerobot061
    /tmp/lerobot061/bin/pip install 'lerobot[dataset]==0.6.1' torch==2.9.1
    /tmp/lerobot061/bin/python tests/lm/lerobot061/write_fixtures.py     # from the repository root

It writes three datasets of an SO-101-shaped robot (10 fps, 14-D state, 4-D action, one 48 x 64 camera
"overhead"), each of 3 episodes of 12 frames, episode 1 with another task string than 0 and 2:
  video/       the camera as a video feature (lerobot's default encoder), finalize()d
  image/       the camera as an image feature (PNG in the parquet), finalize()d
  unfinished/  as image/, but the process ends (os._exit, as a killed recorder would) before finalize():
               the files a recording that crashed leaves (a normal exit finalizes through the garbage
               collector)
Every frame is coloured with its (frame, episode) index by tests.lm.lerobot_layout.frame, and the
vectors are drawn from numpy's default_rng(SEED), so tests/lm/test_lerobot061.py checks what was
read against what was written without lerobot."""

from __future__ import annotations

import importlib.util
import os
import shutil
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
TASKS = ["place the block on the goal", "lift the block high", "place the block on the goal"]  # per episode
SEED, EPISODES, LENGTH, FPS, HEIGHT, WIDTH = 7, 3, 12, 10, 48, 64



def vectors() -> tuple[np.ndarray, np.ndarray]:
    """state [EPISODES, LENGTH, 14] and action [EPISODES, LENGTH, 4], float32."""
    rng = np.random.default_rng(SEED)
    state = rng.normal(size=(EPISODES, LENGTH, 14)).astype(np.float32)
    action = rng.uniform(-1, 1, size=(EPISODES, LENGTH, 4)).astype(np.float32)
    return state, action


def write(root: Path, dtype: str, finalize: bool = True) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    # the side environment has no forewarn: the frame colouring is loaded from its file
    spec = importlib.util.spec_from_file_location("lerobot_layout", HERE.parent / "lerobot_layout.py")
    layout = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(layout)

    shutil.rmtree(root, ignore_errors=True)
    features = {"observation.images.overhead": {"dtype": dtype, "shape": (HEIGHT, WIDTH, 3),
                                                "names": ["height", "width", "channels"]},
                "observation.state": {"dtype": "float32", "shape": (14,), "names": None},
                "action": {"dtype": "float32", "shape": (4,), "names": ["dx", "dy", "dz", "grasp"]}}
    ds = LeRobotDataset.create(repo_id=f"forewarn/so101-{root.name}", fps=FPS, features=features, root=root,
                               robot_type="so101", use_videos=dtype == "video")
    state, action = vectors()
    for e in range(EPISODES):
        for t in range(LENGTH):
            ds.add_frame({"observation.images.overhead": layout.frame(t, e, HEIGHT, WIDTH),
                          "observation.state": state[e, t], "action": action[e, t], "task": TASKS[e]})
        ds.save_episode()
    if finalize:
        ds.finalize()
    else:
        os._exit(0)


if __name__ == "__main__":
    import lerobot

    assert lerobot.__version__ == "0.6.1", lerobot.__version__
    write(HERE / "video", "video")
    write(HERE / "image", "image")
    if os.fork() == 0:
        write(HERE / "unfinished", "image", finalize=False)
    os.wait()
    print("\n".join(sorted(str(p.relative_to(HERE)) for p in HERE.rglob("*") if p.is_file())))
