"""Prometheus metrics and a rolling in-memory picture (recent per-stage latencies, request rate, queue
depth, batch sizes, the latest steer decisions) that /stats, the dashboard and the zenoh stats topic
read. Each app has its own registry, so several servers can live in one process (tests, benches)."""

from __future__ import annotations

import threading
import time
from collections import deque

import numpy as np
from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest

from models.options import STAGES as MODEL_STAGES

STAGES = ("queue", *MODEL_STAGES, "total")  # the timings_ms of every answer
LATENCY_BUCKETS = (0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0)
WINDOW = 512  # requests kept for percentiles
DECISIONS = 20


class Metrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        r = self.registry
        self.requests = Counter("forewarn_requests", "Requests answered", ["endpoint", "status", "transport"],
                                registry=r)
        self.request_seconds = Histogram("forewarn_request_seconds", "End-to-end latency seen by the frontend",
                                         ["endpoint", "transport"], buckets=LATENCY_BUCKETS, registry=r)
        self.stage_seconds = Histogram("forewarn_stage_seconds", "Per-stage latency of model requests",
                                       ["stage"], buckets=LATENCY_BUCKETS, registry=r)
        self.queue_depth = Gauge("forewarn_queue_depth", "Requests waiting for the engine", registry=r)
        self.inflight = Gauge("forewarn_inflight_requests", "Requests in the batch being computed", registry=r)
        self.batch_requests = Histogram("forewarn_batch_requests", "Requests per engine batch",
                                        buckets=(1, 2, 4, 8, 16, 32, 64), registry=r)
        self.batch_candidates = Histogram("forewarn_batch_candidates", "Plans imagined and narrated per batch",
                                          buckets=(1, 6, 12, 24, 48, 96, 192, 384), registry=r)
        self.rejected = Counter("forewarn_rejected", "Requests refused by the engine", ["reason"], registry=r)
        self.ready = Gauge("forewarn_ready", "1 when the bundle is loaded and warmed up", registry=r)
        self.superseded = Counter("forewarn_superseded", "Pub/sub steer requests replaced by a newer one "
                                  "before they started", registry=r)
        self.takeovers = Counter("forewarn_takeovers", "Pub/sub steer requests this replica answered for a "
                                 "silent owner (answered), or whose late answer it left to a stand-in (left)",
                                 ["role"], registry=r)
        self._lock = threading.Lock()
        self._started = time.time()
        self._timings: deque[tuple[float, dict]] = deque(maxlen=WINDOW)  # (wall time, timings_ms)
        self._arrivals: deque[tuple[float, str, int]] = deque(maxlen=4096)  # (wall time, endpoint, status)
        self._batches: deque[tuple[float, int, int]] = deque(maxlen=WINDOW)
        self._decisions: deque[dict] = deque(maxlen=DECISIONS)
        self._state = {"ready": 0, "queue_depth": 0, "inflight": 0}

    # ------------------------------------------------------------ recording
    def set_state(self, *, ready: bool | None = None, queue_depth: int | None = None,
                  inflight: int | None = None) -> None:
        with self._lock:
            for name, value, gauge in (("ready", ready, self.ready), ("queue_depth", queue_depth, self.queue_depth),
                                       ("inflight", inflight, self.inflight)):
                if value is not None:
                    self._state[name] = int(value)
                    gauge.set(int(value))

    def observe_request(self, endpoint: str, status: int, transport: str, seconds: float) -> None:
        self.requests.labels(endpoint, str(status), transport).inc()
        self.request_seconds.labels(endpoint, transport).observe(seconds)
        with self._lock:
            self._arrivals.append((time.time(), endpoint, status))

    def observe_job(self, timings_ms: dict) -> None:
        for stage, ms in timings_ms.items():
            self.stage_seconds.labels(stage).observe(ms / 1000)
        with self._lock:
            self._timings.append((time.time(), dict(timings_ms)))

    def observe_batch(self, requests: int, candidates: int) -> None:
        self.batch_requests.observe(requests)
        self.batch_candidates.observe(candidates)
        with self._lock:
            self._batches.append((time.time(), requests, candidates))

    def record_decision(self, decision: dict) -> None:
        with self._lock:
            self._decisions.append(decision)

    def prometheus(self) -> bytes:
        return generate_latest(self.registry)

    # ------------------------------------------------------------ reading
    def snapshot(self, decisions: bool = True) -> dict:
        """Recent picture for dashboards: percentiles over the last WINDOW requests, rates over 60 s."""
        now = time.time()
        with self._lock:
            timings = list(self._timings)
            arrivals = [a for a in self._arrivals if now - a[0] <= 60]
            batches = list(self._batches)
            recent = list(self._decisions)
            state = dict(self._state)
        stages = {}
        for stage in STAGES:
            vals = np.array([t[stage] for _, t in timings if stage in t])
            stages[stage] = ({"count": int(len(vals)), "p50": float(np.percentile(vals, 50)),
                              "p95": float(np.percentile(vals, 95)), "p99": float(np.percentile(vals, 99)),
                              "max": float(vals.max())} if len(vals) else {"count": 0})
        status_counts: dict[str, int] = {}
        for _, _, status in arrivals:
            status_counts[str(status)] = status_counts.get(str(status), 0) + 1
        doc = {
            "time": now,
            "uptime_s": now - self._started,
            "ready": bool(state["ready"]),
            "queue_depth": state["queue_depth"],
            "inflight": state["inflight"],
            "request_rate_per_s": len(arrivals) / 60.0,
            "status_counts_60s": status_counts,
            "stages_ms": stages,
            "batch": {"mean_requests": float(np.mean([b[1] for b in batches])) if batches else 0.0,
                      "mean_candidates": float(np.mean([b[2] for b in batches])) if batches else 0.0,
                      "count": len(batches)},
            # the last requests' timings, oldest first, for latency-over-time plots
            "recent": [{"time": t, **{k: round(v, 3) for k, v in tm.items()}} for t, tm in timings[-100:]],
        }
        if decisions:
            doc["decisions"] = recent[::-1]
        return doc
