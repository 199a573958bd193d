"""LeRobot import (v2.1 and v3.0 layouts, video and image cameras) into the robomimic-style HDF5, and
narration labels (CSV, JSONL, a function) checked against the episodes."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tests.lm.lerobot_layout import frame_index, write_lerobot
from training import labels
from training.data import DataFileError, load_episodes
from training.lerobot import import_lerobot


@pytest.fixture(scope="module")
def v2(tmp_path_factory):
    root = tmp_path_factory.mktemp("lerobot") / "mug_v2"
    return root, write_lerobot(root, "v2.1", episodes=3, codec="libx264")


@pytest.fixture(scope="module")
def imported_v2(v2, tmp_path_factory):
    out = tmp_path_factory.mktemp("h5") / "v2.hdf5"
    import_lerobot(v2[0], out, image_size=32, progress=False)
    return out


@pytest.mark.parametrize("version,codec", [("v2.1", "libx264"), ("v3.0", "libsvtav1")])
def test_each_layout_imports_every_frame_in_place_with_its_vectors(tmp_path, version, codec):
    root = tmp_path / "mug"
    expected = write_lerobot(root, version, episodes=5, per_file=2, codec=codec)  # v3: files of 2, 2, 1 episodes
    summary = import_lerobot(root, tmp_path / "out.hdf5", image_size=32, progress=False)
    assert summary["episodes"] == 5 and summary["frames"] == 5 * 64 and summary["cameras"] == ["front", "wrist"]
    episodes = load_episodes(tmp_path / "out.hdf5")
    assert [e.name for e in episodes] == [f"demo_{i}" for i in range(5)]
    for e, ep in enumerate(episodes):
        for cam in ("front", "wrist"):
            assert ep.images[cam].shape == (64, 32, 32, 3) and ep.images[cam].dtype == np.uint8
            assert [frame_index(img) for img in ep.images[cam]] == [(t, e) for t in range(64)], (cam, e)
        np.testing.assert_array_equal(ep.proprio, expected["state"][e])
        np.testing.assert_array_equal(ep.actions, expected["action"][e])


def test_chosen_cameras_and_keys_by_name(v2, tmp_path):
    import_lerobot(v2[0], tmp_path / "front.hdf5", cameras=["observation.images.front"], proprio_key="action",
                   image_size=16, task="mug", progress=False)
    (ep, *_) = load_episodes(tmp_path / "front.hdf5")
    assert list(ep.images) == ["front"] and ep.images["front"].shape[1:] == (16, 16, 3)
    np.testing.assert_array_equal(ep.proprio, v2[1]["action"][0])
    from training.data import dataset_info

    assert dataset_info(tmp_path / "front.hdf5")["env_args"]["task"] == "mug"


@pytest.mark.parametrize("kwargs,message", [
    ({"cameras": ["top"]}, "camera 'top' not found in .*'observation.images.front', 'observation.images.wrist'"),
    ({"proprio_key": "observation.joints"}, "proprio key 'observation.joints' not in .*observation.state"),
    ({"action_key": "act"}, "action key 'act' not in"),
])
def test_a_missing_camera_or_key_is_named(v2, tmp_path, kwargs, message):
    with pytest.raises(DataFileError, match=message):
        import_lerobot(v2[0], tmp_path / "x.hdf5", progress=False, **kwargs)
    assert not (tmp_path / "x.hdf5").exists()


def test_a_missing_video_or_folder_is_named(v2, tmp_path):
    import shutil

    root = tmp_path / "broken"
    shutil.copytree(v2[0], root)
    (root / "videos/chunk-000/observation.images.front/episode_000001.mp4").unlink()
    with pytest.raises(DataFileError, match="episode 1: videos/chunk-000/observation.images.front/episode_000001.mp4 "
                                            "missing"):
        import_lerobot(root, tmp_path / "x.hdf5", progress=False)
    with pytest.raises(DataFileError, match="meta/info.json missing"):
        import_lerobot(tmp_path / "nothing", tmp_path / "x.hdf5", progress=False)


def test_csv_and_jsonl_labels_are_written_as_the_episodes_segments(imported_v2, tmp_path):
    from training.vqa import windows

    csv = tmp_path / "labels.csv"
    csv.write_text("episode,start,end,narration,category\n0,0,32,reach the mug,reach\n0,32,64,lift the mug,lift\n"
                   "demo_1,0,32,reach the mug,reach\n2,16,48,knock the mug over,knock\n")
    rows = labels.read_label_file(csv)
    jsonl = tmp_path / "labels.jsonl"
    jsonl.write_text("\n".join(json.dumps(r) for r in rows))
    assert labels.read_label_file(jsonl) == rows
    segments = labels.check_labels(rows, labels.episode_lengths(imported_v2))
    out = labels.write_labelled(imported_v2, tmp_path / "labelled.hdf5", segments)
    ws = windows(load_episodes(out))
    assert [(w.episode.name, w.start, w.end, w.narration, w.category) for w in ws] == [
        ("demo_0", 0, 32, "reach the mug", "reach"), ("demo_0", 32, 64, "lift the mug", "lift"),
        ("demo_1", 0, 32, "reach the mug", "reach"), ("demo_2", 16, 48, "knock the mug over", "knock")]


@pytest.mark.parametrize("rows,message", [
    ([{"episode": "demo_7", "start": 0, "end": 64, "narration": "x"}], "episode 'demo_7' is not in the dataset"),
    ([{"episode": "demo_0", "start": 10, "end": 74, "narration": "x"}], r"demo_0 \[10, 74\) is outside .* 64 steps"),
    ([{"episode": "demo_0", "start": 0, "end": 32, "narration": "x"},
      {"episode": "demo_1", "start": 0, "end": 16, "narration": "x"}], r"demo_1 \[0, 16\) is 16 steps, .* 32"),
    ([{"episode": "demo_0", "start": 0, "end": 32, "narration": "x"},
      {"episode": "demo_0", "start": 16, "end": 48, "narration": "x"}], "overlap"),
    ([{"episode": "demo_0", "start": 0, "end": 64, "narration": "x"}], "2 episodes have no segment .*demo_1"),
])
def test_labels_that_do_not_fit_the_episodes_are_refused_by_name(imported_v2, rows, message):
    with pytest.raises(DataFileError, match=message):
        labels.check_labels(rows, labels.episode_lengths(imported_v2))


def test_unlabelled_episodes_can_be_skipped_and_a_bad_row_is_named(imported_v2, tmp_path):
    rows = [{"episode": "demo_0", "start": 0, "end": 64, "narration": "x"}]
    assert list(labels.check_labels(rows, labels.episode_lengths(imported_v2), skip_unlabeled=True)) == ["demo_0"]
    bad = tmp_path / "bad.csv"
    bad.write_text("episode,start,end,narration\n0,0,64,\n")
    with pytest.raises(DataFileError, match=r"bad.csv: row 1: missing \['narration'\]"):
        labels.read_label_file(bad)


def label_by_mean_action(episode):
    """A labels function as a user writes one: it sees the episode's arrays."""
    return [{"start": 0, "end": 64, "narration": "moves right" if episode.actions[:, 0].mean() > 0 else "moves left"}]


def test_a_labels_function_is_called_with_each_episode(imported_v2, v2):
    fn = labels.label_function("tests.lm.test_lerobot:label_by_mean_action")
    rows = labels.compute_labels(fn, imported_v2)
    assert [r["narration"] for r in rows] == ["moves right" if a[:, 0].mean() > 0 else "moves left"
                                              for a in v2[1]["action"]]
    with pytest.raises(DataFileError, match="labels function 'tests.lm.test_lerobot:nope'"):
        labels.label_function("tests.lm.test_lerobot:nope")


def label_by_task(episode):
    """A labels function that narrates in the words of the episode's own task string."""
    return [{"start": 0, "end": 64, "narration": f"the robot tries to {episode.attrs['tasks'][0]}"}]


@pytest.mark.parametrize("version", ["v2.1", "v3.0"])
def test_the_datasets_task_strings_name_the_data_and_reach_a_labels_function(tmp_path, version):
    from training.data import dataset_info

    write_lerobot(tmp_path / "mug", version, episodes=2, codec="libx264")
    import_lerobot(tmp_path / "mug", tmp_path / "out.hdf5", image_size=16, progress=False)
    env = dataset_info(tmp_path / "out.hdf5")["env_args"]
    assert env["task"] == "pick up the mug" and env["tasks"] == ["pick up the mug"]
    rows = labels.compute_labels(labels.label_function("tests.lm.test_lerobot:label_by_task"), tmp_path / "out.hdf5")
    assert [r["narration"] for r in rows] == ["the robot tries to pick up the mug"] * 2
    import_lerobot(tmp_path / "mug", tmp_path / "named.hdf5", image_size=16, task="mug", progress=False)
    assert dataset_info(tmp_path / "named.hdf5")["env_args"]["task"] == "mug"  # --task still wins


def test_a_dataset_whose_writer_never_called_finalize_is_named(tmp_path):
    import shutil

    root = tmp_path / "mug"
    write_lerobot(root, "v3.0", episodes=2, codec="libx264")
    cut = tmp_path / "cut"
    shutil.copytree(root, cut)
    data = cut / "data/chunk-000/file-000.parquet"
    data.write_bytes(data.read_bytes()[:-200])  # a ParquetWriter not closed: no footer yet
    with pytest.raises(DataFileError, match=r"data/chunk-000/file-000.parquet: not a complete parquet file .*"
                                            r"must call LeRobotDataset.finalize\(\)"):
        import_lerobot(cut, tmp_path / "x.hdf5", progress=False)
    shutil.rmtree(root / "meta/episodes")  # the episode metadata is written by finalize()
    with pytest.raises(DataFileError, match=r"no meta/episodes/\*/\*.parquet files though data/ holds frames: .*"
                                            r"must call LeRobotDataset.finalize\(\)"):
        import_lerobot(root, tmp_path / "x.hdf5", progress=False)
    assert not (tmp_path / "x.hdf5").exists()
