"""The real openpi-client and openpi-server on loopback: upstream policy servers (openpi-server's
WebsocketPolicyServer in a thread, or the simulator's as a child process), `forewarn openpi-proxy` in a
thread steering with a tiny bundle in process, and openpi's unmodified WebsocketClientPolicy as the
robot."""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch

from bench.openpi_harness import openpi_server, proxy_thread

os.environ.setdefault("HF_HUB_OFFLINE", "1")


@pytest.fixture(scope="module", autouse=True)
def _threads():
    """One torch thread here, and the suite's own number again after this directory's tests."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="session")
def tiny_dir(tmp_path_factory):
    from models.bundle import make_tiny_bundle

    return make_tiny_bundle(tmp_path_factory.mktemp("bundle") / "tiny")


@pytest.fixture(scope="session")
def target(tiny_dir):
    from service.openpi.steering import InProcess

    t = InProcess(str(tiny_dir), threshold=0.0)  # random weights: never abstain, unless a test asks for it
    yield t
    t.close()


@pytest.fixture
def servers():
    """servers.upstream(policy, metadata) / servers.proxy(upstream_urls, target, **options): started on
    loopback ports, all stopped after the test."""
    from service.openpi.keymap import KeyMap
    from service.openpi.proxy import OpenpiProxy
    from service.openpi.upstream import Upstream

    started = []

    class Servers:
        @staticmethod
        def upstream(policy, metadata=None):
            started.append(openpi_server(policy, metadata or {"policy": "test"}).start())
            return started[-1]

        @staticmethod
        def proxy(urls, target, *, keymap="libero", connections=1, timeout_s=10.0, api_key=None, task=None,
                  **options):
            options = {"samples": 6, "k": 3, "deadline_ms": 60000.0, **options}
            proxy = OpenpiProxy(Upstream(list(urls), connections, timeout_s=timeout_s), target,
                                KeyMap.load(keymap, target.expects.cameras, task), api_key=api_key, **options)
            started.append(proxy_thread(proxy).start())
            return started[-1]

    yield Servers()
    for s in reversed(started):
        s.stop()


@pytest.fixture
def rng():
    return np.random.default_rng(0)
