"""The dataset writer follows the HDF5 contract, the world-model trainer's reader reads it back, and a
file depends on the seed only (not on the number of workers)."""

import json

import h5py
import numpy as np
import pytest

from sim.dataset import generate
from training.data import dataset_info, load_episodes


@pytest.fixture(scope="module")
def cup_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("sim") / "cup.hdf5"
    summary = generate("cup", 6, path, seed=3, workers=2, demos=2, chunk=2, progress=False)
    return path, summary


def test_generated_cup_file_reads_back_through_the_trainers_reader(cup_file):
    path, summary = cup_file
    episodes = load_episodes(path)
    assert [e.name for e in episodes] == [f"demo_{i}" for i in range(6)]
    env_args = dataset_info(path)["env_args"]
    assert env_args == {"task": "cup", "cameras": ["front", "wrist"], "fps": 15, "image_size": 64,
                        "action_space": "ee_pos3_quat4_gripper1", "seed": 3}
    for ep in episodes:
        assert set(ep.images) == {"front", "wrist"}
        assert all(v.shape == (64, 64, 64, 3) and v.dtype == np.uint8 for v in ep.images.values())
        assert ep.proprio.shape == (64, 8) and ep.actions.shape == (64, 8)
        assert ep.attrs["num_samples"] == 64
        np.testing.assert_allclose(np.linalg.norm(ep.actions[:, 3:7], axis=1), 1.0, atol=1e-5)
        (seg,) = ep.segments
        assert (seg["start"], seg["end"], seg["phase"]) == (0, 64, "grasp")
        assert seg["mode"] == ep.attrs["behavior"] and seg["category"] and seg["narration"]
        assert set(seg["outcome"]) >= {"grasped_part", "lifted", "tipped", "finger_inside"}
    # the paper's split of demonstrations (handle, rim), each reaching its mode's clean outcome
    demos = [e for e in episodes if e.attrs["source"] == "demo"]
    assert [(e.attrs["behavior"], e.segments[0]["category"]) for e in demos] == [
        ("handle", "handle_lift"), ("rim", "rim_lift")]
    assert [e.attrs["source"] for e in episodes[2:]] == ["rollout"] * 4
    counted = sum(n for per_mode in summary["categories"].values() for c in per_mode.values() for n in c.values())
    assert counted == 6 and summary["episodes_per_min"] > 0


def test_actions_are_applied_at_their_observation(cup_file):
    (ep, *_) = load_episodes(cup_file[0])
    # the measured pose follows the commanded one a step later (stiff weld), so obs[t+1] ~ actions[t]
    lag = np.linalg.norm(ep.proprio[1:, :3] - ep.actions[:-1, :3], axis=1)
    ahead = np.linalg.norm(ep.proprio[:-1, :3] - ep.actions[:-1, :3], axis=1)
    assert np.median(lag) < 0.004 and np.median(lag) < np.median(ahead)


def test_same_seed_same_file_whatever_the_worker_count(cup_file, tmp_path):
    other = tmp_path / "again.hdf5"
    generate("cup", 6, other, seed=3, workers=1, demos=2, chunk=4, progress=False)
    with h5py.File(cup_file[0]) as a, h5py.File(other) as b:
        for name in a["data"]:
            for key in ("actions", "obs/state", "obs/front_image", "obs/wrist_image"):
                np.testing.assert_array_equal(a["data"][name][key][()], b["data"][name][key][()])
            assert a["data"][name].attrs["segments"] == b["data"][name].attrs["segments"]
    assert not list(tmp_path.glob(".*")), "temporary shards or partial files left behind"


def test_fork_episodes_have_a_pick_and_a_place_segment(tmp_path):
    path = tmp_path / "fork.hdf5"
    generate("fork", 2, path, seed=0, workers=1, demos=1, progress=False)
    eps = load_episodes(path)
    assert [len(e) for e in eps] == [128, 128]
    for ep in eps:
        pick, place = ep.segments
        assert (pick["start"], pick["end"], pick["phase"]) == (0, 64, "pick")
        assert (place["start"], place["end"], place["phase"]) == (64, 128, "place")
        assert ep.attrs["behavior"] == f"{pick['mode']}_{place['mode']}"
        assert "fork_location" in place["outcome"] and "fork_location" not in pick["outcome"]
    assert json.loads(json.dumps(eps[0].segments))  # plain JSON, no numpy scalars


def test_bad_generation_arguments_are_refused(tmp_path):
    with pytest.raises(ValueError, match="episodes/demos"):
        generate("cup", 3, tmp_path / "x.hdf5", demos=5, progress=False)
    with pytest.raises(ValueError, match="task: unknown task 'bag'"):
        generate("bag", 3, tmp_path / "x.hdf5", progress=False)


def test_render_draws_an_episode_of_a_dataset_file(cup_file, tmp_path, capsys):
    from cli.main import main as forewarn

    out = tmp_path / "demo1.png"
    assert forewarn(["sim", "render", "--from", str(cup_file[0]), "--episode", "1", "--out", str(out)]) == 0
    segment = json.loads(h5py.File(cup_file[0])["data/demo_1"].attrs["segments"])[0]
    assert segment["narration"] in capsys.readouterr().out and out.stat().st_size > 1000
    assert segment["canonical_narration"].startswith("The robot grasps the cup by the")  # demo 1: a grasp mode
    assert forewarn(["sim", "render", "--from", str(cup_file[0]), "--episode", "99", "--out", str(out)]) == 2
    assert "has no group data/demo_99" in capsys.readouterr().err
