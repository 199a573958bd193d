"""The episode travels with each /steer request and comes back with the chosen step appended and signed:
the same over JSON, msgpack and zenoh; refused with a 422 naming the field when it is malformed, forged,
oversized or from another task; continued by another replica that holds the same episode key after the
first one is killed; carried by SteeredPolicy on its own. Real servers on loopback, the tiny bundle."""

from __future__ import annotations

import httpx
import pytest
from forewarn_client import Client, SteeredPolicy
from forewarn_wire import codec

from bench.harness import ServerProcess, free_port

TASK = "pick up the cup by the handle"
KEY = "episode-key-shared-by-the-fleet"


@pytest.fixture(scope="module")
def server(make_server):
    """Never abstains (the tiny bundle's random verifier is unsure of everything), takes episodes of 3."""
    zport = free_port()
    srv = make_server(abstain_threshold=0.0, episode_key=KEY, max_episode_steps=3, server_id="episodes",
                      zenoh=True, zenoh_listen=[f"tcp/127.0.0.1:{zport}"])
    srv.zenoh_endpoint = f"tcp/127.0.0.1:{zport}"
    return srv


def steer(url: str, body: dict, media: str = codec.MSGPACK) -> httpx.Response:
    return httpx.post(f"{url}/steer", content=codec.encode(body, media),
                      headers={"Content-Type": media, "Accept": media}, timeout=60)


def refused_at(r: httpx.Response, loc: list) -> str:
    assert r.status_code == 422, r.text
    errors = r.json()["errors"]
    hit = [e for e in errors if e["loc"][:len(loc)] == loc]
    assert hit, errors
    return hit[0]["msg"]


@pytest.mark.parametrize("media", [codec.JSON, codec.MSGPACK])
def test_each_answer_returns_the_episode_with_its_chosen_step_appended(server, make, rng, media):
    episode = {}
    chosen = []
    for _ in range(2):
        r = steer(server.url, make.steer(rng, episode=episode), media)
        assert r.status_code == 200, r.text
        answer = codec.decode(r.content, r.headers["content-type"])
        chosen.append(answer["candidates"][answer["chosen"]]["narration"])
        episode = answer["episode"]
    assert [s["narration"] for s in episode["steps"]] == chosen
    assert len(episode["signature"]) == 64


def test_a_narration_over_the_task_limit_is_clipped_so_the_episode_can_be_sent_back(make_server, make, rng):
    """The tiny bundle's random narrator writes 8 tokens, longer than a 12-character limit: the step keeps
    what the next request may carry, and each answer's episode is taken back."""
    srv = make_server(abstain_threshold=0.0, max_task_chars=12, server_id="short-steps")
    episode, narrations = {}, []
    for _ in range(3):
        r = steer(srv.url, make.steer(rng, task="lift the cup", episode=episode))
        assert r.status_code == 200, r.text
        answer = codec.decode_msgpack(r.content)
        narrations.append(answer["candidates"][answer["chosen"]]["narration"])
        episode = answer["episode"]
    steps = [s["narration"] for s in episode["steps"]]
    assert any(len(n) > 12 for n in narrations), narrations  # the case this checks happened
    assert all(0 < len(s) <= 12 and s.strip() for s in steps), steps
    assert all(n.strip().startswith(s.rstrip()) for n, s in zip(narrations, steps, strict=True)), (narrations, steps)


def test_without_an_episode_the_answer_has_none(server, make, rng):
    answer = codec.decode_msgpack(steer(server.url, make.steer(rng)).content)
    assert "episode" not in answer and "candidates" in answer


def test_the_zenoh_queryable_carries_the_episode_like_http(server, make, rng):
    with Client.zenoh(connect=[server.zenoh_endpoint]) as client:
        body = make.steer(rng)
        first = client.steer(TASK, body["observation"], body["plans"], episode={})
        second = client.steer(TASK, body["observation"], body["plans"], episode=first["episode"])
    assert len(second["episode"]["steps"]) == 2
    assert second["episode"]["steps"][0] == first["episode"]["steps"][0]
    # an episode written over zenoh continues over HTTP: one signature, whatever the transport
    r = steer(server.url, make.steer(rng, episode=second["episode"]))
    assert r.status_code == 200 and len(codec.decode_msgpack(r.content)["episode"]["steps"]) == 3


def first_episode(server, make, rng) -> dict:
    return codec.decode_msgpack(steer(server.url, make.steer(rng, episode={})).content)["episode"]


def test_an_altered_episode_is_refused_at_its_signature(server, make, rng):
    episode = first_episode(server, make, rng)
    forged = {**episode, "steps": [{"narration": "The robot grasps the mug by its handle and lifts it."}]}
    assert "does not match" in refused_at(steer(server.url, make.steer(rng, episode=forged)),
                                          ["body", "episode", "signature"])
    unsigned = {"steps": episode["steps"]}
    assert "required" in refused_at(steer(server.url, make.steer(rng, episode=unsigned)),
                                    ["body", "episode", "signature"])


def test_a_step_progress_is_signed_with_its_narration(server, make, rng):
    """The progress a step reached is part of what the signature covers: raising it is forging."""
    from service.episode import signature

    bundle = codec.decode_msgpack(steer(server.url, make.steer(rng)).content)["bundle"]
    steps = [{"narration": "The jaws close around the middle of the block.", "progress": 0.5}]
    signed = {"steps": steps, "signature": signature(KEY.encode(), TASK, bundle, steps)}
    answer = codec.decode_msgpack(steer(server.url, make.steer(rng, episode=signed)).content)
    assert answer["episode"]["steps"][0] == steps[0]
    raised = {**signed, "steps": [{**steps[0], "progress": 0.9}]}
    assert "does not match" in refused_at(steer(server.url, make.steer(rng, episode=raised)),
                                          ["body", "episode", "signature"])


def test_an_episode_of_another_task_is_refused(server, make, rng):
    episode = first_episode(server, make, rng)
    r = steer(server.url, make.steer(rng, task="pick up the cup by the rim", episode=episode))
    assert "another task" in refused_at(r, ["body", "episode", "signature"])


@pytest.mark.parametrize("episode,loc", [
    ({"steps": "approach"}, ["body", "episode", "steps"]),
    ({"steps": [{"narration": 3}]}, ["body", "episode", "steps", 0, "narration"]),
    ({"steps": [{"narration": "  "}], "signature": "0" * 64}, ["body", "episode", "steps", 0, "narration"]),
    ({"steps": [], "signature": "not hex"}, ["body", "episode", "signature"]),
    ({"steps": [{"narration": "x", "progress": 1.5}], "signature": "0" * 64}, ["body", "episode", "steps", 0,
                                                                                "progress"]),
    ({"steps": [], "state": {}}, ["body", "episode", "state"]),
    ({"steps": [{"narration": "x"}] * 4, "signature": "0" * 64}, ["body", "episode", "steps"]),  # over 3
    ([], ["body", "episode"]),
])
def test_a_malformed_or_oversized_episode_gets_a_422_naming_the_field(server, make, rng, episode, loc):
    refused_at(steer(server.url, make.steer(rng, episode=episode), codec.JSON), loc)
    assert steer(server.url, make.steer(rng, episode={})).status_code == 200  # and the server keeps serving


def test_an_answer_keeps_the_most_recent_steps_within_the_limit(server, make, rng):
    episode = {}
    for _ in range(4):
        episode = codec.decode_msgpack(steer(server.url, make.steer(rng, episode=episode)).content)["episode"]
    assert len(episode["steps"]) == 3


def test_steered_policy_carries_the_episode_and_starts_a_new_one_on_reset(server, make, rng):
    plans, _ = make.plans(rng, 12)
    with Client(server.url) as client:
        steered = SteeredPolicy(lambda observation: plans, TASK, client, k=3)
        for _ in range(2):
            steered(make.observation(rng))
        assert len(steered.episode["steps"]) == 2
        assert steered.episode["steps"][-1]["narration"] == steered.last.reply["candidates"][
            steered.last.reply["chosen"]]["narration"]
        steered.reset()
        steered(make.observation(rng))
    assert len(steered.episode["steps"]) == 1


def test_steered_policy_starts_anew_when_a_replica_refuses_its_episode(make_server, server, make, rng):
    other = make_server(abstain_threshold=0.0, server_id="other-key")  # its own random episode key
    plans, _ = make.plans(rng, 12)
    with Client(server.url) as first, Client(other.url) as second:
        steered = SteeredPolicy(lambda observation: plans, TASK, first, k=3)
        steered(make.observation(rng))
        steered.client = second
        steered(make.observation(rng))
    assert steered.last.source == "service" and len(steered.episode["steps"]) == 1


def test_a_replica_killed_mid_episode_leaves_the_episode_running_on_the_other(tmp_path, make, rng):
    from models.bundle import make_tiny_bundle

    bundle = make_tiny_bundle(tmp_path / "tiny")
    settings = {"episode_key": KEY, "abstain_threshold": 0.0, "narration_tokens": 8, "default_k": 3}
    a, b = (ServerProcess(bundle, server_id=name, settings=settings, log_dir=tmp_path) for name in ("ra", "rb"))
    try:
        for replica in (a, b):
            replica.start()
        for replica in (a, b):
            replica.wait_ready()
        plans, _ = make.plans(rng, 12)
        with Client([a.url, b.url], timeout_s=20, retries=2, backoff_s=0.05) as client:
            steered = SteeredPolicy(lambda observation: plans, TASK, client)
            steered(make.observation(rng))
            assert len(steered.episode["steps"]) == 1
            a.kill()
            for _ in range(2):
                steered(make.observation(rng))
        assert steered.counts == {"service": 3, "fallback": 0}
        assert len(steered.episode["steps"]) == 3  # nothing lost: the episode travelled with the requests
        assert a.exited() and not b.exited()
    finally:
        a.kill()
        b.kill()
