"""The bounce-out predictability bench's rows, on a few real Fork episodes: the privileged features
describe the state the place started from and the plan it ran, the outcomes are high releases, a
snapshot replay reproduces each outcome, and the design matrix labels bounce-outs."""

import numpy as np
import pytest

from bench.bounce_predictability import HIGH_OUTCOMES, KINDS, design, simulate
from sim.policy import BasePolicy
from sim.tasks.fork import HIGH_RELEASE_M

EPISODES = 6


@pytest.fixture(scope="module")
def rows(fork_env):
    policy = BasePolicy(fork_env.task)
    return [simulate(fork_env, policy, 0, i, chaos=i < 2) for i in range(EPISODES)]


def test_every_row_has_finite_features_of_the_place_start_and_its_plan(rows):
    names = list(rows[0]["features"])
    for r in rows:
        f = r["features"]
        assert list(f) == names
        assert all(np.isfinite(v) for v in f.values()), f
        assert f["grasped_tines"] == float(r["pick_category"] == "tines_pick")
        for axis in "xyz":
            assert f[f"offset_{axis}"] == pytest.approx(f[f"fork_{axis}"] - f[f"hand_{axis}"], abs=1e-9)
        plan = r["plan"]
        assert plan.shape == (64, 8)
        assert plan[int(f["t_open"]), 7] > 0 and (plan[:int(f["t_open"]), 7] == 0).all()
        assert np.linalg.norm(plan[0, :3] - [f["hand_x"], f["hand_y"], f["hand_z"]]) < 0.01  # plans start at the hand


def test_outcomes_are_high_releases_and_their_release_height_is_the_plans(rows):
    high = [r for r in rows if r["place_category"] in HIGH_OUTCOMES]
    assert len(high) >= EPISODES - 1, [r["place_category"] for r in rows]
    for r in high:
        assert r["release_height"] > HIGH_RELEASE_M
        assert r["release_height"] == pytest.approx(r["features"]["release_lowest_z"], abs=0.05)


def test_a_snapshot_replay_reproduces_the_outcome_and_every_perturbation_ran(rows):
    chaos = [r for r in rows if "chaos" in r]
    assert chaos and all(r["episode"] < 2 for r in chaos)
    for r in chaos:
        assert r["chaos"]["replay"] == r["place_category"]
        assert {run["kind"] for run in r["chaos"]["runs"]} == set(KINDS)


def test_an_episode_is_a_function_of_seed_and_index(fork_env, rows):
    again = simulate(fork_env, BasePolicy(fork_env.task), 0, 3, chaos=False)
    assert again["features"] == rows[3]["features"] and again["place_category"] == rows[3]["place_category"]


def test_the_design_labels_bounce_outs_of_the_high_releases(rows):
    x, y, names = design(rows, full_plan=True)
    high = [r for r in rows if r["place_category"] in HIGH_OUTCOMES]
    assert x.shape == (len(high), len(rows[0]["features"]) + 64 * 8) == (len(y), len(names))
    assert y.tolist() == [int(r["place_category"] == "bounced_out") for r in high]
    assert x[:, names.index("aim_r")].tolist() == [r["features"]["aim_r"] for r in high]
