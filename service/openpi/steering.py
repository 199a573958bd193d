"""Where the proxy's choice is made: `bundle:DIR` in this process (models.steering, as `forewarn serve`
loads the bundle), or a running `forewarn serve` over HTTP (http(s)://...) or zenoh (zenoh[:ENDPOINT]).
Each answers a /steer document (chosen, plan, candidates, abstain, ..., and the episode when one was
given) and says what the bundle expects of a request (cameras, image size, proprio, horizon, action size)."""

from __future__ import annotations

import asyncio
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from service.contract import ModelSpec


class SteeringTimeout(Exception):
    """The steering did not answer within the deadline."""


class InProcess:
    """The bundle in this process. One decision at a time on one worker thread, so that a decision that
    overran its deadline finishes there instead of piling up beside the next."""

    def __init__(self, directory: str, threshold: float | None = None):
        from models.bundle import Bundle
        from models.options import DEFAULT_OPTIONS, SteerOptions
        from service.settings import Settings

        self.settings = Settings()  # the episode key and limits, as `forewarn serve` reads them
        self.bundle = Bundle.load_for_serving(directory)
        self.expects = ModelSpec.from_bundle(self.bundle)
        self.options = DEFAULT_OPTIONS if threshold is None else SteerOptions(abstain_threshold=threshold)
        self.name = f"bundle:{directory}"
        self._worker = ThreadPoolExecutor(1, thread_name_prefix="forewarn-steer")

    def _steer(self, task: str, observation: dict, plans: np.ndarray, k: int, episode: dict | None) -> dict:
        from models.steering import steer
        from service import episode as episodes
        from service.responses import body
        from service.schemas import Episode, ReturnFlags

        sent = None if episode is None else Episode.model_validate(episode)
        history, reached = episodes.context(sent)
        decision = steer(self.bundle, observation, plans, task, k, self.options, history, reached)
        reply = {**body(decision, ReturnFlags()), "timings_ms": decision.stage_ms, "bundle": self.expects.bundle_id}
        if sent is not None:
            reply["episode"] = episodes.answered(sent, decision, task, self.expects.bundle_id, self.settings)
        return reply

    async def steer(self, task: str, observation: dict, plans: np.ndarray, k: int, deadline_ms: float,
                    episode: dict | None = None) -> dict:
        job = asyncio.get_running_loop().run_in_executor(self._worker, self._steer, task, observation, plans, k,
                                                         episode)
        try:
            return await asyncio.wait_for(asyncio.shield(job), deadline_ms / 1000)
        except TimeoutError:
            raise SteeringTimeout(f"steering took longer than the deadline of {deadline_ms:g} ms") from None

    def close(self) -> None:
        self._worker.shutdown(wait=False, cancel_futures=True)


class Remote:
    """A running `forewarn serve`, through forewarn_client (retries, failover, the request's deadline)."""

    def __init__(self, target: str, api_key: str | None = None, timeout_s: float = 30.0):
        from forewarn_client import Client

        if target.startswith(("http://", "https://")):
            self.client = Client(target, api_key=api_key, timeout_s=timeout_s, retries=1)
        else:
            endpoint = target.partition(":")[2]
            self.client = Client.zenoh(connect=[endpoint] if endpoint else (), api_key=api_key, timeout_s=timeout_s,
                                       retries=1)
            self.client.wait_for_servers(1, timeout_s)
        info = self.client.info()
        obs, act, latent = info["observation"], info["action"], info["latent"]
        self.expects = ModelSpec(tuple(obs["cameras"]), int(obs["image_shape"][0]), int(obs["proprio_dim"]),
                                 int(act["horizon"]), int(act["dim"]), bundle_id=info["bundle"]["id"],
                                 n_latents=int(latent["n_states"]), latent_dim=int(latent["dim"]))
        self.name = target

    async def steer(self, task: str, observation: dict, plans: np.ndarray, k: int, deadline_ms: float,
                    episode: dict | None = None) -> dict:
        from forewarn_client.client import DEADLINE_GRACE_S

        call = asyncio.to_thread(self.client.steer, task, observation, plans, k=k, deadline_ms=deadline_ms,
                                 episode=episode)
        try:
            return await asyncio.wait_for(call, deadline_ms / 1000 + DEADLINE_GRACE_S)
        except TimeoutError:
            raise SteeringTimeout(f"the steering service did not answer within {deadline_ms:g} ms") from None

    def close(self) -> None:
        self.client.close()


def open_target(target: str, api_key: str | None = None, timeout_s: float = 30.0, threshold: float | None = None):
    """bundle:DIR, an http(s) URL or zenoh[:ENDPOINT]."""
    if target.startswith("bundle:"):
        return InProcess(target.partition(":")[2], threshold)
    if target.startswith(("http://", "https://", "zenoh")):
        return Remote(target, api_key, timeout_s)
    raise ValueError(f"--steer: expected bundle:DIR, an http(s) URL or zenoh[:ENDPOINT], got {target!r}")
