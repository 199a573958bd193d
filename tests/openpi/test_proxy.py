"""`forewarn openpi-proxy` between openpi's real robot side (openpi-client 0.1.2: WebsocketClientPolicy,
ActionChunkBroker) and a real openpi-server 0.1.0 upstream, steering with a tiny bundle in process."""

from __future__ import annotations

import json
import time

import httpx
import numpy as np
import pytest
import websockets
from openpi_client.action_chunk_broker import ActionChunkBroker
from openpi_client.websocket_client_policy import WebsocketClientPolicy

from bench.openpi_harness import SimPolicyProcess
from sim.openpi_policy import SimPolicy
from sim.openpi_robot import run_trials
from tests.openpi.policies import Chunks, Recording, libero_observation


def robot(server, **kw) -> WebsocketClientPolicy:
    return WebsocketClientPolicy(server.url, **kw)


def test_unmodified_openpi_robot_drives_the_cup_world_with_the_chosen_upstream_chunk(servers, target):
    upstream_policy = Recording(SimPolicy("cup"))
    upstream = servers.upstream(upstream_policy, {"policy": "sim-cup-base", "action_horizon": 64})
    proxy = servers.proxy([upstream.url], target, samples=6, k=3)
    steps = []
    result = run_trials(proxy.url, "cup_serve", trials=1, on_answer=steps.append)

    assert result["metadata"]["policy"] == "sim-cup-base" and result["metadata"]["action_horizon"] == 64
    assert result["metadata"]["forewarn"]["bundle"] == target.expects.bundle_id
    assert len(steps) == 64 and all(s["actions"].shape == (8,) for s in steps)  # sliced by the broker
    assert len(upstream_policy.answers) == 6  # N chunks for the one decision, asked in order on one connection
    entry = steps[0]["forewarn"]
    assert entry["fallback"] is False and entry["reason"] == "" and 0 <= entry["chosen"] < 6
    assert len(entry["narrations"]) == len(entry["p_success"]) == len(entry["members"]) <= 3
    assert all(isinstance(n, str) for n in entry["narrations"]) and sum(entry["members"]) == 6
    assert entry["task"].startswith("Please grasp a cup")
    chosen = upstream_policy.answers[entry["chosen"]]
    np.testing.assert_array_equal(np.stack([s["actions"] for s in steps]), chosen["actions"])
    assert steps[0]["sim/mode"] == chosen["sim/mode"] == result["records"][0]["phases"][0]["mode"]
    timing = steps[0]["server_timing"]
    assert {"upstream_ms", "steer_ms", "proxy_ms", "infer_ms", "upstream_infer_ms"} <= set(timing)
    assert timing["infer_ms"] >= timing["upstream_ms"] + timing["steer_ms"] and timing["proxy_ms"] >= 0


def test_healthz_is_open_and_a_wrong_or_missing_api_key_is_refused(servers, target, rng):
    upstream = servers.upstream(Chunks())
    proxy = servers.proxy([upstream.url], target, api_key="s3cret")
    assert httpx.get(f"http://127.0.0.1:{proxy.port}/healthz").status_code == 200
    for key in ("wrong", None):
        with pytest.raises(websockets.InvalidStatus) as e:
            robot(proxy, api_key=key)
        assert e.value.response.status_code == 401
    policy = robot(proxy, api_key="s3cret")  # openpi's own header: Authorization: Api-Key <key>
    assert policy.get_server_metadata()["policy"] == "test"
    assert policy.infer(libero_observation(rng))["actions"].shape == (64, 8)


def test_unknown_observation_keys_get_an_error_frame_naming_them_before_the_upstream_is_asked(servers, target, rng):
    upstream_policy = Recording(Chunks())
    proxy = servers.proxy([servers.upstream(upstream_policy).url], target)
    policy = robot(proxy)
    obs = {"image": rng.integers(0, 256, (64, 64, 3), dtype=np.uint8), "state": np.zeros(8, np.float32)}
    with pytest.raises(RuntimeError) as e:
        policy.infer(obs)
    assert "'observation/image'" in str(e.value) and "['image', 'state']" in str(e.value)
    assert "--keymap" in str(e.value) and upstream_policy.answers == []
    with pytest.raises(websockets.ConnectionClosedError) as closed:  # then closed with 1011, as openpi does
        policy.infer(obs)
    assert closed.value.rcvd.code == 1011


def test_a_chunk_of_the_wrong_length_is_refused_at_the_first_infer(servers, target, rng):
    proxy = servers.proxy([servers.upstream(Chunks(horizon=50)).url], target)
    with pytest.raises(RuntimeError) as e:
        robot(proxy).infer(libero_observation(rng))
    assert "[50, 8]" in str(e.value) and "[64, 8]" in str(e.value) and "forewarn bundle build" in str(e.value)


def test_an_upstream_error_passes_through_as_openpi_sends_it(servers, target, rng):
    proxy = servers.proxy([servers.upstream(Chunks(error="camera unplugged")).url], target)
    policy = robot(proxy)
    with pytest.raises(RuntimeError) as e:
        policy.infer(libero_observation(rng))
    assert "Traceback (most recent call last)" in str(e.value) and "ValueError: camera unplugged" in str(e.value)
    with pytest.raises(websockets.ConnectionClosedError) as closed:
        policy.infer(libero_observation(rng))
    assert closed.value.rcvd.code == 1011


def test_upstream_killed_mid_episode_gives_an_error_frame_not_a_hang_and_the_proxy_recovers(servers, target):
    upstream = SimPolicyProcess("cup").start()
    try:
        proxy = servers.proxy([upstream.url], target, samples=4, k=2, timeout_s=5.0)
        from sim.env import TabletopEnv
        from sim.openpi_policy import robot_observation

        env = TabletopEnv("cup")
        env.reset(0)
        broker = ActionChunkBroker(robot(proxy), action_horizon=16)  # replans every 16 steps
        for _ in range(16):
            env.step(broker.infer(robot_observation(env, "grasp", "serve the cup"))["actions"])
        upstream.kill()
        t0 = time.monotonic()
        with pytest.raises(RuntimeError) as e:
            broker.infer(robot_observation(env, "grasp", "serve the cup"))
        assert time.monotonic() - t0 < 10 and "no openpi policy server answers" in str(e.value)
        assert httpx.get(f"http://127.0.0.1:{proxy.port}/healthz").status_code == 200
        with pytest.raises(websockets.InvalidStatus) as refused:  # a robot connecting now: 503, not a hang
            robot(proxy)
        assert refused.value.response.status_code == 503
        upstream.start()  # back on the same port: a new robot connection is served again
        answer = robot(proxy).infer(robot_observation(env, "grasp", "serve the cup"))
        assert answer["actions"].shape == (64, 8) and answer["forewarn"]["fallback"] is False, answer["forewarn"]
        env.close()
    finally:
        upstream.kill()


def test_a_steering_deadline_answers_the_upstreams_first_chunk_flagged(servers, target, rng):
    upstream_policy = Recording(Chunks())
    proxy = servers.proxy([servers.upstream(upstream_policy).url], target, deadline_ms=1.0)
    answer = robot(proxy).infer(libero_observation(rng))
    entry = answer["forewarn"]
    assert entry["fallback"] is True and "deadline of 1 ms" in entry["reason"] and entry["chosen"] == 0
    np.testing.assert_array_equal(answer["actions"], upstream_policy.answers[0]["actions"])
    assert answer["state_hint"] == upstream_policy.answers[0]["state_hint"]  # the whole upstream answer


def test_refuse_mode_answers_a_steering_deadline_with_an_error_frame(servers, target, rng):
    proxy = servers.proxy([servers.upstream(Chunks()).url], target, deadline_ms=1.0, on_failure="refuse")
    with pytest.raises(RuntimeError) as e:
        robot(proxy).infer(libero_observation(rng))
    assert "deadline of 1 ms" in str(e.value) and "--on-failure refuse" in str(e.value)


def test_an_abstention_answers_the_upstreams_first_chunk_flagged(servers, tiny_dir, rng):
    from service.openpi.steering import InProcess

    strict = InProcess(str(tiny_dir), threshold=1.0)  # no candidate reaches it
    try:
        upstream_policy = Recording(Chunks())
        proxy = servers.proxy([servers.upstream(upstream_policy).url], strict)
        answer = robot(proxy).infer(libero_observation(rng))
        entry = answer["forewarn"]
        assert entry["abstain"] is True and entry["fallback"] is True and "abstained" in entry["reason"]
        assert entry["chosen"] == 0 and len(entry["narrations"]) == 3  # the narrations still come along
        np.testing.assert_array_equal(answer["actions"], upstream_policy.answers[0]["actions"])
    finally:
        strict.close()


def test_chw_float_images_and_a_default_task_are_mapped_from_a_key_map_file(servers, target, rng, tmp_path):
    """ALOHA-style CHW float images in nested maps, resized to the bundle's size; no prompt: --task."""
    path = tmp_path / "keymap.json"
    path.write_text(json.dumps({"cameras": [{"key": ["images", "cam_high"], "layout": "CHW"},
                                            {"key": ["images", "cam_wrist"], "layout": "CHW"}],
                                "proprio": ["state"]}))
    proxy = servers.proxy([servers.upstream(Chunks()).url], target, keymap=str(path), task="serve the cup")
    obs = {"images": {"cam_high": rng.uniform(0, 1, (3, 96, 128)).astype(np.float32),
                      "cam_wrist": rng.uniform(0, 1, (3, 48, 48)).astype(np.float32)},
           "state": rng.uniform(-1, 1, 8).astype(np.float32)}
    answer = robot(proxy).infer(obs)
    assert answer["forewarn"]["task"] == "serve the cup" and answer["forewarn"]["fallback"] is False


def test_each_robot_connection_carries_its_own_steering_episode(servers, target, rng):
    """Every executed chunk joins the connection's episode; a new connection (openpi's reset() sends
    nothing over the wire) starts a new one, and so does a new prompt."""
    proxy = servers.proxy([servers.upstream(Chunks()).url], target, samples=4, k=2)
    policy = robot(proxy)
    steps = [policy.infer(libero_observation(rng))["forewarn"]["episode_steps"] for _ in range(3)]
    assert steps == [1, 2, 3]
    assert robot(proxy).infer(libero_observation(rng))["forewarn"]["episode_steps"] == 1
    other = libero_observation(rng, prompt="pick up the cup by its rim")
    assert policy.infer(other)["forewarn"]["episode_steps"] == 1
