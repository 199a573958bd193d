"""The engine, one per process: a bounded queue in front of one worker thread that runs the models.

Requests that arrive within `batch_window_ms` of each other (up to `max_batch` requests and
`max_batch_candidates` plans) are computed as one batch. Frontends (HTTP on the event loop, zenoh on
its own threads) call `submit`, which never blocks: it answers a concurrent Future or raises 429 (queue
full) / 503 (loading, shutting down). A reaper thread fails futures whose deadline passed (504), so a
caller always gets exactly one answer in time, whatever the transport.
"""

from __future__ import annotations

import asyncio
import heapq
import itertools
import logging
import threading
import time
from collections import deque
from concurrent.futures import Future, InvalidStateError
from dataclasses import dataclass, field
from typing import Any

from .errors import DeadlineExceeded, ModelUnavailable, NotReady, Problem, QueueFull, ShuttingDown
from .metrics import Metrics
from .pipeline import Pipeline
from .settings import Settings

log = logging.getLogger("forewarn.engine")


@dataclass(eq=False)  # identity: jobs are found in the queue by identity
class Job:
    endpoint: str  # "steer" | "narrate" | "verify"
    request: Any  # the validated request model
    request_id: str
    deadline_ms: float
    transport: str = "http"
    received: float = field(default_factory=time.perf_counter)
    future: Future = field(default_factory=Future)
    cost: int = 0  # plans it adds to the world-model and narration batches (set by the engine)

    @property
    def deadline(self) -> float:
        return self.received + self.deadline_ms / 1000


class Engine:
    def __init__(self, settings: Settings, metrics: Metrics | None = None):
        self.settings = settings
        self.metrics = metrics or Metrics()
        self.pipeline: Pipeline | None = None
        self.state = "loading"  # loading -> ready -> draining -> stopped; or failed
        self.error: str | None = None
        self._queue: deque[Job] = deque()
        self._cond = threading.Condition()
        self._stopping = False  # the worker drains the queue, then exits
        self._closed = False  # the reaper exits
        self._deadlines: list[tuple[float, int, Job]] = []
        self._seq = itertools.count()
        self._threads: list[threading.Thread] = []

    # ------------------------------------------------------------ lifecycle
    @property
    def spec(self):
        return self.pipeline.spec if self.pipeline else None

    def start(self, bundle) -> None:
        """Build the pipeline on a loaded bundle, warm it up, start the threads, turn ready. Blocking."""
        try:
            import torch

            torch.set_num_threads(self.settings.cpu_threads())
            pipeline = Pipeline(bundle, self.settings, self.metrics)
            if self.settings.warmup:
                t0 = time.perf_counter()
                pipeline.warm_up()
                log.info("warm-up took %.0f ms", (time.perf_counter() - t0) * 1000)
        except Exception as e:
            self.fail(f"{type(e).__name__}: {e}")
            raise
        self.pipeline = pipeline
        if self.state != "loading":  # shut down while loading: stay down
            return
        for target, name in ((self._work, "forewarn-engine"), (self._reap, "forewarn-deadlines")):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        self.state = "ready"
        self.metrics.set_state(ready=True)

    def fail(self, error: str) -> None:
        self.state, self.error = "failed", error
        log.error("engine failed: %s", error)

    def begin_shutdown(self) -> None:
        """Refuse new work (503) and report not ready; queued and running requests still finish."""
        if self.state in ("ready", "loading"):
            self.state = "draining"
        self.metrics.set_state(ready=False)

    def close(self, timeout: float | None = None) -> None:
        """Drain the queue (up to `timeout`, default drain_timeout_s), then stop the threads."""
        self.begin_shutdown()
        with self._cond:
            self._stopping = True
            self._cond.notify_all()
        end = time.monotonic() + (self.settings.drain_timeout_s if timeout is None else timeout)
        for t in self._threads[:1]:  # the worker
            t.join(max(0.0, end - time.monotonic()))
        with self._cond:
            left = list(self._queue)
            self._queue.clear()
            self._closed = True
            self._cond.notify_all()
        for t in self._threads[1:]:
            t.join(1.0)
        for job in left:
            self._finish(job, error=ShuttingDown(self.settings.retry_after_s))
        self.state = "stopped"

    # ------------------------------------------------------------ submitting
    def unavailable(self) -> Problem | None:
        """The 503 to answer while not ready (loading, failed, draining, stopped), else None."""
        retry = self.settings.retry_after_s
        return {"loading": NotReady(retry), "failed": ModelUnavailable(self.error, retry),
                "draining": ShuttingDown(retry), "stopped": ShuttingDown(retry)}.get(self.state)

    def submit(self, job: Job) -> Future:
        """Queue a job; never blocks. Raises 503 (not ready / shutting down) or 429 (queue full)."""
        refusal = self.unavailable()
        if refusal is not None:
            self.metrics.rejected.labels(refusal.kind).inc()
            raise refusal
        req = job.request
        if job.endpoint == "steer":
            job.cost = min(req.k or self.settings.default_k, len(req.plans))
        else:
            job.cost = 0 if getattr(req, "plans", None) is None else len(req.plans)
        with self._cond:
            if len(self._queue) >= self.settings.queue_size:
                self.metrics.rejected.labels("queue-full").inc()
                raise QueueFull(self.settings.retry_after_s)
            self._queue.append(job)
            heapq.heappush(self._deadlines, (job.deadline, next(self._seq), job))
            self.metrics.set_state(queue_depth=len(self._queue))
            self._cond.notify_all()
        return job.future

    async def run(self, job: Job) -> dict:
        """Submit from the event loop and await the answer (the reaper bounds the wait)."""
        return await asyncio.wrap_future(self.submit(job))

    def queue_depth(self) -> int:
        return len(self._queue)

    # ------------------------------------------------------------ threads
    def _finish(self, job: Job, result: dict | None = None, error: Exception | None = None) -> None:
        try:
            if error is not None:
                job.future.set_exception(error)
            else:
                job.future.set_result(result)
        except InvalidStateError:  # the reaper answered 504 first
            pass

    def _reap(self) -> None:
        """Answer 504 to every job still unanswered at its deadline, queued or running."""
        while True:
            expired = []
            with self._cond:
                if self._closed:
                    return
                while self._deadlines and self._deadlines[0][2].future.done():
                    heapq.heappop(self._deadlines)
                if not self._deadlines:
                    self._cond.wait()
                    continue
                wait = self._deadlines[0][0] - time.perf_counter()
                if wait > 0:
                    self._cond.wait(wait)
                    continue
                while self._deadlines and self._deadlines[0][0] <= time.perf_counter():
                    job = heapq.heappop(self._deadlines)[2]
                    if job in self._queue:
                        self._queue.remove(job)  # free its place
                    expired.append(job)
                self.metrics.set_state(queue_depth=len(self._queue))
            for job in expired:  # outside the lock: done-callbacks may submit again
                if not job.future.done():
                    self.metrics.rejected.labels("deadline-exceeded").inc()
                    self._finish(job, error=DeadlineExceeded(job.deadline_ms))

    def _next_batch(self) -> list[Job] | None:
        s = self.settings
        with self._cond:
            while not self._queue:
                if self._stopping:
                    return None
                self._cond.wait()
            batch = [self._queue.popleft()]
            cost = batch[0].cost
            window_end = time.perf_counter() + s.batch_window_ms / 1000
            while len(batch) < s.max_batch:
                if self._queue:
                    if cost + self._queue[0].cost > s.max_batch_candidates:
                        break
                    batch.append(self._queue.popleft())
                    cost += batch[-1].cost
                    continue
                wait = window_end - time.perf_counter()
                if wait <= 0 or self._stopping:
                    break
                self._cond.wait(wait)
            self.metrics.set_state(queue_depth=len(self._queue))
        return batch

    def _work(self) -> None:
        while (batch := self._next_batch()) is not None:
            live = []
            for job in batch:
                try:
                    if job.future.set_running_or_notify_cancel():
                        live.append(job)
                except RuntimeError:  # already answered (deadline)
                    pass
            if live:
                self._compute(live)

    def _compute(self, jobs: list[Job]) -> None:
        self.metrics.set_state(inflight=len(jobs))
        self.metrics.observe_batch(len(jobs), sum(j.cost for j in jobs))
        try:
            documents = self.pipeline.answer(jobs, started=time.perf_counter())
        except Exception as e:
            log.exception("batch of %d failed", len(jobs))
            if len(jobs) > 1:  # one request must not fail its batch-mates: run each alone
                for job in jobs:
                    self._compute([job])
                return
            self._finish(jobs[0], error=Problem(500, "internal-error", f"model error: {type(e).__name__}: {e}"))
            return
        finally:
            self.metrics.set_state(inflight=0)
        for job, doc in zip(jobs, documents, strict=True):
            self._finish(job, doc)
