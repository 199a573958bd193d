"""The shipped SO-101 bundle steers in context: its verifier reads each step after the episode's steps
(a low carry onto the goal fits "keep it low" after a low carry, not after the block rose; it does not
yet accept one under "lift it high" after a high lift: bench/results/so101.md), and served over HTTP
an episode's answers weigh progress: every
candidate carries the progress its step would reach, the chosen one has the highest choice score, and
the episode keeps the chosen step's progress. Real simulator scenes, the real bundle on loopback."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from forewarn_client import Client

from bench.harness import ServerProcess
from examples.so101.outcomes import DESCRIPTIONS, NARRATIONS, TRAINING_TASK

BUNDLE = Path(__file__).resolve().parents[2] / "bundles" / "so101"
LOW, HIGH = list(DESCRIPTIONS)[1:]


@pytest.fixture(scope="module")
def verifier():
    from models.verifiers.cross_encoder import BUNDLE_DIR, CrossEncoder

    torch.set_num_threads(1)
    return CrossEncoder.load(BUNDLE / BUNDLE_DIR)


def p(verifier, task: str, step: str, history: list[str]) -> float:
    return float(verifier.judge_many([(task, [NARRATIONS[step]])], [[NARRATIONS[h] for h in history]])[0][0])


def test_the_shipped_verifier_reads_the_history(verifier):
    assert verifier.reads_history
    assert p(verifier, HIGH, "place_low", ["approach", "grasp"]) < 0.5
    assert p(verifier, LOW, "place_low", ["grasp", "carry_low"]) >= 0.5
    assert p(verifier, LOW, "place_low", ["grasp", "rising"]) < 0.5


@pytest.fixture(scope="module")
def server():
    srv = ServerProcess(BUNDLE, server_id="so101-context", settings={"episode_key": "so101-test"}).start()
    try:
        srv.wait_ready()
        yield srv
    finally:
        srv.stop()


def test_an_episode_served_weighs_progress_and_keeps_the_chosen_steps(server):
    from examples.so101.env import So101
    from examples.so101.policy import ModePolicy

    env = So101(seed=1000)
    policy = ModePolicy(env, seed=1000)
    try:
        observation = env.reset()
        policy.reset()
        with Client(server.url, timeout_s=120) as client:
            episode: dict = {}
            for _ in range(2):
                answer = client.steer(TRAINING_TASK, observation, policy.sample(16), episode=episode)
                candidates = answer["candidates"]
                assert all(0.0 <= c["progress"] <= 1.0 for c in candidates)
                scores = [c["score"] for c in candidates]
                assert answer["chosen"] == int(np.argmax(scores))
                if answer["abstain"]:
                    assert answer["episode"] == (episode or {"steps": [], "signature": None})
                    break
                chosen = candidates[answer["chosen"]]
                assert answer["episode"]["steps"][-1] == {"narration": chosen["narration"],
                                                          "progress": round(chosen["progress"], 4)}
                episode = answer["episode"]
                plan = np.asarray(answer["plan"], np.float32)
                policy.executed(plan)
                observations, _ = env.execute(plan)
                observation = observations[-1]
    finally:
        env.close()
