"""SteeredPolicy against real servers on loopback: the service's choice over HTTP and zenoh, and the
policy's own plan (logged) when the port is dead or the service abstains."""

from __future__ import annotations

import logging

import numpy as np
import pytest
from forewarn_client import Client, SteeredPolicy

from bench.harness import free_port

TASK = "pick up the cup by the handle"


@pytest.fixture
def policy(make, rng):
    """A policy that samples 12 multimodal plans; it records how often it was asked."""
    plans, _ = make.plans(rng, 12)

    def sample(observation):
        sample.calls += 1
        return plans

    sample.calls, sample.plans = 0, plans
    return sample


@pytest.fixture(scope="module")
def server(make_server):
    """A server that never abstains (the tiny bundle's random verifier is unsure of everything)."""
    zport = free_port()
    srv = make_server(abstain_threshold=0.0, zenoh=True, zenoh_listen=[f"tcp/127.0.0.1:{zport}"],
                      server_id="steered")
    srv.zenoh_endpoint = f"tcp/127.0.0.1:{zport}"
    return srv


@pytest.mark.parametrize("transport", ["http", "zenoh"])
def test_a_live_service_chooses_one_of_the_policys_plans(server, policy, make, rng, transport):
    client = Client(server.url) if transport == "http" else Client.zenoh(connect=[server.zenoh_endpoint])
    with client:
        steered = SteeredPolicy(policy, TASK, client, k=3)
        plan = steered(make.observation(rng))
    assert steered.last.source == "service" and steered.counts == {"service": 1, "fallback": 0}
    assert plan.shape == (64, 8) and policy.calls == 1
    np.testing.assert_array_equal(plan, steered.last.reply["plan"])
    assert any(np.array_equal(plan, p) for p in policy.plans)  # a cluster's medoid: one of the samples


def test_a_dead_service_falls_back_to_the_policys_plan_and_logs_it(policy, make, rng, caplog):
    with Client(f"http://127.0.0.1:{free_port()}", timeout_s=2, retries=1, backoff_s=0.01) as client:
        steered = SteeredPolicy(policy, TASK, client)
        with caplog.at_level(logging.WARNING, logger="forewarn_client.steered"):
            plan = steered(make.observation(rng))
    np.testing.assert_array_equal(plan, policy.plans[0])
    assert steered.last.source == "fallback" and steered.last.reason.startswith("service unavailable")
    assert steered.counts == {"service": 0, "fallback": 1}
    assert any("steering fallback" in r.getMessage() and "unavailable" in r.getMessage() for r in caplog.records)


def test_an_abstaining_service_falls_back_to_the_given_choice(strict_server, policy, make, rng, caplog):
    """strict_server's abstain threshold is above any score: it always abstains."""
    with Client(strict_server.url, api_key="s3cret") as client:
        steered = SteeredPolicy(policy, TASK, client, fallback=lambda plans, obs: plans[-1])
        with caplog.at_level(logging.WARNING, logger="forewarn_client.steered"):
            plan = steered(make.observation(rng))
    np.testing.assert_array_equal(plan, policy.plans[-1])
    assert steered.last.source == "fallback" and "abstained" in steered.last.reason
    assert steered.last.reply["abstain"] is True
    assert any("abstained" in r.getMessage() for r in caplog.records)


def test_a_policy_that_returns_one_plan_is_refused(server, make, rng):
    with Client(server.url) as client:
        steered = SteeredPolicy(lambda obs: np.zeros((64, 8)), TASK, client)
        with pytest.raises(ValueError, match=r"expected plans \[N, T, A\], got shape \[64, 8\]"):
            steered(make.observation(rng))


def test_square_crops_the_centre_and_averages_the_pixels_each_output_pixel_covers():
    from forewarn_client.steered import square

    img = np.arange(4 * 6 * 3, dtype=np.uint8).reshape(4, 6, 3) * 2
    centre = img[:, 1:5].astype(float)
    expected = centre.reshape(2, 2, 2, 2, 3).mean((1, 3))  # 2x2 blocks of the 4x4 centre
    np.testing.assert_array_equal(square(img, 2), np.rint(expected).astype(np.uint8))
    assert square(img, 8).shape == (8, 8, 3) and square(img, 8).dtype == np.uint8


def test_camera_frames_of_another_size_are_squared_before_they_are_sent(server, policy, make, rng):
    obs = make.observation(rng)
    big = {**obs, "images": {c: rng.integers(0, 256, (96, 128, 3), dtype=np.uint8) for c in obs["images"]}}
    with Client(server.url, retries=0) as client:
        refused = SteeredPolicy(policy, TASK, client)
        refused(big)
        steered = SteeredPolicy(policy, TASK, client, image_size=64)
        steered(big)
    assert refused.last.source == "fallback" and "422" in refused.last.reason  # the service names the shape
    assert steered.last.source == "service"
