"""The models behind the service, for a batch of requests at once: the validated requests become
models.steering queries, computed together by models.steering.run_batch, and each answer becomes its
response document, its timings observed and, for a decision, its entry in the decision log."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Sequence

import numpy as np

from models.cpu_load import CpuShare
from models.steering import Decision, Query, run_batch

from . import responses
from .contract import ModelSpec
from .episode import context
from .metrics import Metrics
from .schemas import NarrateRequest, Observation, SteerRequest, VerifyRequest
from .settings import Settings

Request = SteerRequest | NarrateRequest | VerifyRequest


class Pipeline:
    def __init__(self, bundle, settings: Settings, metrics: Metrics):
        self.bundle, self.settings, self.metrics = bundle, settings, metrics
        self.options = settings.steer_options()
        self.spec = ModelSpec.from_bundle(bundle)
        self.device = bundle.world_model.device
        # beside another busy process, a batch on all of torch's threads waits on the thread that lost its
        # core: on a CPU it runs on the cores the others leave free
        self.cpu_share = CpuShare() if self.device.type == "cpu" else None

    def calibration(self, ks: Sequence[int]) -> str:
        """The choice calibration for requests of these candidate counts (the setting, else the bundle's)."""
        return self.bundle.verifier_spec.calibration_for(ks, self.options.calibration)

    def query(self, endpoint: str, req: Request) -> Query:
        obs = getattr(req, "observation", None)
        history, reached = context(getattr(req, "episode", None))
        return Query(endpoint, getattr(req, "task", None),
                     None if obs is None else {"images": obs.images, "proprio": obs.proprio},
                     getattr(req, "plans", None), getattr(req, "narrations", None),
                     (req.k or self.settings.default_k) if endpoint == "steer" else None, history, reached,
                     decode=endpoint == "steer" and req.return_.narrations)

    def run(self, requests: Sequence[tuple[str, Request]]) -> list:
        """[(endpoint, validated request)] -> one models.steering answer each (Decision, Narrated,
        Verified), with its stage times."""
        with self.cpu_share.torch_threads() if self.cpu_share else contextlib.nullcontext():
            return run_batch(self.bundle, [self.query(e, r) for e, r in requests], self.options)

    def answer(self, jobs: Sequence, started: float) -> list[dict]:
        """The engine's jobs of one batch (begun at perf_counter `started`) -> their answer documents."""
        results = self.run([(j.endpoint, j.request) for j in jobs])
        done = time.perf_counter()
        candidates = sum(j.cost for j in jobs)
        documents = []
        for job, res in zip(jobs, results, strict=True):
            timings = {"queue": (started - job.received) * 1000, **res.stage_ms,
                       "total": (done - job.received) * 1000}
            self.metrics.observe_job(timings)
            if isinstance(res, Decision):
                self.metrics.record_decision(responses.decision_record(job, res, timings))
            documents.append(responses.document(job.request_id, res, job.request, timings, len(jobs), candidates,
                                                self.spec.bundle_id, self.settings))
        return documents

    # ------------------------------------------------------------ warm-up
    def synthetic_request(self, n_plans: int, seed: int = 0, k: int | None = None) -> SteerRequest:
        """A steer request of the right shapes: grey images, mid-range proprio, random plans spread over
        the action range the model was trained on. Used for the warm-up and by benchmarks."""
        rng = np.random.default_rng(seed)
        s = self.spec
        wm = self.bundle.world_model
        low, high = (np.array(v, dtype=np.float32) for v in (wm.action_norm.low, wm.action_norm.high))
        plans = low + (high - low) * rng.uniform(0.25, 0.75, size=(n_plans, s.horizon, s.action_dim))
        return SteerRequest(task="warm-up", plans=plans.astype(np.float32), k=k,
                            observation=Observation(
                                images={c: np.full((s.image_size, s.image_size, 3), 128, np.uint8)
                                        for c in s.cameras},
                                proprio=np.zeros(s.proprio_dim, np.float32)))

    def warm_up(self) -> None:
        """The largest batch the engine forms (max_batch steer requests, max_batch_candidates candidates
        in all), then one text verify, before /readyz turns green: lazy initialisation (kernels,
        tokenizer caches) is done and the allocator holds its high-water mark, so a replica's memory
        stays flat when load, or a failed peer's share of it, fills its batches."""
        s = self.settings
        k = max(1, min(s.max_k, s.max_batch_candidates // s.max_batch))
        self.run([("steer", self.synthetic_request(2 * k, seed=i, k=k)) for i in range(s.max_batch)])
        self.run([("verify", VerifyRequest(task="warm-up", narrations=["the robot waits"]))])
