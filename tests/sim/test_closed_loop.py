"""Closed-loop evaluation: the base policy's samples are multimodal, the oracle chooser beats the base
policy, snapshots restore exactly, and `forewarn sim evaluate|render` write their results."""

import json
from collections import Counter

import numpy as np
import pytest

from cli.main import main as forewarn
from sim.closed_loop import BaseChooser, OracleChooser, evaluate, wilson_interval
from sim.policy import BasePolicy, parse_weights
from sim.spec import load_spec


def test_hundred_samples_from_one_state_cover_every_mode_with_varied_plans(cup_env):
    cup_env.reset(5)
    plans, modes = BasePolicy(cup_env.task).sample(cup_env, "grasp", 100, np.random.default_rng(0))
    assert plans.shape == (100, 64, 8) and plans.dtype == np.float32
    counts = Counter(modes)
    assert set(counts) == {"handle", "rim", "knock"} and counts["rim"] > counts["handle"]
    handle = plans[[i for i, m in enumerate(modes) if m == "handle"]]
    assert np.std(handle[:, 30, :3], axis=0).max() > 0.003  # per-sample noise, not copies
    np.testing.assert_array_equal(plans[:, 0, :3].round(2), np.repeat(plans[:1, 0, :3].round(2), 100, 0))


def test_mode_weights_parse_and_refuse_bad_input(cup_env):
    w = parse_weights("handle=1,rim=3", cup_env.task)
    assert w["grasp"] == {"handle": 1.0, "rim": 3.0, "knock": 0.0}
    for bad, msg in [("lid=1", "MODE=WEIGHT"), ("handle=x", "not a number"), ("handle=-1", ">= 0"),
                     ("handle=0,rim=0", "sum to zero")]:
        with pytest.raises(ValueError, match=msg):
            parse_weights(bad, cup_env.task)


def test_snapshot_restore_replays_a_plan_exactly(fork_env):
    fork_env.reset(4)
    rng = np.random.default_rng(1)
    fork_env.execute(fork_env.task.plan(fork_env, "pick", "handle", rng, 1.0), "pick")
    plan = fork_env.task.plan(fork_env, "place", "high", rng, 1.0)
    snap = fork_env.snapshot()
    first = fork_env.execute(plan, "place")
    qpos = fork_env.data.qpos.copy()
    fork_env.restore(snap)
    second = fork_env.execute(plan, "place")
    assert first.outcome == second.outcome
    np.testing.assert_array_equal(qpos, fork_env.data.qpos)


def test_oracle_beats_the_base_policy_on_the_training_description(cup_env):
    spec = load_spec("cup_serve")
    base = evaluate("cup", spec, BaseChooser(), trials=8, seed=1, env=cup_env, progress=False)
    oracle = evaluate("cup", spec, OracleChooser(), trials=8, seed=1, env=cup_env, progress=False)
    assert oracle["successes"] >= 7 and oracle["successes"] > base["successes"] + 2, (base, oracle)
    assert all(r["phases"][0]["mode"] == "handle" for r in oracle["records"] if r["success"])


def test_oracle_steers_both_fork_phases(fork_env):
    spec = load_spec("fork_contact")
    result = evaluate("fork", spec, OracleChooser(), trials=3, seed=2, env=fork_env, samples=30, progress=False)
    assert result["successes"] == 3
    for record in result["records"]:
        pick, place = record["phases"]
        assert pick["mode"] == "tines" and pick["verdict"] is None  # undecided until the place
        assert place["verdict"] is True and place["outcome"]["fork_location"] == "in_bowl"


def test_wilson_interval():
    lo, hi = wilson_interval(10, 20)
    assert lo == pytest.approx(0.2993, abs=1e-3) and hi == pytest.approx(0.7007, abs=1e-3)
    assert wilson_interval(0, 20)[0] == 0.0 and wilson_interval(20, 20)[1] == 1.0


def test_cli_evaluate_prints_rate_with_interval_and_writes_json(tmp_path, capsys):
    out = tmp_path / "eval.json"
    code = forewarn(["sim", "evaluate", "--task", "cup", "--spec", "cup_oily_handle", "--steer", "base",
                     "--trials", "3", "--samples", "10", "--seed", "0", "--out", str(out), "--quiet"])
    assert code == 0
    printed = capsys.readouterr().out
    result = json.loads(out.read_text())
    assert result["trials"] == 3 and len(result["records"]) == 3 and result["spec"]["split"] == "novel"
    assert f"{result['successes']}/3" in printed and "95% Wilson CI" in printed


def test_cli_refuses_a_spec_of_another_task_and_unknown_steering(capsys):
    assert forewarn(["sim", "evaluate", "--task", "cup", "--spec", "fork_contact", "--trials", "1"]) == 2
    assert "is a 'fork' spec" in capsys.readouterr().err
    assert forewarn(["sim", "evaluate", "--task", "cup", "--steer", "ftp://x", "--trials", "1"]) == 2
    assert "expected base, oracle" in capsys.readouterr().err


def test_cli_render_writes_a_png_strip_of_both_cameras(tmp_path, capsys):
    import matplotlib.image

    out = tmp_path / "ep.png"
    assert forewarn(["sim", "render", "--task", "cup", "--modes", "rim", "--frames", "4", "--scale", "2",
                     "--out", str(out)]) == 0
    assert "rim" in capsys.readouterr().out
    img = matplotlib.image.imread(out)
    assert img.shape[:2] == (2 * 128 + 2, 4 * 128 + 3 * 2)  # 2 cameras x 4 frames, 2 px gaps


def test_the_failure_monitor_judges_the_behaviour_so_far_of_each_episode():
    from bench.paper_tables import so_far

    # a good place after a bad pick stays a failure; another episode starts afresh
    verdict = so_far([0.2, 0.9, 0.8, 0.7, 0.95], ["a", "a", "b", "b", "c"]).tolist()
    assert verdict == pytest.approx([0.2, 0.2, 0.8, 0.7, 0.95])
