"""The real library's format, pinned: datasets written by lerobot 0.6.1's LeRobotDataset (v3.0; see
tests/lm/lerobot061/write_fixtures.py for how) are read with their vectors bit-exact, their frames in
place, their task strings kept, and an unfinished one refused by name."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from forewarn_client.steered import square

from tests.lm.lerobot061.write_fixtures import EPISODES, HEIGHT, LENGTH, TASKS, WIDTH, vectors
from tests.lm.lerobot_layout import frame, frame_index
from training.data import DataFileError, dataset_info, load_episodes
from training.lerobot import import_lerobot

FIXTURES = Path(__file__).parent / "lerobot061"


@pytest.mark.parametrize("variant,tolerance", [("image", 0), ("video", 3)])
def test_a_lerobot_061_dataset_is_read_with_its_vectors_frames_and_tasks(tmp_path, variant, tolerance):
    summary = import_lerobot(FIXTURES / variant, tmp_path / "out.hdf5", image_size=32, progress=False)
    assert summary["version"] == "v3.0" and summary["cameras"] == ["overhead"]
    assert summary["episodes"] == EPISODES and summary["frames"] == EPISODES * LENGTH
    state, action = vectors()
    episodes = load_episodes(tmp_path / "out.hdf5")
    for e, ep in enumerate(episodes):
        np.testing.assert_array_equal(ep.proprio, state[e])  # bit-exact
        np.testing.assert_array_equal(ep.actions, action[e])
        written = np.stack([square(frame(t, e, HEIGHT, WIDTH), 32) for t in range(LENGTH)])
        assert [frame_index(img) for img in ep.images["overhead"]] == [(t, e) for t in range(LENGTH)]
        assert np.abs(ep.images["overhead"].astype(int) - written).max() <= tolerance, variant
        assert ep.attrs["tasks"] == [TASKS[e]]
    env = dataset_info(tmp_path / "out.hdf5")["env_args"]
    assert env["tasks"] == ["place the block on the goal", "lift the block high"]  # meta/tasks.parquet's order
    assert env["task"] == variant  # two tasks: the folder names the data unless --task is given


def test_a_lerobot_061_recording_killed_before_finalize_is_refused_by_name(tmp_path):
    with pytest.raises(DataFileError, match=r"unfinished: no meta/episodes/\*/\*.parquet files though data/ holds "
                                            r"frames: the dataset was not finished; its writer must call "
                                            r"LeRobotDataset.finalize\(\)"):
        import_lerobot(FIXTURES / "unfinished", tmp_path / "x.hdf5", progress=False)
    assert not (tmp_path / "x.hdf5").exists()
