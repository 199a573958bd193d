import json

import h5py
import numpy as np
import pytest

from cli.main import main as forewarn
from models.world_model import WorldModel
from training.data import DataFileError, WindowSampler, dataset_splits, load_episodes
from training.train_world_model import train


@pytest.fixture(scope="module")
def trained(squares_file, tmp_path_factory):
    out = tmp_path_factory.mktemp("wm")
    report = train(squares_file, out, preset="tiny", steps=300, batch=8, seq_len=16, lr=2e-3,
                   checkpoint_every=50, resume=False, progress=False)
    return out, report


def test_short_training_lowers_the_loss_and_beats_copying_the_last_frame(trained):
    out, report = trained
    val = [h["val_loss"] for h in report["history"]]
    assert val[-1] < 0.8 * val[0]
    ol = report["open_loop_mean"]
    assert ol["model"] < ol["copy_last"]
    # the baseline's error grows with the horizon as the square moves away; a sanity check of the data
    copy = report["open_loop"]["copy_last_mse"]
    assert copy[-1] > copy[0]


def test_training_writes_model_figure_report_and_checkpoint(trained):
    out, _ = trained
    for name in ("world_model.safetensors", "world_model.json", "open_loop.png", "validation_curve.png",
                 "training_report.json",
                 "checkpoint/model.safetensors", "checkpoint/optimizer.safetensors", "checkpoint/state.json"):
        assert (out / name).is_file(), name
    assert (out / "open_loop.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    model = WorldModel.load(out)
    # normalisation statistics were fitted on the data, not left at identity
    assert model.action_norm.low != [-1.0] * 8


def test_world_model_never_trains_or_validates_on_the_test_episodes(squares_file, trained):
    _, report = trained
    test = {e.name for e in dataset_splits(load_episodes(squares_file))["test"]}
    train_names, val_names = set(report["split"]["train"]), set(report["split"]["val"])
    assert test and train_names and val_names
    assert not (test & train_names or test & val_names or train_names & val_names)
    assert len(test | train_names | val_names) == 24
    # the written model is the best validated one
    assert report["best"]["val_loss"] == min(h["val_loss"] for h in report["history"])


def test_time_budget_stops_the_run_and_a_rerun_resumes_it(squares_file, tmp_path):
    first = train(squares_file, tmp_path, preset="tiny", steps=30, batch=2, seq_len=8, checkpoint_every=10,
                  progress=False, minutes=1e-6)
    assert first["stopped"] == "time budget" and first["steps_run"] == 1
    second = train(squares_file, tmp_path, preset="tiny", steps=30, batch=2, seq_len=8, checkpoint_every=10,
                   progress=False)
    assert second["stopped"] == "steps" and [h["step"] for h in second["history"]] == [1, 10, 20, 30]


def test_resume_continues_from_the_checkpoint(squares_file, tmp_path):
    first = train(squares_file, tmp_path, preset="tiny", steps=20, batch=2, seq_len=8, checkpoint_every=10,
                  resume=True, progress=False)
    assert [h["step"] for h in first["history"]] == [10, 20]
    state = json.loads((tmp_path / "checkpoint" / "state.json").read_text())
    assert state["meta"]["step"] == 20
    second = train(squares_file, tmp_path, preset="tiny", steps=30, batch=2, seq_len=8, checkpoint_every=10,
                   resume=True, progress=False)
    assert [h["step"] for h in second["history"]] == [10, 20, 30]
    assert second["history"][:2] == first["history"]


def test_init_warm_starts_from_a_trained_world_model(squares_file, trained, tmp_path):
    trained_dir, report = trained
    kw = dict(preset="tiny", steps=1, batch=2, seq_len=16, lr=1e-6, checkpoint_every=1, progress=False)
    fresh = train(squares_file, tmp_path / "fresh", **kw)
    warm = train(squares_file, tmp_path / "warm", init=trained_dir, **kw)
    # one tiny step from the trained weights validates where the trained model did, far below a fresh start
    assert warm["history"][0]["val_loss"] < 1.1 * report["best"]["val_loss"]
    assert warm["history"][0]["val_loss"] < 0.5 * fresh["history"][0]["val_loss"]
    assert warm["init"] == str(trained_dir)


def test_cli_refuses_an_init_of_another_preset_by_name(squares_file, trained, tmp_path, capsys):
    code = forewarn(["train-world-model", "--data", str(squares_file), "--out", str(tmp_path / "o"),
                     "--preset", "small", "--init", str(trained[0]), "--steps", "1"])
    assert code == 2
    assert "--init" in capsys.readouterr().err


def test_window_sampler_weights_episodes_by_their_number_of_windows(squares_file):
    episodes = load_episodes(squares_file)
    episodes[0].actions = np.concatenate([episodes[0].actions] * 10)  # one long episode
    for c in episodes[0].images:
        episodes[0].images[c] = np.concatenate([episodes[0].images[c]] * 10)
    episodes[0].proprio = np.concatenate([episodes[0].proprio] * 10)
    sampler = WindowSampler(episodes, 16)
    assert sampler.weights[0] == pytest.approx((240 - 15) / (240 - 15 + 23 * (24 - 15)))
    batch = sampler.sample(5)
    assert batch["images"]["front"].shape == (5, 16, 32, 32, 3) and batch["actions"].shape == (5, 16, 8)


def corrupt(src, dst, edit):
    with h5py.File(src, "r") as a, h5py.File(dst, "w") as b:
        a.copy("data", b)
        edit(b)
    return dst


@pytest.mark.parametrize("edit, message", [
    (lambda f: f["data/demo_3/obs"].__delitem__("state"), "data/demo_3/obs: missing key 'state'"),
    (lambda f: f["data/demo_5"].__delitem__("actions"), "data/demo_5: missing key 'actions'"),
    (lambda f: (f["data/demo_2"].__delitem__("actions"),
                f["data/demo_2"].create_dataset("actions", data=np.zeros((24, 8, 1), np.float32))),
     "data/demo_2/actions: expected rank 2"),
    (lambda f: (f["data/demo_4/obs"].__delitem__("wrist_image"),
                f["data/demo_4/obs"].create_dataset("wrist_image", data=np.zeros((20, 32, 32, 3), np.uint8))),
     "data/demo_4/obs/wrist_image: length 20 != actions length 24"),
    (lambda f: f["data/demo_1/actions"].__setitem__((3, 0), np.nan), "data/demo_1/actions: contains NaN"),
])
def test_bad_files_name_the_demo_and_the_key(squares_file, tmp_path, edit, message):
    bad = corrupt(squares_file, tmp_path / "bad.hdf5", edit)
    with pytest.raises(DataFileError) as err:
        load_episodes(bad)
    assert message in str(err.value)


def test_cli_reports_a_bad_file_without_a_traceback(squares_file, tmp_path, capsys):
    bad = corrupt(squares_file, tmp_path / "bad.hdf5", lambda f: f["data/demo_3/obs"].__delitem__("state"))
    code = forewarn(["train-world-model", "--data", str(bad), "--out", str(tmp_path / "o"), "--preset", "tiny"])
    assert code == 2
    assert "data/demo_3/obs: missing key 'state'" in capsys.readouterr().err
