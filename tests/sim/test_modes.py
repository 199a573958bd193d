"""Each scripted mode reaches its intended outcome in most seeds, at the base policy's noise level."""

from collections import Counter

import pytest

from sim.spec import shipped_specs

SEEDS = range(20)


@pytest.mark.parametrize("mode", ["handle", "rim", "knock"])
def test_cup_mode_reaches_its_intended_outcome(cup_env, run_mode, mode):
    intended = cup_env.task.intended["grasp"][mode]
    cats = Counter(run_mode(cup_env, seed, [mode])[0].category for seed in SEEDS)
    assert sum(cats[c] for c in intended) >= 16, cats


def test_knocking_the_cup_over_fails_every_cup_spec(cup_env, run_mode):
    specs = shipped_specs("cup")
    assert {s.split for s in specs} == {"training", "novel"}
    for seed in range(8):
        seg = run_mode(cup_env, seed, ["knock"])[0]
        assert not any(s.succeeded(seg.outcome) for s in specs), seg.outcome


def test_sloppy_approaches_sometimes_tip_the_cup_without_the_knock_mode(cup_env, run_mode):
    # at the base policy's own noise: a low pre-grasp or a diagonal descent pushes the mug over
    cats = Counter(run_mode(cup_env, seed, ["handle"])[0].category for seed in range(40))
    assert cats["knocked_over"] >= 1, cats
    assert cats["handle_lift"] >= 32, cats


@pytest.mark.parametrize("pick", ["handle", "tines"])
def test_fork_pick_mode_reaches_its_intended_outcome(fork_env, run_mode, pick):
    intended = fork_env.task.intended["pick"][pick]
    cats = Counter(run_mode(fork_env, seed, [pick, "low"])[0].category for seed in SEEDS)
    assert sum(cats[c] for c in intended) >= 16, cats


def test_fork_low_release_lands_in_the_bowl_and_high_release_sometimes_bounces_out(fork_env, run_mode):
    low = Counter(run_mode(fork_env, seed, ["tines", "low"])[1].category for seed in SEEDS)
    high = Counter(run_mode(fork_env, seed, ["tines", "high"])[1].category for seed in SEEDS)
    assert low["placed_in_bowl"] >= 16, low
    assert high["dropped_into_bowl"] + high["bounced_out"] >= 16, high
    assert high["bounced_out"] >= 2, high  # the failure the place choice must avoid
    assert high["bounced_out"] > low["missed_bowl"], (low, high)
