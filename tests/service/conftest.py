"""Real servers on loopback for the service tests: one tiny bundle (random weights, real tokenizer)
loaded once, uvicorn in a thread per app, zenoh sessions with multicast scouting off and explicit
tcp/127.0.0.1 endpoints on free ports."""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch

from bench.harness import ThreadServer, free_port

os.environ.setdefault("HF_HUB_OFFLINE", "1")


@pytest.fixture(scope="session")
def bundle(tmp_path_factory):
    from models.bundle import Bundle, make_tiny_bundle

    torch.set_num_threads(1)
    path = make_tiny_bundle(tmp_path_factory.mktemp("bundle") / "tiny")
    return Bundle.load(path, device="cpu")


def service_settings(**overrides):
    from service.settings import Settings

    base = dict(zenoh=False, max_plans=64, max_k=8, max_task_chars=300, max_body_bytes=2_000_000, default_k=4,
                narration_tokens=8, torch_threads=1, batch_window_ms=40, max_batch=8, server_id="replica-a",
                zenoh_multicast_scouting=False, stats_interval_s=0.2)
    return Settings(**{**base, **overrides})


@pytest.fixture(scope="session")
def serve_app():
    """serve_app(app, probe="/readyz") -> a started ThreadServer; all are stopped at session end."""
    started = []

    def start(app, probe: str = "/readyz") -> ThreadServer:
        server = ThreadServer(app).start(probe=probe)
        started.append(server)
        return server

    yield start
    for server in started:
        server.stop()


@pytest.fixture(scope="session")
def make_server(bundle, serve_app):
    """Start an app over the shared bundle with test settings (+ overrides)."""
    from service.server import create_server

    return lambda **overrides: serve_app(create_server(service_settings(**overrides), bundle=bundle))


@pytest.fixture(scope="session")
def server(make_server):
    """The main server: zenoh on a loopback port, a 40 ms batch window, small limits."""
    zport = free_port()
    srv = make_server(zenoh=True, zenoh_listen=[f"tcp/127.0.0.1:{zport}"])
    srv.zenoh_endpoint = f"tcp/127.0.0.1:{zport}"
    return srv


@pytest.fixture(scope="session")
def strict_server(make_server):
    """API key, a queue of one, no batching, and an abstain threshold nothing reaches."""
    zport = free_port()
    srv = make_server(api_key="s3cret", queue_size=1, max_batch=1, batch_window_ms=0, abstain_threshold=1.0,
                      server_id="strict", zenoh=True, zenoh_listen=[f"tcp/127.0.0.1:{zport}"])
    srv.zenoh_endpoint = f"tcp/127.0.0.1:{zport}"
    return srv


@pytest.fixture(name="free_port")
def free_port_fixture():
    return free_port


@pytest.fixture
def rng():
    return np.random.default_rng(0)


def observation(rng, cameras=("front", "wrist"), size=64, proprio=8) -> dict:
    return {"images": {c: rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for c in cameras},
            "proprio": rng.uniform(-0.5, 0.5, proprio).astype(np.float32)}


def multimodal_plans(rng, n=24, modes=3, t=64, a=8, noise=0.02) -> tuple[np.ndarray, np.ndarray]:
    """n plans from `modes` distinct smooth trajectories (+ noise, small time shifts) -> (plans, mode labels)."""
    centres = rng.uniform(-0.6, 0.6, (modes, a))
    time_axis = np.linspace(0, 1, t)
    labels = np.arange(n) % modes
    plans = []
    for m in labels:
        shift = np.clip(time_axis + rng.uniform(-0.05, 0.05), 0, 1)[:, None]
        plans.append(shift * centres[m] + 0.1 * np.sin((m + 1) * np.pi * shift) + rng.normal(0, noise, (t, a)))
    return np.asarray(plans, dtype=np.float32), labels


def steer_body(rng, n=12, task="pick up the cup by the handle", **extra) -> dict:
    plans, _ = multimodal_plans(rng, n)
    return {"task": task, "observation": observation(rng), "plans": plans, **extra}


@pytest.fixture
def make():
    """Request builders: make.observation(rng), make.plans(rng, n), make.steer(rng, n, ...)."""

    class Make:
        pass

    m = Make()
    m.observation, m.plans, m.steer = observation, multimodal_plans, steer_body
    return m
