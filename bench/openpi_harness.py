"""openpi servers for tests and benchmarks: an openpi-server WebsocketPolicyServer or a
`forewarn openpi-proxy` served by its own event loop in a thread of this process (LoopThread), and the
simulator's openpi policy server as a child process that can be killed."""

from __future__ import annotations

import asyncio
import contextlib
import subprocess
import sys
import threading
import time

import httpx

from bench.harness import REPO, free_port


class LoopThread:
    """An asyncio server coroutine `serve(stop_event)` on a loop in a daemon thread, on a loopback
    port; stop() sets the event, waits for the coroutine and joins."""

    def __init__(self, serve, port: int | None = None):
        self.port = port or free_port()
        self.url = f"ws://127.0.0.1:{self.port}"
        self._serve = serve
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, daemon=True)
        self._task = None
        self._stop: asyncio.Event | None = None

    def start(self, timeout_s: float = 30.0) -> LoopThread:
        self._thread.start()

        async def main():
            self._stop = asyncio.Event()
            await self._serve(self._stop)

        self._task = asyncio.run_coroutine_threadsafe(main(), self._loop)
        wait_healthy(f"http://127.0.0.1:{self.port}", timeout_s, lambda: self._task.done() and self._task.result())
        return self

    def stop(self) -> None:
        if self._task is not None and not self._task.done():
            self._loop.call_soon_threadsafe(self._stop.set)
            self._task.result(timeout=10)
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(timeout=5)


def openpi_server(policy, metadata: dict | None = None, port: int | None = None) -> LoopThread:
    """openpi-server's WebsocketPolicyServer serving `policy` (it runs until cancelled)."""
    from openpi_server import WebsocketPolicyServer

    port = port or free_port()
    server = WebsocketPolicyServer(policy, "127.0.0.1", port, metadata)

    async def serve(stop: asyncio.Event) -> None:
        task = asyncio.create_task(server.run())
        await stop.wait()
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task

    return LoopThread(serve, port)


def proxy_thread(proxy, port: int | None = None) -> LoopThread:
    from service.openpi.proxy import serve_proxy

    port = port or free_port()
    return LoopThread(lambda stop: serve_proxy(proxy, "127.0.0.1", port, stop), port)


def steering_proxy(upstream: list[str], bundle, samples: int, k: int, deadline_ms: float,
                   connections: int = 1) -> tuple[LoopThread, object]:
    """`forewarn openpi-proxy` in front of the upstream servers, steering with `bundle` in this process
    (LIBERO's keys): its LoopThread, not started, and the steering target, to close once it stopped."""
    from service.openpi.keymap import KeyMap
    from service.openpi.proxy import OpenpiProxy
    from service.openpi.steering import open_target
    from service.openpi.upstream import Upstream

    target = open_target(f"bundle:{bundle}")
    proxy = OpenpiProxy(Upstream(upstream, connections), target, KeyMap.load("libero", target.expects.cameras),
                        samples=samples, k=k, deadline_ms=deadline_ms)
    return proxy_thread(proxy), target


def wait_healthy(url: str, timeout_s: float, exited=lambda: None) -> None:
    """Until GET url/healthz answers 200 (openpi's probe)."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if exited():
            raise RuntimeError(f"{url}: the server ended before it answered")
        try:
            if httpx.get(f"{url}/healthz", timeout=2).status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.05)
    raise TimeoutError(f"{url}/healthz not 200 within {timeout_s:g} s")


class SimPolicyProcess:
    """`python -m sim.openpi_policy` as a child process on a fixed port (so it can be killed and
    started again there)."""

    def __init__(self, task: str = "cup", port: int | None = None, seed: int = 0):
        self.task, self.seed, self.port = task, seed, port or free_port()
        self.url = f"ws://127.0.0.1:{self.port}"
        self.proc: subprocess.Popen | None = None

    def start(self, timeout_s: float = 60.0) -> SimPolicyProcess:
        self.proc = subprocess.Popen([sys.executable, "-m", "sim.openpi_policy", "--task", self.task, "--port",
                                      str(self.port), "--seed", str(self.seed)], cwd=REPO,
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        wait_healthy(f"http://127.0.0.1:{self.port}", timeout_s, lambda: self.proc.poll() is not None)
        return self

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)
