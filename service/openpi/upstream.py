"""The robot's own openpi policy servers, as the proxy's source of candidate chunks: several
connections to each (openpi's server answers one frame at a time per connection and runs its policy
on its event loop, so extra connections to one server only help a server that infers off its loop;
several servers do), the metadata frame each sends on connect, and N answers to one observation frame,
shared out over the connections that are up. Nothing here waits without a timeout."""

from __future__ import annotations

import asyncio
import logging
from dataclasses import dataclass, field

import websockets
from forewarn_wire import codec
from websockets.asyncio.client import ClientConnection, connect

log = logging.getLogger("forewarn.openpi.upstream")


class UpstreamError(Exception):
    """The upstream answered an error frame (text, then close 1011): `text` is what it sent."""

    def __init__(self, text: str, url: str):
        super().__init__(f"{url}: {text}")
        self.text, self.url = text, url


class UpstreamUnavailable(Exception):
    """No upstream connection could deliver: refused, closed, or silent past the timeout."""


@dataclass
class _Slot:
    url: str
    ws: ClientConnection | None = None
    metadata: dict = field(default_factory=dict)


class Upstream:
    def __init__(self, urls: list[str], connections: int = 1, api_key: str | None = None, timeout_s: float = 30.0):
        if not urls:
            raise ValueError("upstream: give at least one openpi server (--upstream ws://HOST:PORT)")
        if connections < 1:
            raise ValueError("upstream: --connections must be at least 1")
        self.urls = [u if u.startswith(("ws://", "wss://")) else f"ws://{u}" for u in urls]
        self.timeout_s = timeout_s
        self._headers = {"Authorization": f"Api-Key {api_key}"} if api_key else None
        self._slots = [_Slot(u) for u in self.urls for _ in range(connections)]
        self._lock = asyncio.Lock()  # one observation's samples at a time

    async def _connect(self, slot: _Slot) -> None:
        try:
            ws = await asyncio.wait_for(connect(slot.url, compression=None, max_size=None,
                                                additional_headers=self._headers, open_timeout=self.timeout_s),
                                        self.timeout_s)
            metadata = codec.decode_msgpack(await asyncio.wait_for(ws.recv(), self.timeout_s))
            slot.metadata = metadata if isinstance(metadata, dict) else {"upstream": metadata}
            slot.ws = ws
        except (OSError, TimeoutError, websockets.WebSocketException, codec.CodecError) as e:
            log.warning("upstream %s: cannot connect: %s", slot.url, e)
            slot.ws = None

    async def _live(self) -> list[_Slot]:
        """The slots that are connected, reconnecting the others first."""
        await asyncio.gather(*(self._connect(s) for s in self._slots if s.ws is None))
        live = [s for s in self._slots if s.ws is not None]
        if not live:
            raise UpstreamUnavailable(f"no openpi policy server answers at {', '.join(self.urls)}")
        return live

    async def metadata(self) -> dict:
        """The first live upstream's metadata frame; without waiting for a sampling in progress unless
        no connection is up."""
        live = [s for s in self._slots if s.ws is not None]
        if live:
            return dict(live[0].metadata)
        async with self._lock:
            return dict((await self._live())[0].metadata)

    async def sample(self, frame: bytes, n: int) -> list[dict]:
        """N decoded answers to one observation frame (the robot's bytes, forwarded as they came). A
        connection lost on the way is reconnected once; its chunks go to the connections that are up."""
        async with self._lock:
            answers: list[dict | None] = [None] * n
            todo = list(range(n - 1, -1, -1))  # popped from the end: answer 0 is asked for first
            failure: list[Exception] = []

            async def work(slot: _Slot) -> None:
                while todo and not failure:
                    i = todo.pop()
                    try:
                        await slot.ws.send(frame)
                        reply = await asyncio.wait_for(slot.ws.recv(), self.timeout_s)
                    except (OSError, TimeoutError, websockets.WebSocketException) as e:
                        todo.append(i)
                        log.warning("upstream %s: connection lost: %s", slot.url, e or type(e).__name__)
                        await self._drop(slot)
                        return
                    if isinstance(reply, str):  # openpi's error frame; the server closes with 1011 next
                        failure.append(UpstreamError(reply, slot.url))
                        await self._drop(slot)
                        return
                    try:
                        answers[i] = codec.decode_msgpack(reply)
                    except codec.CodecError as e:
                        failure.append(UpstreamError(f"undecodable answer: {e}", slot.url))
                        return

            for _ in range(2):
                await asyncio.gather(*(work(s) for s in await self._live()))
                if failure:
                    raise failure[0]
                if not todo:
                    return answers
            raise UpstreamUnavailable(f"the openpi policy servers keep dropping the connection with {len(todo)} of "
                                      f"{n} chunks unanswered ({', '.join(self.urls)})")

    async def _drop(self, slot: _Slot) -> None:
        ws, slot.ws = slot.ws, None
        if ws is not None:
            try:
                await asyncio.wait_for(ws.close(), 1.0)
            except (OSError, TimeoutError, websockets.WebSocketException):
                pass

    async def close(self) -> None:
        for slot in self._slots:
            if slot.ws is not None:
                await self._drop(slot)
