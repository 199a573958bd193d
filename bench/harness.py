"""Servers for tests and benchmarks: `forewarn serve` as a child process (ServerProcess) or an app
served by uvicorn in a thread of this process (ThreadServer), a free loopback port, and the wait
until /readyz answers 200."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

import httpx
import numpy as np

REPO = Path(__file__).resolve().parents[1]


def load_bundle(path, lm_dtype: str = "auto", merge: bool = True):
    """On the CPU, as `forewarn serve` loads it by default (Bundle.load_for_serving: LM dtype auto, the
    narrator merged where the verifier allows), or in another dtype / unmerged."""
    from models.bundle import Bundle
    from models.settings import ModelSettings

    return Bundle.load_for_serving(path, "cpu", ModelSettings(lm_dtype=lm_dtype, merge_narrator=merge))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_ready(url: str, timeout_s: float, exited: Callable[[], str | None] = lambda: None,
               probe: str = "/readyz", interval_s: float = 0.1) -> None:
    """Until GET url+probe answers 200. `exited()` says why the server will never answer (its process
    ended), which ends the wait at once."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        gone = exited()
        if gone:
            raise RuntimeError(gone)
        try:
            if httpx.get(f"{url}{probe}", timeout=2).status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(interval_s)
    raise TimeoutError(f"{url}{probe} not 200 within {timeout_s:g} s")


def _die_with_parent() -> None:
    """In the child, before exec: on Linux, get SIGTERM when the parent dies, so that a test run killed
    hard (timeout, Ctrl-C twice) leaves no server behind."""
    if sys.platform.startswith("linux"):
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def multimodal_request(info: dict, n: int, seed: int, task: str, k: int | None = None) -> dict:
    """A /steer body: N plans drawn around 6 smooth behaviour modes inside the action range, as a
    multimodal policy would sample them, plus a random observation of the right shapes."""
    from models.options import DEFAULT_K

    rng = np.random.default_rng(seed)
    obs, act = info["observation"], info["action"]
    norm = act.get("normalization") or {"low": [-1.0] * act["dim"], "high": [1.0] * act["dim"]}
    low, high = np.asarray(norm["low"]), np.asarray(norm["high"])
    t = np.linspace(0, 1, act["horizon"])[:, None]
    starts, ends = rng.uniform(0.3, 0.7, (6, act["dim"])), rng.uniform(0.1, 0.9, (6, act["dim"]))
    plans = []
    for i in range(n):
        m = i % 6
        tt = np.clip(t + rng.uniform(-0.05, 0.05), 0, 1)
        unit = starts[m] + (ends[m] - starts[m]) * tt + 0.05 * np.sin((m + 1) * np.pi * tt)
        plans.append(low + (high - low) * np.clip(unit + rng.normal(0, 0.01, unit.shape), 0, 1))
    images = {c: rng.integers(0, 256, obs["image_shape"], dtype=np.uint8) for c in obs["cameras"]}
    return {"task": task, "plans": np.asarray(plans, np.float32), "k": k or DEFAULT_K,
            "observation": {"images": images, "proprio": rng.uniform(-0.5, 0.5, obs["proprio_dim"]).astype(np.float32)}}


class ServerProcess:
    """`forewarn serve` as a child process with fixed ports, so that it can be killed (SIGKILL, no
    goodbye) and started again on the same HTTP port and zenoh endpoint. Settings go in as FOREWARN_*
    environment variables (`settings={"queue_size": 8}`)."""

    def __init__(self, bundle: Path, *, server_id: str = "load", zenoh: bool = False, zenoh_mode: str = "peer",
                 zenoh_connect: tuple[str, ...] = (), settings: dict | None = None, log_dir: Path | None = None,
                 source: Path = REPO):
        """`source`: the source tree it runs from (another commit's, unpacked, for a side-by-side bench)."""
        self.bundle, self.server_id, self.source = REPO / bundle, server_id, Path(source)
        self.port, self.zenoh_port = free_port(), free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.zenoh_endpoint = f"tcp/127.0.0.1:{self.zenoh_port}" if zenoh and zenoh_mode != "client" else None
        self.zenoh, self.zenoh_mode, self.zenoh_connect = zenoh, zenoh_mode, tuple(zenoh_connect)
        self.settings = {"torch_threads": 1, **(settings or {})}
        self.log_path = Path(log_dir or tempfile.mkdtemp(prefix="forewarn-serve-")) / f"{server_id}.log"
        self.proc: subprocess.Popen | None = None

    def command(self) -> list[str]:
        # the command's module moved to cli/ (older trees have service/cli.py)
        module = "cli.main" if (self.source / "cli" / "main.py").is_file() else "service.cli"
        cmd = [sys.executable, "-m", module, "serve", "--bundle", str(self.bundle), "--host", "127.0.0.1",
               "--port", str(self.port), "--server-id", self.server_id, "--log-format", "text"]
        if not self.zenoh:
            return [*cmd, "--no-zenoh"]
        cmd += ["--no-multicast", "--zenoh-mode", self.zenoh_mode]
        cmd += ["--zenoh-listen", self.zenoh_endpoint] if self.zenoh_endpoint else []
        for endpoint in self.zenoh_connect:
            cmd += ["--zenoh-connect", endpoint]
        return cmd

    def start(self) -> ServerProcess:
        env = {**os.environ, "HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1"}
        if self.source != REPO:  # its own packages and client before the installed ones
            env["PYTHONPATH"] = os.pathsep.join([str(self.source), str(self.source / "clients" / "python")])
        env.update({f"FOREWARN_{k.upper()}": v if isinstance(v, str) else json.dumps(v)
                    for k, v in self.settings.items()})
        with open(self.log_path, "ab") as log:  # the child keeps its own copy of the descriptor
            self.proc = subprocess.Popen(self.command(), cwd=self.source, env=env, stdout=log, stderr=subprocess.STDOUT,
                                         preexec_fn=_die_with_parent)
        return self

    def exited(self) -> str | None:
        if self.proc.poll() is None:
            return None
        return f"{self.server_id} exited with {self.proc.returncode}:\n{self.log()[-3000:]}"

    def wait_ready(self, timeout_s: float = 180.0) -> ServerProcess:
        try:
            wait_ready(self.url, timeout_s, self.exited)
        except TimeoutError as e:
            raise TimeoutError(f"{e}:\n{self.log()[-3000:]}") from None
        return self

    def kill(self) -> None:
        """SIGKILL: the process vanishes without closing its sockets or zenoh session politely."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)

    def stop(self, timeout_s: float = 30.0) -> int | None:
        """SIGTERM (graceful drain), then SIGKILL if it takes longer than timeout_s."""
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.kill()
        return self.proc.returncode

    def memory_mb(self) -> tuple[float, float]:
        """(own, zenoh shared memory) resident MiB of the server. Each zenoh peer on this host sends its
        payloads through a 16 MiB segment of its own (/dev/shm/*.zenoh), which the server maps when it
        first hears from that peer: those pages grow with the number of loopback clients that reached
        this replica (a failover brings the other replica's), not with what the server allocated."""
        import psutil

        proc = psutil.Process(self.proc.pid)
        shm = sum(m.rss for m in proc.memory_maps() if m.path.startswith("/dev/shm/") and m.path.endswith(".zenoh"))
        return (proc.memory_info().rss - shm) / 2**20, shm / 2**20

    def rss_mb(self) -> float:
        """The server's own resident memory (memory_mb()[0])."""
        return self.memory_mb()[0]

    def log(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""


class ThreadServer:
    """uvicorn serving `app` on a loopback port (a free one unless given), in a thread of this process."""

    def __init__(self, app, port: int | None = None):
        import uvicorn

        self.app, self.port = app, port or free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=self.port, log_level="warning"))
        self.thread = threading.Thread(target=self.server.run, name="uvicorn", daemon=True)

    @property
    def engine(self):
        return self.app.state.engine

    def start(self, timeout_s: float = 60.0, probe: str = "/readyz") -> ThreadServer:
        self.thread.start()
        try:
            wait_ready(self.url, timeout_s, probe=probe, interval_s=0.05)
        except TimeoutError as e:
            raise RuntimeError(f"{e}: engine {self.engine.state} {self.engine.error}") from None
        return self

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(30)
