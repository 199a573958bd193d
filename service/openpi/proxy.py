"""`forewarn openpi-proxy`: the robot's openpi `WebsocketClientPolicy` connects here instead of to its
policy server. Per observation frame: N chunks from the upstream policy servers, the observation mapped
by the key map, FOREWARN's choice, and the chosen chunk's whole upstream answer back, with
`server_timing` and a `forewarn` entry (plain scalars, strings and lists, which openpi's
ActionChunkBroker passes through unsliced).

The robot sees openpi's protocol: a metadata frame on connect (the upstream's, plus `forewarn`), one
binary msgpack-numpy frame per infer, `GET /healthz`, `Authorization: Api-Key <key>` (or `Bearer`) when
FOREWARN_API_KEY is set. Every error is what an openpi server sends: a text frame, then close 1011.
Steering that fails, overruns its deadline or abstains answers the upstream's first chunk, flagged in
`forewarn` (`--on-failure refuse`: an error instead)."""

from __future__ import annotations

import argparse
import asyncio
import hmac
import http
import logging
import os
import signal
import sys
import time
import traceback

import numpy as np
import websockets
from forewarn_client import ServerError, TransportError
from forewarn_wire import codec
from websockets.asyncio.server import Request, Response, ServerConnection, serve
from websockets.frames import CloseCode

from models.options import DEFAULT_K
from service.contract import ModelSpec

from .keymap import PRESETS, KeyMap, KeyMapError
from .steering import open_target
from .upstream import Upstream, UpstreamError, UpstreamUnavailable

log = logging.getLogger("forewarn.openpi.proxy")

ON_FAILURE = ("fallback", "refuse")


class Refused(Exception):
    """What the robot gets as an error frame (the proxy's own, not an upstream's)."""


class OpenpiProxy:
    def __init__(self, upstream: Upstream, target, keymap: KeyMap, *, samples: int = 16, k: int = DEFAULT_K,
                 deadline_ms: float = 2000.0, on_failure: str = "fallback", api_key: str | None = None):
        if samples < 1:
            raise ValueError("--samples must be at least 1")
        if on_failure not in ON_FAILURE:
            raise ValueError(f"--on-failure must be one of {ON_FAILURE}")
        self.upstream, self.target, self.keymap = upstream, target, keymap
        self.samples, self.k, self.deadline_ms, self.on_failure = samples, k, deadline_ms, on_failure
        self.api_key = api_key
        self.expects: ModelSpec = target.expects

    # ------------------------------------------------------------ HTTP before the upgrade
    async def _process_request(self, connection: ServerConnection, request: Request) -> Response | None:
        """/healthz; then, before the upgrade, 401 for a wrong key and 503 while no upstream answers
        (openpi's client raises websockets.InvalidStatus, which names the status)."""
        if request.path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        if self.api_key is not None:
            scheme, _, key = (request.headers.get("Authorization") or "").partition(" ")
            if scheme.lower() not in ("api-key", "bearer") or not hmac.compare_digest(key.strip().encode(),
                                                                                      self.api_key.encode()):
                return connection.respond(http.HTTPStatus.UNAUTHORIZED,
                                          "missing or wrong API key (Authorization: Api-Key <key>)\n")
        try:
            await self.upstream.metadata()
        except UpstreamUnavailable as e:
            return connection.respond(http.HTTPStatus.SERVICE_UNAVAILABLE, f"forewarn openpi-proxy: {e}\n")
        return None

    # ------------------------------------------------------------ one robot connection
    async def _handler(self, ws: ServerConnection) -> None:
        try:
            metadata = await self.upstream.metadata()
        except UpstreamUnavailable as e:
            await self._refuse(ws, f"forewarn openpi-proxy: {e}")
            return
        await ws.send(codec.encode_msgpack({**metadata, "forewarn": self.metadata()}))
        episode = Episode()  # one per robot connection: a new connection is a new episode
        while True:
            try:
                frame = await ws.recv()
            except websockets.ConnectionClosed:
                return
            try:
                answer = await self.infer(frame, episode)
            except UpstreamError as e:  # as the upstream sent it
                await self._refuse(ws, e.text)
                return
            except (Refused, UpstreamUnavailable) as e:
                await self._refuse(ws, f"forewarn openpi-proxy: {e}")
                return
            except Exception:  # a bug of ours: the robot still gets openpi's error frame, with the traceback
                log.exception("infer failed")
                await self._refuse(ws, f"forewarn openpi-proxy: internal error\n{traceback.format_exc()}")
                return
            try:
                await ws.send(answer)
            except websockets.ConnectionClosed:
                return

    async def _refuse(self, ws: ServerConnection, text: str) -> None:
        log.warning("refused: %s", text.strip().splitlines()[-1] if text.strip() else text)
        try:
            await ws.send(text)
            await ws.close(CloseCode.INTERNAL_ERROR, "Internal server error. Traceback included in previous frame.")
        except websockets.ConnectionClosed:
            pass

    def metadata(self) -> dict:
        e = self.expects
        return {"bundle": e.bundle_id, "steer": self.target.name, "samples": self.samples, "k": self.k,
                "deadline_ms": self.deadline_ms, "on_failure": self.on_failure, "horizon": e.horizon,
                "action_dim": e.action_dim, "cameras": list(e.cameras)}

    # ------------------------------------------------------------ one observation
    async def infer(self, frame: bytes | str, episode: Episode | None = None) -> bytes:
        """One observation frame -> the answer frame; `episode` (the connection's) is carried to the
        steering and advanced when its choice is executed."""
        t0 = time.perf_counter()
        episode = episode if episode is not None else Episode()
        if not isinstance(frame, bytes):
            raise Refused("expected a binary msgpack-numpy observation frame, got text")
        try:
            obs = codec.decode_msgpack(frame)
        except codec.CodecError as e:
            raise Refused(f"observation: {e}") from None
        if not isinstance(obs, dict):
            raise Refused(f"observation: expected a map, got {type(obs).__name__}")
        e = self.expects
        try:
            observation, task = self.keymap.apply(obs, e.image_size, e.proprio_dim)
        except KeyMapError as err:
            raise Refused(str(err)) from None
        t1 = time.perf_counter()
        answers = await self.upstream.sample(frame, self.samples)
        t2 = time.perf_counter()
        plans = self._plans(answers)
        try:
            reply = await self.target.steer(task, observation, plans, self.k, self.deadline_ms, episode.sent(task))
            failure = "abstained: no candidate fits the task" if reply.get("abstain") else ""
        except Exception as err:  # a steering error of any kind: the robot still gets a chunk
            log.warning("steering failed: %s: %s", type(err).__name__, err)
            reply, failure = None, f"steering failed: {err}"
        t3 = time.perf_counter()
        if failure and self.on_failure == "refuse":
            raise Refused(f"{failure} (--on-failure refuse)")
        index = 0 if failure else _sample_of(reply, plans)
        if not failure:  # the robot executes the chosen chunk; a fallback chunk is not the service's to narrate
            episode.doc = reply.get("episode", episode.doc)
        answer = dict(answers[index])
        upstream_timing = answer.get("server_timing") if isinstance(answer.get("server_timing"), dict) else {}
        answer["forewarn"] = {**_forewarn_entry(reply, index, failure, task),
                              "episode_steps": len(episode.doc.get("steps", []))}
        timing = {f"upstream_{k}": float(v) for k, v in upstream_timing.items() if isinstance(v, int | float)}
        timing.update(upstream_ms=(t2 - t1) * 1e3, steer_ms=(t3 - t2) * 1e3)
        answer["server_timing"] = timing
        body_ms = (time.perf_counter() - t0) * 1e3
        timing.update(infer_ms=body_ms, proxy_ms=body_ms - timing["upstream_ms"] - timing["steer_ms"])
        return codec.encode_msgpack(answer)

    def _plans(self, answers: list[dict]) -> np.ndarray:
        e, key = self.expects, self.keymap.actions_key
        chunks = []
        for i, a in enumerate(answers):
            chunk = a.get(key) if isinstance(a, dict) else None
            if not isinstance(chunk, np.ndarray) or chunk.dtype.kind not in "iuf":
                have = sorted(a) if isinstance(a, dict) else type(a).__name__
                raise Refused(f"upstream answer {i} has no numeric array {key!r} (it has {have}); "
                              "set the key map's 'actions'")
            if chunk.shape != (e.horizon, e.action_dim):
                raise Refused(f"upstream chunk {key!r} has shape {list(chunk.shape)}, the bundle {e.bundle_id} "
                              f"expects [{e.horizon}, {e.action_dim}] (horizon, action size): steer with a bundle "
                              "built at the robot's chunk length (forewarn bundle build)")
            chunks.append(chunk)
        plans = np.stack(chunks).astype(np.float32)
        if not np.all(np.isfinite(plans)):
            raise Refused(f"upstream chunks {key!r} hold NaN or infinite values")
        return plans


class Episode:
    """A robot connection's steering episode: the document the service last returned, restarted when the
    robot's prompt changes (openpi's reset() sends nothing over the wire; a new connection does)."""

    def __init__(self):
        self.doc: dict = {}
        self.task: str | None = None

    def sent(self, task: str) -> dict:
        if task != self.task:
            self.doc, self.task = {}, task
        return self.doc


def _sample_of(reply: dict, plans: np.ndarray) -> int:
    """Which upstream sample the chosen candidate is: its plan is a member (the medoid), else the member
    nearest to it (a mean representative)."""
    chosen = reply["candidates"][reply["chosen"]]
    members = [int(m) for m in chosen["members"]] or list(range(len(plans)))
    plan = np.asarray(reply["plan"], np.float32)
    return members[int(np.argmin(((plans[members] - plan[None]) ** 2).sum(axis=(1, 2))))]


def _forewarn_entry(reply: dict | None, index: int, failure: str, task: str) -> dict:
    candidates = reply["candidates"] if reply else []
    return {"chosen": index, "candidate": int(reply["chosen"]) if reply else -1, "task": task,
            "fallback": bool(failure), "reason": failure, "abstain": bool(reply and reply.get("abstain")),
            "narrations": [str(c["narration"]) for c in candidates],
            "p_success": [float(c["p_success"]) for c in candidates],
            "members": [len(c["members"]) for c in candidates],
            "bundle": str(reply.get("bundle", "")) if reply else ""}


async def serve_proxy(proxy: OpenpiProxy, host: str, port: int, stop: asyncio.Event) -> None:
    """Serve until `stop` is set."""
    async with serve(proxy._handler, host, port, compression=None, max_size=None,
                     process_request=proxy._process_request):
        log.info("openpi proxy on ws://%s:%d -> %s, steering with %s", host, port, ", ".join(proxy.upstream.urls),
                 proxy.target.name)
        await stop.wait()
    await proxy.upstream.close()


# ---------------------------------------------------------------- the command

def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--upstream", action="append", required=True, metavar="ws://HOST:PORT",
                   help="the robot's openpi policy server (repeat for several)")
    p.add_argument("--connections", type=int, default=1, help="connections to each upstream server (default 1)")
    p.add_argument("--steer", required=True, metavar="TARGET",
                   help="bundle:DIR (in process), http(s)://HOST:PORT or zenoh[:ENDPOINT] (a running forewarn serve)")
    p.add_argument("--keymap", default="libero",
                   help=f"observation key map: a preset {sorted(PRESETS)} or a JSON file (default libero)")
    p.add_argument("--task", help="the task when an observation carries no prompt")
    p.add_argument("--samples", type=int, default=16, help="chunks asked of the upstream per observation (N)")
    p.add_argument("--k", type=int, default=DEFAULT_K, help=f"modes to steer between (default {DEFAULT_K})")
    p.add_argument("--deadline-ms", type=float, default=2000.0, help="steering deadline per observation")
    p.add_argument("--on-failure", choices=ON_FAILURE, default="fallback",
                   help="steering error, deadline or abstention: the upstream's first chunk, or an error frame")
    p.add_argument("--upstream-timeout-s", type=float, default=30.0, help="longest wait for one upstream answer")
    p.add_argument("--host", default="0.0.0.0")
    p.add_argument("--port", type=int, default=8000)


def build(args: argparse.Namespace) -> OpenpiProxy:
    """The proxy of the command's arguments. Keys come from the environment: FOREWARN_API_KEY (robots to
    this proxy), FOREWARN_UPSTREAM_API_KEY (this proxy to the upstream), FOREWARN_STEER_API_KEY (to a
    forewarn serve)."""
    target = open_target(args.steer, os.environ.get("FOREWARN_STEER_API_KEY"), args.upstream_timeout_s)
    keymap = KeyMap.load(args.keymap, target.expects.cameras, args.task)
    upstream = Upstream(args.upstream, args.connections, os.environ.get("FOREWARN_UPSTREAM_API_KEY"),
                        args.upstream_timeout_s)
    return OpenpiProxy(upstream, target, keymap, samples=args.samples, k=args.k, deadline_ms=args.deadline_ms,
                       on_failure=args.on_failure, api_key=os.environ.get("FOREWARN_API_KEY"))


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        proxy = build(args)
    except (ValueError, OSError, ServerError, TransportError) as e:  # a bad key map or target, a target down
        print(f"forewarn openpi-proxy: {e}", file=sys.stderr)
        return 2

    async def main() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        await serve_proxy(proxy, args.host, args.port, stop)

    asyncio.run(main())
    proxy.target.close()
    return 0
