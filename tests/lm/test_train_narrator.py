"""VQA builder and `forewarn train-narrator` end to end on a small dataset file in the sim's format,
with a tiny world model and the tiny random Llama backbone (mechanics, not quality)."""

from __future__ import annotations

import argparse
import json

import h5py
import numpy as np
import pytest
import torch

from models.bundle import BACKBONE_DIR, Bundle
from models.world_model import WorldModel, WorldModelConfig, downsample
from training import train_narrator
from training.narration_categories import narration_category
from training.vqa import build_vqa, window_latents, windows

NARR = {"handle_lift": "The robot grasps the cup by the handle and lifts it about 7 cm; the cup stays upright.",
        "rim_lift": "The robot grasps the cup by the rim with one finger inside the cup and lifts it about 6 cm.",
        "knocked_over": "The gripper pushes against the cup and knocks it over onto its side."}


OUTCOME = {c: {"grasped_part": part, "lifted": part != "none", "tipped": part == "none", "finger_inside": part == "rim",
               "dropped": False, "lifted_height": 0.07, "tilt_deg": 0.0, "displacement": 0.0}
           for c, part in (("handle_lift", "handle"), ("rim_lift", "rim"), ("knocked_over", "none"))}


def write_dataset(path, episodes=10, T=64, seed=0, canonical=None):
    rng = np.random.default_rng(seed)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps({"task": "cup", "cameras": ["front", "wrist"], "fps": 15,
                                             "image_size": 64, "action_space": "ee_pos3_quat4_gripper1", "seed": 0})
        for i in range(episodes):
            cat = list(NARR)[i % 3]
            g = data.create_group(f"demo_{i}")
            for cam in ("front", "wrist"):
                g.create_dataset(f"obs/{cam}_image", data=rng.integers(0, 255, (T, 64, 64, 3), dtype=np.uint8))
            g.create_dataset("obs/state", data=rng.normal(size=(T, 8)).astype(np.float32))
            g.create_dataset("actions", data=rng.normal(size=(T, 8)).astype(np.float32))
            g.attrs["num_samples"] = T
            g.attrs["behavior"] = cat
            g.attrs["source"] = "rollout"
            segment = {"start": 0, "end": T, "phase": "grasp", "mode": cat, "outcome": OUTCOME[cat],
                       "narration": NARR[cat], "category": cat}
            if canonical:
                segment["canonical_narration"] = canonical[cat]
            g.attrs["segments"] = json.dumps([segment])
    return path


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_dataset(tmp_path_factory.mktemp("data") / "cup.hdf5")


@pytest.fixture(scope="module")
def world_model_dir(tmp_path_factory):
    torch.manual_seed(0)
    return WorldModel(WorldModelConfig.preset("tiny")).save(tmp_path_factory.mktemp("wm"))


def test_vqa_windows_use_imagined_or_posterior_latents_split_by_episode(dataset, world_model_dir):
    wm = WorldModel.load(world_model_dir)
    sets = build_vqa(dataset, wm, split_seed=0)
    eps = [set(s.extra["episodes"]) for s in sets.values()]
    assert sum(len(e) for e in eps) == 10 and not (eps[0] & eps[1] or eps[0] & eps[2] or eps[1] & eps[2])
    assert all(len(s) > 0 for s in sets.values())
    train = sets["train"]
    assert train.latents.shape == (len(train), 16, wm.latent_dim)
    # the first training window by hand: imagined = posterior of frame 0, then the prior along its actions
    from training.data import load_episodes

    ep = next(e for e in load_episodes(dataset) if e.name == train.episodes[0])
    w = windows([ep])[0]
    imagined = wm.imagine_plans({c: torch.from_numpy(ep.images[c][:1]) for c in ("front", "wrist")},
                                torch.from_numpy(ep.proprio[:1]), torch.from_numpy(ep.actions[None]))
    torch.testing.assert_close(train.latents[0], downsample(imagined, 16)[0])
    oracle = window_latents(wm, [w], oracle=True, progress=False)[0]
    assert (oracle - train.latents[0]).abs().max() > 1e-4  # posterior of real frames != open-loop prior
    torch.testing.assert_close(oracle[0], train.latents[0][0])  # both start from the same posterior
    assert train.narrations[0] == NARR[train.categories[0]]


def test_vqa_targets_are_the_canonical_phrasing_when_the_dataset_has_one(tmp_path):
    from training.data import load_episodes

    canonical = {c: f"canonical {c}" for c in NARR}
    eps = load_episodes(write_dataset(tmp_path / "c.hdf5", episodes=3, canonical=canonical))
    assert [w.narration for w in windows(eps)] == [canonical[c] for c in list(NARR)[:3]]
    assert [w.narration for w in windows(load_episodes(write_dataset(tmp_path / "p.hdf5", episodes=3)))] == \
        [NARR[c] for c in list(NARR)[:3]]


@pytest.fixture(scope="module")
def trained_bundle(dataset, world_model_dir, tiny_bundle, tmp_path_factory):
    parser = argparse.ArgumentParser()
    train_narrator.add_arguments(parser)
    out = tmp_path_factory.mktemp("trained") / "bundle"
    args = parser.parse_args(["--data", str(dataset), "--world-model", str(world_model_dir), "--out", str(out),
                              "--backbone", str(tiny_bundle / BACKBONE_DIR), "--epochs", "2", "--batch", "4",
                              "--lr", "3e-3", "--projector-lr", "3e-3"])
    assert train_narrator.run(args) == 0
    return out


def test_train_narrator_writes_a_bundle_that_loads_and_narrates(trained_bundle):
    b = Bundle.load(trained_bundle, device="cpu")
    training = b.manifest["training"]
    # the untrained state, then one validation per epoch
    assert training["epochs_run"] == 2 and [h["step"] for h in training["history"]] == [0, 2, 4]
    best = max(training["history"], key=lambda h: (h["val_accuracy"], -h["val_loss"]))
    assert training["best"] == {k: best[k] for k in ("step", "epoch", "val_loss", "val_accuracy")}
    assert training["history"][-1]["train_loss"] < 12.0  # learning, from ~ln(49152) = 10.8 at random
    assert b.manifest["verifier"]["kind"] == "base" and b.manifest["lm"]["verifier_adapter"] is None
    assert set(training["split"]["test"]).isdisjoint(training["split"]["train"])
    text = b.narrator.narrate(torch.randn(2, 16, b.world_model.latent_dim), max_new_tokens=6)
    assert len(text) == 2 and all(isinstance(t, str) for t in text)


def eval_parser() -> argparse.ArgumentParser:
    from training import evaluate

    parser = argparse.ArgumentParser()
    evaluate.add_arguments(parser)
    return parser


def test_eval_narration_scores_the_bundles_test_episodes_for_both_latent_kinds(trained_bundle, dataset, tmp_path,
                                                                             capsys):
    from training import evaluate

    parser = eval_parser()
    out = tmp_path / "narration.json"
    args = parser.parse_args(["narration", "--bundle", str(trained_bundle), "--data", str(dataset),
                              "--json", str(out)])
    assert evaluate.run(args) == 0
    result = json.loads(out.read_text())
    report = result["bundles"][0]
    test_eps = Bundle.read_manifest(trained_bundle)["training"]["split"]["test"]
    assert report["windows"] == len(test_eps) and report["trained_on"] == "imagined"
    for kind in ("imagined", "oracle"):
        assert 0.0 <= report[kind]["gt_accuracy"] <= 1.0
        assert {e["category"] for e in report[kind]["examples"]} <= set(NARR)
        confusion = report[kind]["confusion"]
        assert sum(sum(row.values()) for row in confusion.values()) == report["windows"]
        for c, row in confusion.items():  # per-class accuracy is the confusion matrix's diagonal share
            assert report[kind]["per_category"][c] == round(row.get(c, 0) / sum(row.values()), 3)
        probe = report[kind]["probe"]  # the ceiling, scored on the same windows
        assert sum(probe["counts"].values()) == report["windows"] and 0.0 <= probe["gt_accuracy"] <= 1.0
    assert report["probe"] == {"fitted_on": str(dataset), "split": "train"}
    assert "FOREWARN (trained on imagined latents, evaluated on imagined latents)" in result["table"]
    assert "latent probe, fitted on the training data's train split (ceiling on imagined latents)" in result["table"]
    assert "Confusion, FOREWARN on imagined latents" in result["markdown"]
    # `--episodes all` is for files the bundle never saw: its own training data is refused
    args = parser.parse_args(["narration", "--bundle", str(trained_bundle), "--data", str(dataset),
                              "--episodes", "all"])
    assert evaluate.run(args) == 2
    assert "this is the bundle's training data" in capsys.readouterr().err


def test_the_ceiling_probe_fails_when_a_scored_test_window_reached_its_fit(trained_bundle, dataset, tmp_path):
    import shutil

    from training.eval_narration import narration_report

    manifest = Bundle.read_manifest(trained_bundle)
    seen = set(manifest["training"]["split"]["train"]) | set(manifest["training"]["split"]["val"])
    assert seen.isdisjoint(manifest["training"]["split"]["test"])
    report = narration_report(trained_bundle, dataset)  # the recorded split: the test windows are unseen
    assert "probe" in report["imagined"]
    # the probe re-splits the file with the bundle's split seed: another seed puts test episodes in its fit
    leaky = shutil.copytree(trained_bundle, tmp_path / "leaky")
    path = leaky / "bundle.json"
    path.write_text(path.read_text().replace('"split_seed": 0', '"split_seed": 3'))
    with pytest.raises(ValueError, match="probe: fitted on [0-9]+ of the scored episodes"):
        narration_report(leaky, dataset)


def test_eval_ceiling_scores_a_world_model_alone_on_windows_its_probe_never_saw(dataset, world_model_dir, tmp_path,
                                                                              capsys):
    from training import evaluate
    from training.data import dataset_splits, load_episodes

    parser = eval_parser()
    out = tmp_path / "ceiling.json"
    args = parser.parse_args(["ceiling", "--world-model", str(world_model_dir), "--train-data", str(dataset),
                              "--json", str(out)])
    assert evaluate.run(args) == 0
    report = json.loads(out.read_text())["world_models"][0]
    test = dataset_splits(load_episodes(dataset), 0)["test"]
    assert report["episodes"] == "test" and report["windows"] == len(windows(test))
    for kind in ("imagined", "oracle"):
        assert sum(report[kind]["counts"].values()) == report["windows"] and 0.0 <= report[kind]["gt_accuracy"] <= 1.0
    assert "| posterior latents |" in out.with_suffix(".md").read_text()
    # another file is scored whole; the training data itself is refused (its train split is in the fit)
    other = write_dataset(tmp_path / "other.hdf5", episodes=4, seed=5)
    whole = evaluate.run(parser.parse_args(["ceiling", "--world-model", str(world_model_dir), "--train-data",
                                            str(dataset), "--data", str(other)]))
    assert whole == 0 and "4 windows of other.hdf5, all episodes" in capsys.readouterr().out
    refused = parser.parse_args(["ceiling", "--world-model", str(world_model_dir), "--train-data", str(dataset),
                                 "--data", str(dataset)])
    assert evaluate.run(refused) == 2
    assert "this is the training data" in capsys.readouterr().err


def narrator_args(dataset, world_model_dir, tiny_bundle, out, *extra):
    parser = argparse.ArgumentParser()
    train_narrator.add_arguments(parser)
    return parser.parse_args(["--data", str(dataset), "--world-model", str(world_model_dir), "--out", str(out),
                              "--backbone", str(tiny_bundle / BACKBONE_DIR), "--epochs", "2", "--batch", "4", *extra])


def test_a_run_stopped_by_its_time_budget_resumes_where_it_stopped(dataset, world_model_dir, tiny_bundle, tmp_path):
    out = tmp_path / "bundle"
    assert train_narrator.run(narrator_args(dataset, world_model_dir, tiny_bundle, out, "--minutes", "1e-6")) == 0
    first = Bundle.read_manifest(out)["training"]
    assert first["stopped"] == "time budget" and first["steps"] == 0
    assert (tmp_path / "bundle.checkpoint" / "state.json").is_file()
    assert train_narrator.run(narrator_args(dataset, world_model_dir, tiny_bundle, out)) == 0
    second = Bundle.read_manifest(out)["training"]
    assert second["stopped"] == "epochs" and second["steps"] == 4
    assert second["history"][0] == first["history"][0] and [h["step"] for h in second["history"]] == [0, 2, 4]


def test_class_balanced_sampling_draws_a_minority_outcome_more_often():
    cats = ["rim"] * 9 + ["handle"]
    for power, handle_share in ((0.0, 0.1), (0.5, 0.25), (1.0, 0.5)):
        w = train_narrator.balanced_weights(cats, power)
        assert float(w[-1] / w.sum()) == pytest.approx(handle_share)


def test_a_world_model_that_trained_on_the_narrators_test_episodes_is_refused(dataset, world_model_dir, tmp_path):
    from training.data import DataFileError, dataset_splits, load_episodes

    splits = {k: [e.name for e in v] for k, v in dataset_splits(load_episodes(dataset)).items()}
    wm = tmp_path / "wm"
    wm.mkdir()
    (wm / "training_report.json").write_text(json.dumps({"split": {"train": splits["train"]}}))
    train_narrator.check_world_model_held_out(wm, splits["test"])  # its own split: fine
    (wm / "training_report.json").write_text(json.dumps({"split": {"train": splits["train"] + splits["test"][:1]}}))
    with pytest.raises(DataFileError, match="trained on 1 of the narrator's test episodes"):
        train_narrator.check_world_model_held_out(wm, splits["test"])


def test_a_missing_dataset_is_reported_not_a_traceback(world_model_dir, tmp_path, capsys):
    parser = argparse.ArgumentParser()
    train_narrator.add_arguments(parser)
    args = parser.parse_args(["--data", str(tmp_path / "nope.hdf5"), "--world-model", str(world_model_dir),
                              "--out", str(tmp_path / "b")])
    assert train_narrator.run(args) == 2
    assert "nope.hdf5: no such file" in capsys.readouterr().err


@pytest.mark.parametrize("category", list(NARR))
def test_category_matcher_names_the_category_of_each_narration(category):
    assert narration_category("cup", "grasp", NARR[category]) == category


def test_category_matcher_agrees_with_every_sim_narration_template():
    """Every phrasing the simulator writes for a category maps back to that category."""
    from sim.tasks import cup, fork

    values = {"h": 7, "r": 4, "upright": "stays upright", "moved": " but is pushed aside", "part": "handle",
              "where": "onto the table"}
    pick = {"handle_pick", "tines_pick", "pick_failed"}
    for task, table in (("cup", cup.NARRATIONS), ("fork", fork.NARRATIONS)):
        for category, templates in table.items():
            phase = "grasp" if task == "cup" else ("pick" if category in pick else "place")
            for template in templates:
                for part in ("handle", "rim") if "{part}" in template else ("handle",):
                    text = template.format(**{**values, "part": part})
                    assert narration_category(task, phase, text) == category, text


@pytest.mark.parametrize("n_classes", [0, 3])
def test_the_standardised_training_projector_folds_into_the_same_plain_projector(n_classes):
    from models.projector import LatentProjector

    torch.manual_seed(5)
    latents = torch.randn(20, 16, 12) * torch.logspace(-2, 2, 12) + torch.linspace(-5, 5, 12)
    proj = train_narrator.StandardizedProjector(12, 7, latents, n_classes, state_dropout=0.5).eval()
    if n_classes:
        torch.nn.init.normal_(proj.readout.weight, std=0.05)
        torch.nn.init.normal_(proj.classes)
    folded = proj.folded()
    assert type(folded) is LatentProjector and folded.n_classes == n_classes
    torch.testing.assert_close(folded(latents), proj(latents), rtol=1e-4, atol=1e-4)


def test_spec_choice_items_label_real_narrations_with_the_shipped_specs(dataset):
    from sim.choice_items import spec_choice_items
    from sim.spec import shipped_specs

    items = spec_choice_items(dataset, n=6, seed=0)
    assert set(items) == {s.name for s in shipped_specs("cup")}
    handle, rim = {NARR["handle_lift"]}, {NARR["rim_lift"]}
    accepted = {"cup_serve": handle, "cup_oily_handle": rim, "cup_drink_soon": handle, "cup_dentist": handle,
                "cup_varnished_handle": rim, "cup_rim_upright": rim, "cup_avoid_handle": rim}
    assert set(accepted) == set(items)
    for name, its in items.items():
        assert len(its) == 6
        for it in its:
            assert {it.narrations[i] for i in it.good} == accepted[name] & set(it.narrations)
            assert 0 < len(it.good) < len(it.narrations)
