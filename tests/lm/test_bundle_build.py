"""`forewarn bundle build` end to end: a LeRobot v3.0 folder and a labels CSV -> world model (tiny
preset), narrator (the tiny Llama with SmolLM2's tokenizer), a verifier reused from another bundle ->
a bundle that `forewarn serve` serves; a rerun resumes instead of retraining."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from bench.harness import ServerProcess
from cli.main import main as forewarn
from models.bundle import BACKBONE_DIR, Bundle
from tests.lm.lerobot_layout import write_lerobot

NARRATIONS = ["The robot grasps the mug by its handle and lifts it.",
              "The robot grasps the mug by the rim and lifts it.",
              "The gripper pushes the mug over."]


def build_args(data, labels, out, work, tiny_bundle, *extra):
    return ["bundle", "build", "--data", str(data), *(["--labels", str(labels)] if labels else []), "--out", str(out),
            "--work", str(work), "--preset", "tiny", "--wm-steps", "4", "--backbone", str(tiny_bundle / BACKBONE_DIR),
            "--narrator-epochs", "1", "--narrator-batch", "2", "--threads", "2", *extra]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("robot") / "my_arm"
    write_lerobot(root, "v3.0", episodes=8, per_file=4)
    labels = root.parent / "labels.csv"
    labels.write_text("episode,start,end,narration\n" + "".join(
        f"{e},0,64,{NARRATIONS[e % 3]}\n" for e in range(8)))
    return root, labels


@pytest.fixture(scope="module")
def built(dataset, tiny_bundle, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("build")
    out, work = tmp / "bundles" / "my_arm", tmp / "work"
    args = build_args(*dataset, out, work, tiny_bundle, "--verifier-from", str(tiny_bundle))
    assert forewarn(args) == 0
    return {"out": out, "work": work, "args": args}


def test_build_writes_a_bundle_for_the_datasets_cameras_and_a_report(built):
    manifest = Bundle.read_manifest(built["out"])
    assert manifest["observation"]["cameras"] == ["front", "wrist"] and manifest["observation"]["image_size"] == 64
    assert manifest["action"] == {**manifest["action"], "dim": 8, "horizon": 64}
    assert manifest["verifier"]["kind"] == "verifier" and manifest["lm"]["verifier_adapter"]  # reused
    assert manifest["training"]["task"] == "pick up the mug"  # the dataset's one task string (meta/tasks.parquet)
    report = json.loads((built["work"] / "report.json").read_text())
    assert report["world_model"]["steps"] == 4 and np.isfinite(report["world_model"]["val_loss"])
    assert np.isfinite(report["narrator"]["best"]["val_loss"]) and report["narrator"]["stopped"] == "epochs"
    accuracy = report["narration_accuracy"]
    test_windows = len(manifest["training"]["split"]["test"])
    assert accuracy["metric"] == "nearest label" and accuracy["windows"] == test_windows >= 1
    assert 0.0 <= accuracy["imagined"] <= 1.0
    # a user's bundle gets the same diagnosis (here its few train windows hold one outcome: it says so)
    assert accuracy["probe"] == {"missing": "probe: the train split has 1 outcome category; it needs two or more"}
    assert report["sizes_mb"]["bundle"] > 0 and set(report["stage_seconds"]) == {
        "import", "labels", "world model", "narrator", "narration accuracy"}


def test_a_rerun_reuses_every_finished_stage(built, capsys):
    before = Bundle.read_manifest(built["out"])["id"]
    assert forewarn(built["args"]) == 0
    out = capsys.readouterr().out
    assert out.count("done in an earlier run, reused") == 5
    assert Bundle.read_manifest(built["out"])["id"] == before


def test_the_built_bundle_is_served_and_steers(built):
    from forewarn_client import Client

    server = ServerProcess(built["out"], server_id="built").start()
    try:
        server.wait_ready(180)
        rng = np.random.default_rng(0)
        observation = {"images": {c: rng.integers(0, 256, (64, 64, 3), dtype=np.uint8) for c in ("front", "wrist")},
                       "proprio": rng.normal(size=8).astype(np.float32)}
        plans = rng.normal(size=(6, 64, 8)).astype(np.float32)
        with Client(server.url) as client:
            reply = client.steer("pick up the mug by its handle", observation, plans, k=2)
    finally:
        server.stop()
    assert reply["plan"].shape == (64, 8) and 0 <= reply["chosen"] < len(reply["candidates"]) <= 2
    assert all(isinstance(c["narration"], str) for c in reply["candidates"])


def test_an_unlabelled_dataset_or_a_bad_label_stops_before_training(dataset, tiny_bundle, tmp_path, capsys):
    root, _ = dataset
    assert forewarn(build_args(root, None, tmp_path / "b", tmp_path / "w", tiny_bundle)) == 2
    assert "demo_0 has no narrated segments; give narration labels (--labels)" in capsys.readouterr().err
    bad = tmp_path / "bad.csv"
    bad.write_text("episode,start,end,narration\n9,0,64,lifts it\n")
    assert forewarn(build_args(root, bad, tmp_path / "b", tmp_path / "w", tiny_bundle)) == 2
    assert "episode 'demo_9' is not in the dataset" in capsys.readouterr().err
    assert not (tmp_path / "w" / "world_model").exists()


def test_the_work_directory_is_never_the_bundle_it_writes(dataset, tiny_bundle, tmp_path, monkeypatch, capsys):
    """Writing the bundle replaces --out: a default work directory (runs/<out name>) that would be --out
    moves aside, and a --work inside --out stops before anything is done."""
    from pathlib import Path

    from cli.bundle import work_dir

    monkeypatch.chdir(tmp_path)
    assert work_dir(Path("bundles/arm"), None) == Path("runs/arm")
    assert work_dir(Path("runs/arm"), None) == Path("runs/arm.work")
    assert work_dir(Path("runs/arm"), Path("scratch")) == Path("scratch")
    root, labels = dataset
    assert forewarn(build_args(root, labels, tmp_path / "b", tmp_path / "b" / "w", tiny_bundle)) == 2
    assert "--work" in capsys.readouterr().err and not (tmp_path / "b").exists()


def test_a_narrated_hdf5_builds_without_labels_and_is_scored_by_outcome_category(tiny_bundle, tmp_path):
    """The simulator's datasets carry their narrations: the same command builds their bundles."""
    from tests.lm.test_train_narrator import write_dataset

    data = write_dataset(tmp_path / "cup.hdf5", episodes=8)
    assert forewarn(build_args(data, None, tmp_path / "cup", tmp_path / "work", tiny_bundle)) == 0
    report = json.loads((tmp_path / "work" / "report.json").read_text())
    assert report["narration_accuracy"]["metric"] == "category" and 0 <= report["narration_accuracy"]["oracle"] <= 1
    assert "import" not in report["stage_seconds"] and "labels" not in report["stage_seconds"]
    assert Bundle.read_manifest(tmp_path / "cup")["verifier"]["kind"] == "base"  # no verifier given: zero-shot


def test_a_world_model_trained_elsewhere_is_used_as_it_is(built, dataset, tiny_bundle, tmp_path, capsys):
    wm = built["work"] / "world_model"
    weights = (wm / "world_model.safetensors").read_bytes()
    out, work = tmp_path / "bundle", tmp_path / "work"
    assert forewarn(build_args(*dataset, out, work, tiny_bundle, "--world-model", str(wm))) == 0
    assert "== world model\n" in capsys.readouterr().out
    assert (wm / "world_model.safetensors").read_bytes() == weights  # not trained further
    assert not (work / "world_model").exists()
    report = json.loads((work / "report.json").read_text())
    assert report["world_model"]["steps"] == 4
    from models.world_model import WorldModel

    served, source = Bundle.load(out).world_model.state_dict(), WorldModel.load(wm).state_dict()
    assert served.keys() == source.keys() and all(torch.equal(served[k], source[k]) for k in source)
