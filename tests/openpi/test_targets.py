"""The proxy steering against a running `forewarn serve` app (uvicorn and its zenoh bridge, on
loopback) instead of in process, and `forewarn openpi-proxy` as the command a user runs."""

from __future__ import annotations

import os
import signal
import subprocess
import sys

import pytest
from openpi_client.websocket_client_policy import WebsocketClientPolicy

from bench.harness import REPO, ThreadServer, free_port
from bench.openpi_harness import wait_healthy
from tests.openpi.policies import Chunks, libero_observation


@pytest.fixture(scope="module")
def service(tiny_dir):
    """`forewarn serve`'s app over the tiny bundle: HTTP and zenoh, never abstaining."""
    from models.bundle import Bundle
    from service.server import create_server
    from service.settings import Settings

    zport = free_port()
    settings = Settings(zenoh=True, zenoh_listen=[f"tcp/127.0.0.1:{zport}"], zenoh_multicast_scouting=False,
                        torch_threads=1, abstain_threshold=0.0, server_id="openpi-test", narration_tokens=8)
    server = ThreadServer(create_server(settings, bundle=Bundle.load(tiny_dir, device="cpu"))).start()
    server.zenoh_endpoint = f"tcp/127.0.0.1:{zport}"
    yield server
    server.stop()


@pytest.mark.parametrize("transport", ["http", "zenoh"])
def test_steering_against_a_running_forewarn_serve(service, servers, transport, rng):
    from service.openpi.steering import Remote

    remote = Remote(service.url if transport == "http" else f"zenoh:{service.zenoh_endpoint}", timeout_s=30)
    try:
        assert remote.expects.horizon == 64 and remote.expects.cameras == ("front", "wrist")
        proxy = servers.proxy([servers.upstream(Chunks()).url], remote)
        answer = WebsocketClientPolicy(proxy.url).infer(libero_observation(rng))
        entry = answer["forewarn"]
        assert entry["fallback"] is False and entry["bundle"] == remote.expects.bundle_id
        assert len(entry["narrations"]) == len(entry["p_success"]) <= 3
    finally:
        remote.close()


def test_the_command_serves_an_openpi_robot_and_stops_on_sigterm(tiny_dir, servers, rng):
    upstream = servers.upstream(Chunks(), {"policy": "chunks"})
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "cli.main", "openpi-proxy", "--upstream", upstream.url,
                             "--steer", f"bundle:{tiny_dir}", "--samples", "4", "--k", "2", "--deadline-ms",
                             "60000", "--host", "127.0.0.1", "--port", str(port), "--task", "serve the cup"],
                            cwd=REPO, env={**os.environ, "FOREWARN_API_KEY": "k"}, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    try:
        wait_healthy(f"http://127.0.0.1:{port}", 120, lambda: proc.poll() is not None)
        policy = WebsocketClientPolicy("127.0.0.1", port, api_key="k")
        assert policy.get_server_metadata()["policy"] == "chunks"
        assert policy.get_server_metadata()["forewarn"]["samples"] == 4
        assert policy.infer(libero_observation(rng))["actions"].shape == (64, 8)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(10)


def test_the_command_names_a_bad_key_map_or_an_unreachable_target_and_exits_2(tiny_dir, capsys):
    from cli.main import main as forewarn

    assert forewarn(["openpi-proxy", "--upstream", "ws://127.0.0.1:9", "--steer", f"bundle:{tiny_dir}",
                     "--keymap", "no_such_preset"]) == 2
    assert "neither a preset ['aloha', 'droid', 'libero'] nor a file" in capsys.readouterr().err
    assert forewarn(["openpi-proxy", "--upstream", "ws://127.0.0.1:9", "--steer",
                     f"http://127.0.0.1:{free_port()}", "--upstream-timeout-s", "2"]) == 2
    assert "ConnectError" in capsys.readouterr().err
