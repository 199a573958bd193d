"""Closed-loop evaluation: per trial a seeded reset; at each phase N plans from the base policy at the
current state, a chooser picks what to execute, and the spec judges the final outcome.

Choosers: base (a random sample, i.e. the base policy alone), oracle (simulates candidates from a copy
of the state and takes one the spec accepts), bundle (FOREWARN in this process, models.steering),
service (the FOREWARN steering service via forewarn_client, over HTTP or zenoh)."""

from __future__ import annotations

import math
import time

import numpy as np
from tqdm import tqdm

from models.options import DEFAULT_K
from sim.chooser import Choice, Chooser
from sim.env import TabletopEnv
from sim.episode import episode_seeds
from sim.policy import BasePolicy
from sim.spec import TaskSpec


class BaseChooser(Chooser):
    name = "base"

    def choose(self, env, phase, plans, spec, rng) -> Choice:
        i = int(rng.integers(len(plans)))
        return Choice(plans[i], i)


class OracleChooser(Chooser):
    """Tries candidates in random order from a snapshot and takes the first the spec does not reject:
    accepted, or in an early phase not yet decidable (Fork's pick, before the place exists). When the
    spec rejects every candidate, a random one."""

    name = "oracle"

    def choose(self, env, phase, plans, spec, rng) -> Choice:
        snap = env.snapshot()
        order = rng.permutation(len(plans))
        try:
            for tried, i in enumerate(order, 1):
                verdict = spec.evaluate(env.execute(plans[i], phase).outcome)
                env.restore(snap)
                if verdict is not False:
                    return Choice(plans[i], int(i), {"simulated": tried, "verdict": verdict})
        finally:
            env.restore(snap)
        return Choice(plans[order[0]], int(order[0]), {"simulated": len(plans), "verdict": False})


class BundleChooser(Chooser):
    """FOREWARN in this process: models.steering.steer over a loaded bundle."""

    def __init__(self, bundle, k: int = DEFAULT_K):
        self.name, self.k, self.bundle = f"bundle:{bundle.bundle_id}", k, bundle

    @classmethod
    def load(cls, directory: str, k: int = DEFAULT_K) -> BundleChooser:
        """The bundle as `forewarn serve` loads it (LM dtype, merged narrator)."""
        from models.bundle import Bundle

        return cls(Bundle.load_for_serving(directory), k)

    def choose(self, env, phase, plans, spec, rng) -> Choice:
        from models.steering import steer

        decision = steer(self.bundle, env.observe(), plans, spec.description, self.k)
        chosen = decision.candidates[decision.chosen]
        info = {"abstain": decision.abstain, "narration": chosen.narration, "members": len(chosen.members),
                "timings_ms": decision.stage_ms}
        return Choice(decision.plan, None, info)


class ServiceChooser(Chooser):
    """Asks a running steering service (POST /steer). `target` is an http(s) URL, or
    zenoh[:ENDPOINT] for the zenoh frontend. The client is imported only when used."""

    def __init__(self, target: str, k: int = DEFAULT_K, deadline_ms: float | None = None,
                 timeout_s: float | None = None):
        is_http = target.startswith(("http://", "https://"))
        if not is_http and not (target == "zenoh" or target.startswith("zenoh:")):
            raise ValueError(f"steer: expected base, oracle, classifier:DIR, bundle:DIR, an http(s) URL or "
                             f"zenoh[:ENDPOINT], got {target!r}")
        try:
            from forewarn_client import Client
        except ImportError:
            raise ValueError("steer: a service needs forewarn_client (pip install -e clients/python)") from None
        self.name = target
        opts = {"timeout_s": timeout_s} if timeout_s else {}
        if is_http:
            self.client = Client(target, **opts)
        else:
            endpoint = target.partition(":")[2]
            self.client = Client.zenoh(connect=[endpoint], **opts) if endpoint else Client.zenoh(**opts)
        self.k, self.deadline_ms = k, deadline_ms

    def choose(self, env, phase, plans, spec, rng) -> Choice:
        obs = env.observe()
        reply = self.client.steer(task=spec.description, observation=obs, plans=plans.astype(np.float32),
                                  k=self.k, deadline_ms=self.deadline_ms)
        chosen = reply["candidates"][reply["chosen"]]
        info = {"abstain": bool(reply.get("abstain", False)), "narration": chosen.get("narration"),
                "members": len(chosen.get("members", [])), "timings_ms": reply.get("timings_ms", {})}
        return Choice(np.asarray(reply["plan"], np.float32), None, info)

    def close(self) -> None:
        self.client.close()


def make_chooser(steer: str, k: int = DEFAULT_K) -> Chooser:
    if steer == "base":
        return BaseChooser()
    if steer == "oracle":
        return OracleChooser()
    if steer.startswith("classifier:"):
        from sim.classifier_baseline import ClassifierChooser

        return ClassifierChooser(steer.partition(":")[2], k=k)
    if steer.startswith("bundle:"):
        return BundleChooser.load(steer.partition(":")[2], k=k)
    return ServiceChooser(steer, k=k)


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def mode_of(plan: np.ndarray, plans: np.ndarray, modes: list[str]) -> str:
    """The mode of the sampled plan nearest to an executed plan (a service returns a cluster's plan)."""
    return modes[int(np.argmin(((plans - plan[None]) ** 2).sum(axis=(1, 2))))]


def evaluate(task: str, spec: TaskSpec, chooser, trials: int = 20, seed: int = 0, samples: int = 100,
             policy: BasePolicy | None = None, env: TabletopEnv | None = None, progress: bool = True) -> dict:
    if spec.task != task:
        raise ValueError(f"spec: {spec.name!r} is a {spec.task!r} spec, not for task {task!r}")
    env = env or TabletopEnv(task)
    policy = policy or BasePolicy(env.task)
    records, successes, t0 = [], 0, time.time()
    for trial in tqdm(range(trials), desc=f"{task} {spec.name} {chooser.name}", unit="trial", disable=not progress):
        scene, rng, _ = episode_seeds(seed, trial, "eval")
        env.reset(scene)
        phases = []
        for phase in env.task.phases:
            plans, modes = policy.sample(env, phase, samples, rng)
            choice = chooser.choose(env, phase, plans, spec, rng)
            seg = env.execute(choice.plan, phase)
            mode = modes[choice.index] if choice.index is not None else mode_of(choice.plan, plans, modes)
            phases.append({"phase": phase, "mode": mode, "category": seg.category, "outcome": seg.outcome,
                           "sampled_modes": {m: modes.count(m) for m in sorted(set(modes))}, **choice.info})
        success = spec.succeeded(phases[-1]["outcome"])
        successes += success
        records.append({"trial": trial, "success": success, "phases": phases})
    lo, hi = wilson_interval(successes, trials)
    return {"task": task, "spec": spec.to_dict(), "steer": chooser.name, "trials": trials, "seed": seed,
            "samples": samples, "successes": successes, "success_rate": successes / trials if trials else 0.0,
            "ci95": [round(lo, 4), round(hi, 4)], "seconds": round(time.time() - t0, 1), "records": records}
