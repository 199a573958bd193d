"""Reliability and security tests run against real `forewarn serve` processes on loopback (so that a
replica can be killed, restarted on its ports and have its memory read), over one tiny random bundle.

Servers: `server` (API key, zenoh on a loopback port, a small queue and 2 s read timeout) for the
fuzzing, corpus, load and security tests; `fleet` (two zenoh replicas, and one server whose zenoh
router is unreachable) for the fault tests; `pair` (two zenoh replicas connected to each other) for
the stall tests; `small_server` (16 x 16 pixel images, small limits) for schemathesis, whose generator
cannot build 64 x 64 x 3 images in useful time. All that a session needs start together (`launched`)."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import pytest

from bench.harness import ServerProcess, free_port, wait_ready
from bench.load import request_bodies

REPO = Path(__file__).resolve().parents[2]
os.environ.setdefault("HF_HUB_OFFLINE", "1")

API_KEY = "rel-key-0123456789"
AUTH = {"Authorization": f"Bearer {API_KEY}"}
# small limits so that the corpus can go over them cheaply; a short read timeout for stalled clients
SERVER_SETTINGS = {"api_key": API_KEY, "max_plans": 32, "max_k": 8, "max_task_chars": 300, "max_narrations": 8,
                   "max_body_bytes": 2_000_000, "default_k": 4, "narration_tokens": 8, "queue_size": 8,
                   "max_batch": 4, "read_timeout_s": 2.0, "stats_interval_s": 0.5}
# schemathesis builds requests up to the limits: a few plans of 64 x 8, short strings
SMALL_SETTINGS = {"max_plans": 4, "max_k": 4, "max_task_chars": 40, "max_narrations": 4, "default_k": 2,
                  "narration_tokens": 4, "queue_size": 16, "max_batch": 4, "max_episode_steps": 4,
                  "episode_key": "st-episode-key"}


def zenoh_session(connect: list[str], extra: dict | None = None):
    """A zenoh peer with multicast scouting off that connects only to `connect`."""
    import zenoh

    cfg = zenoh.Config()
    for key, value in {"mode": "peer", "scouting/multicast/enabled": False, "connect/endpoints": connect,
                       **(extra or {})}.items():
        cfg.insert_json5(key, json.dumps(value))
    return zenoh.open(cfg)


@pytest.fixture(scope="session")
def bundle_dir(tmp_path_factory) -> Path:
    from models.bundle import make_tiny_bundle

    return make_tiny_bundle(tmp_path_factory.mktemp("reliability") / "tiny")


@pytest.fixture(scope="session")
def small_bundle_dir(tmp_path_factory) -> Path:
    """A tiny random bundle with 16 x 16 images: make_tiny_bundle takes no image size, so its preset is
    widened while it runs (the real code, another configuration)."""
    from unittest import mock

    from models.bundle import make_tiny_bundle
    from models.world_model import PRESETS

    with mock.patch.dict(PRESETS["tiny"], image_size=16):
        return make_tiny_bundle(tmp_path_factory.mktemp("reliability-small") / "tiny16", action_horizon=8)


@pytest.fixture(scope="session")
def logs(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("server-logs")


@pytest.fixture(scope="session")
def launched(request, bundle_dir, logs):
    """Every server process that this session's tests use, started at once so that their start-ups
    (imports, bundle load, warm-up) overlap: "rel-main" for `server`; for `fleet`, replicas "rel-a"
    and "rel-b" on zenoh and "rel-lonely" in zenoh client mode towards a router that nobody runs; for
    `pair`, "rel-p1" and "rel-p2", which connects to rel-p1."""
    wanted = {name for item in request.session.items for name in item.fixturenames}
    base = {k: SERVER_SETTINGS[k] for k in ("default_k", "narration_tokens", "max_plans")}
    servers = {}
    if "server" in wanted:
        servers["main"] = ServerProcess(bundle_dir, server_id="rel-main", zenoh=True, settings=SERVER_SETTINGS,
                                        log_dir=logs)
    if "fleet" in wanted:
        servers["a"] = ServerProcess(bundle_dir, server_id="rel-a", zenoh=True, settings=base, log_dir=logs)
        servers["b"] = ServerProcess(bundle_dir, server_id="rel-b", zenoh=True, settings=base, log_dir=logs)
        servers["lonely"] = ServerProcess(bundle_dir, server_id="rel-lonely", zenoh=True, zenoh_mode="client",
                                          zenoh_connect=(f"tcp/127.0.0.1:{free_port()}",), settings=base,
                                          log_dir=logs)
    if "small_server" in wanted:
        small = request.getfixturevalue("small_bundle_dir")
        servers["small"] = ServerProcess(small, server_id="rel-small", settings={**SMALL_SETTINGS, "api_key": API_KEY},
                                         log_dir=logs)
    if "pair" in wanted:
        servers["p1"] = ServerProcess(bundle_dir, server_id="rel-p1", zenoh=True, settings=base, log_dir=logs)
        servers["p2"] = ServerProcess(bundle_dir, server_id="rel-p2", zenoh=True,
                                      zenoh_connect=(servers["p1"].zenoh_endpoint,), settings=base, log_dir=logs)
    try:
        for srv in servers.values():
            srv.start()
        yield servers
    finally:
        for srv in servers.values():
            srv.stop()


@pytest.fixture(scope="session")
def server(launched):
    return launched["main"].wait_ready()


@pytest.fixture(scope="session")
def fleet(launched) -> dict[str, ServerProcess]:
    lonely = launched["lonely"]  # never ready: its zenoh router is missing; /info answers once the model is
    wait_ready(lonely.url, 180, lonely.exited, probe="/info")
    return {"lonely": lonely, **{name: launched[name].wait_ready() for name in ("a", "b")}}


@pytest.fixture(scope="session")
def small_server(launched) -> ServerProcess:
    return launched["small"].wait_ready()


@pytest.fixture(scope="session")
def pair(launched) -> dict[str, ServerProcess]:
    return {name: launched[name].wait_ready() for name in ("p1", "p2")}


@pytest.fixture(scope="session")
def info(server) -> dict:
    import httpx

    return httpx.get(f"{server.url}/info", headers=AUTH, timeout=10).json()


@pytest.fixture(scope="session")
def bodies(info) -> dict[str, dict]:
    """Well-formed request bodies (numpy arrays inside) per model endpoint, shaped by /info."""
    return request_bodies(info)


@pytest.fixture(scope="session")
def zsession(server):
    """A raw zenoh peer connected to the main server, for queries with hand-made payloads."""
    session = zenoh_session([server.zenoh_endpoint])
    end = time.monotonic() + 10
    while not list(session.info.peers_zid()) and time.monotonic() < end:
        time.sleep(0.05)
    yield session
    session.close()


@pytest.fixture(scope="session")
def tls_certs(tmp_path_factory) -> Path:
    """Two throw-away CAs ("ca", "rogue-ca") and certificates for 127.0.0.1/localhost: "router" and
    "robot" signed by ca, "rogue" by rogue-ca; made with the openssl CLI (OpenSSL 3: -CA signs in one step)."""
    import subprocess

    d = tmp_path_factory.mktemp("tls")
    key = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes", "-days", "2"]
    for name, signer in (("ca", None), ("rogue-ca", None), ("router", "ca"), ("robot", "ca"), ("rogue", "rogue-ca")):
        sign = ["-CA", f"{signer}.pem", "-CAkey", f"{signer}.key", "-addext", "basicConstraints=critical,CA:FALSE",
                "-addext", "subjectAltName=DNS:localhost,IP:127.0.0.1"] if signer else []  # a leaf, not a CA
        subprocess.run(["openssl", "req", "-x509", *key, "-keyout", f"{name}.key", "-out", f"{name}.pem",
                        "-subj", f"/CN={name}", *sign], cwd=d, check=True, capture_output=True, timeout=30)
    return d
