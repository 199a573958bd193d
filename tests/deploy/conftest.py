"""Fixtures for the deployment tests: the real service app on a free loopback port (tiny random bundle),
requests to it, and Debian's chromium driven by selenium."""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import httpx
import numpy as np
import pytest

from bench.harness import ThreadServer, free_port

os.environ.setdefault("HF_HUB_OFFLINE", "1")
REPO = Path(__file__).resolve().parents[2]
CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--disable-dev-shm-usage", "--window-size=1440,1900")


class LiveService:
    """uvicorn serving service.app.create_server(settings) on settings.port in a thread; `client` talks to it
    over real HTTP."""

    def __init__(self, settings):
        from service.server import create_server

        self.settings, self.port = settings, settings.port
        self.app = create_server(settings)
        self.server = ThreadServer(self.app, settings.port)
        self.url = self.server.url
        auth = {"Authorization": f"Bearer {settings.api_key.get_secret_value()}"} if settings.api_key else {}
        self.client = httpx.Client(base_url=self.url, timeout=60, headers=auth)
        self.server.start(120)
        self.info = self.client.get("/info").json()

    def steer_body(self, task: str, n: int = 12, k: int = 3, seed: int = 0) -> dict:
        obs, horizon, act = self.info["observation"], self.info["action"]["horizon"], self.info["action"]["dim"]
        rng = np.random.default_rng(seed)
        images = {cam: rng.integers(0, 256, obs["image_shape"], dtype=np.uint8).tolist() for cam in obs["cameras"]}
        plans = rng.uniform(-1, 1, (n, horizon, act)).astype(np.float32)
        return {"task": task, "observation": {"images": images, "proprio": [0.0] * obs["proprio_dim"]},
                "plans": plans.tolist(), "k": k}

    def close(self) -> None:
        self.client.close()
        self.server.stop()


@pytest.fixture(scope="session")
def tiny_bundle():
    import torch

    from models.bundle import make_tiny_bundle

    torch.set_num_threads(1)
    tmp = Path(tempfile.mkdtemp(prefix="forewarn-deploy-"))
    yield make_tiny_bundle(tmp / "tiny", seed=0)
    shutil.rmtree(tmp, ignore_errors=True)


@pytest.fixture(scope="session")
def pick_port():
    """pick_port() -> a loopback TCP port that nothing listens on right now."""
    return free_port


@pytest.fixture(scope="session")
def start_service(tiny_bundle):
    """start_service(**settings) -> a LiveService on the tiny bundle and a free port (FOREWARN_* variables
    of the environment apply, as in a container); close() it when done."""
    from service.settings import Settings

    def start(**overrides) -> LiveService:
        return LiveService(Settings(**{"bundle": tiny_bundle, "port": free_port(), "torch_threads": 1, **overrides}))

    return start


@pytest.fixture(scope="session")
def live_service(start_service):
    service = start_service(zenoh=False, batch_window_ms=20)
    yield service
    service.close()


@pytest.fixture(scope="session")
def exported_metrics(live_service):
    """The metric families the running app exports on /metrics, after one request of each model endpoint
    and one refused (deadline) request, so that every labelled metric has samples."""
    from prometheus_client.parser import text_string_to_metric_families

    c = live_service.client
    body = live_service.steer_body("pick up the cup by the handle", n=8, k=2)
    assert c.post("/steer", json=body).status_code == 200
    assert c.post("/narrate", json={k: body[k] for k in ("observation", "plans")}).status_code == 200
    verify = {"task": body["task"], "narrations": ["lifts the cup by the handle", "knocks the cup over"]}
    assert c.post("/verify", json=verify).status_code == 200
    assert c.post("/steer", json={**body, "deadline_ms": 1}).status_code == 504
    return {f.name: f for f in text_string_to_metric_families(c.get("/metrics").text)}


def _missing_browser(reason: str):
    """No browser: a failure in CI (where .ci/run installs it), a skip on a developer's machine."""
    if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
        pytest.fail(f"CI=true but {reason}; install Debian's `chromium chromium-driver` (apt-get install -y "
                    "chromium chromium-driver) and the selenium package", pytrace=False)
    pytest.skip(reason)


@pytest.fixture(scope="session")
def chromium(tmp_path_factory):
    """A selenium Chrome driver on the system's chromium and chromedriver (never a downloaded browser)."""
    try:
        from selenium import webdriver
        from selenium.webdriver.chrome.service import Service
    except ImportError:
        _missing_browser("the selenium package is not installed")
    binary = os.environ.get("CHROMIUM") or shutil.which("chromium") or shutil.which("chromium-browser")
    driver_path = os.environ.get("CHROMEDRIVER") or shutil.which("chromedriver")
    if not binary or not driver_path:
        _missing_browser(f"chromium ({binary or 'not found'}) or chromedriver ({driver_path or 'not found'}) is "
                         "missing from PATH")
    options = webdriver.ChromeOptions()
    options.binary_location = binary
    for flag in CHROMIUM_FLAGS:
        options.add_argument(flag)
    options.add_argument(f"--user-data-dir={tmp_path_factory.mktemp('chromium-profile')}")
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=Service(executable_path=driver_path), options=options)
    yield driver
    driver.quit()
