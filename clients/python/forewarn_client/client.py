"""The thin robot client: the same methods over HTTP and zenoh, timeouts, retries on 429/503 that
honour Retry-After, and failover between replicas (a list of URLs, or the servers that zenoh's
liveliness tokens announce)."""

from __future__ import annotations

import json
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Protocol

import httpx
import numpy as np
from forewarn_wire import codec
from forewarn_wire.zenoh_session import read_result_attachment, zenoh_config

RETRYABLE = (429, 503)
NO_PUBSUB = "pub/sub needs a zenoh client (Client.zenoh(...))"
DEADLINE_GRACE_S = 0.5  # an attempt waits this long past the request's deadline for the server's own 504
SEEN_RESULTS = 4096  # request ids a result subscriber remembers, to drop a second result for one request


class ServerError(Exception):
    """The server answered with a problem document (RFC 7807)."""

    def __init__(self, status: int, problem: dict, retry_after: float | None = None, server: str = ""):
        self.status, self.problem, self.retry_after, self.server = status, problem, retry_after, server
        detail = problem.get("detail") or problem.get("title") or ""
        super().__init__(f"{status} from {server}: {detail}")

    @property
    def errors(self) -> list[dict]:
        return self.problem.get("errors", [])


class TransportError(Exception):
    """No answer: connection refused or reset, timeout, or no zenoh server replied."""


def _retry_after(value: str | None) -> float | None:
    try:
        return max(0.0, float(value)) if value is not None else None
    except ValueError:
        return None


def _result_tag(attachment) -> str | None:
    rid = read_result_attachment(attachment).get("request_id")
    return rid if isinstance(rid, str) else None


def _problem_from_bytes(data: bytes) -> dict:
    try:
        doc = json.loads(data)
        return doc if isinstance(doc, dict) else {"detail": str(doc)}
    except (ValueError, UnicodeDecodeError):
        return {"detail": data[:200].decode("utf-8", "replace")}


class _HttpTarget:
    def __init__(self, base_url: str, api_key: str | None, timeout_s: float, encoding: str):
        self.name = base_url.rstrip("/")
        self.media = codec.MSGPACK if encoding == "msgpack" else codec.JSON
        headers = {"Accept": self.media}
        if api_key:
            headers["Authorization"] = f"Bearer {api_key}"
        self._http = httpx.Client(base_url=self.name, timeout=timeout_s, headers=headers)

    def call(self, endpoint: str, body: dict | None, timeout_s: float, retry: bool = False) -> dict:
        try:
            if body is None:
                r = self._http.get(f"/{endpoint}", timeout=timeout_s)
            else:
                r = self._http.post(f"/{endpoint}", content=codec.encode(body, self.media),
                                    headers={"Content-Type": self.media}, timeout=timeout_s)
        except httpx.TransportError as e:  # connect, read, write, pool errors and timeouts
            raise TransportError(f"{self.name}: {type(e).__name__}: {e}") from e
        if r.status_code >= 400:
            raise ServerError(r.status_code, _problem_from_bytes(r.content), _retry_after(r.headers.get("retry-after")),
                              self.name)
        return codec.decode(r.content, r.headers.get("content-type"))

    def close(self) -> None:
        self._http.close()


class _ZenohTarget:
    def __init__(self, session, prefix: str, scope: str, api_key: str | None):
        self.session, self.prefix, self.scope = session, prefix, scope
        self.name = f"zenoh:{prefix}/{scope}"
        self.attachment = f"Bearer {api_key}".encode() if api_key else None

    def call(self, endpoint: str, body: dict | None, timeout_s: float, retry: bool = False) -> dict:
        """`retry` on the shared key P/any asks every replica (the first answer wins): the replica that
        zenoh routes P/any to may be the one that did not answer."""
        import zenoh

        key = f"{self.prefix}/{self.scope}/{endpoint}"
        kwargs: dict[str, Any] = {"timeout": timeout_s, "attachment": self.attachment}
        if retry and self.scope == "any":  # every replica; no consolidation, which would wait for them all
            kwargs.update(target=zenoh.QueryTarget.ALL_COMPLETE, consolidation=zenoh.ConsolidationMode.NONE)
        if body is not None:
            kwargs.update(payload=codec.encode_msgpack(body), encoding=zenoh.Encoding(codec.MSGPACK))
        try:
            replies = self.session.get(key, **kwargs)
            for reply in replies:
                if reply.ok is not None:
                    sample = reply.ok
                    return codec.decode(sample.payload.to_bytes(), str(sample.encoding))
                data = reply.err.payload.to_bytes()
                if not str(reply.err.encoding).startswith(codec.PROBLEM_JSON):  # zenoh's own, e.g. "Timeout"
                    raise TransportError(f"{key}: {data[:200].decode('utf-8', 'replace')} after {timeout_s:g} s")
                problem = _problem_from_bytes(data)
                status = int(problem.get("status", 500))
                raise ServerError(status, problem, 1.0 if status in RETRYABLE else None, self.name)
        except zenoh.ZError as e:
            raise TransportError(f"{key}: {e}") from e
        raise TransportError(f"{key}: no reply within {timeout_s:g} s (no live server?)")

    def close(self) -> None:
        pass


class Transport(Protocol):
    """Where a Client's calls go: the servers in the order to try them, and zenoh's pub/sub."""

    kind: str  # "http" or "zenoh"

    def candidates(self) -> list:
        """Targets with call(endpoint, body, timeout_s, retry), the preferred one first."""

    def fail_over(self) -> None:
        """Prefer the next server from now on."""

    def live_servers(self) -> list[str]: ...

    def health(self, timeout_s: float) -> dict: ...

    def publish(self, key: str, body: dict) -> None: ...

    def subscribe(self, key: str, handle: Callable): ...

    def close(self) -> None: ...


class HttpTransport:
    """A list of server URLs; the preferred one first, failing over in turn."""

    kind = "http"

    def __init__(self, urls: Sequence[str], api_key: str | None, timeout_s: float, encoding: str):
        if not urls:
            raise ValueError("servers: give at least one URL")
        self._targets = [_HttpTarget(u, api_key, timeout_s, encoding) for u in urls]
        self._preferred = 0

    def candidates(self) -> list[_HttpTarget]:
        return self._targets[self._preferred:] + self._targets[:self._preferred]

    def fail_over(self) -> None:
        self._preferred = (self._preferred + 1) % len(self._targets)

    def live_servers(self) -> list[str]:
        return [t.name for t in self._targets]

    def health(self, timeout_s: float) -> dict:
        """Liveness and readiness of the preferred server."""
        target = self.candidates()[0]
        try:
            target.call("healthz", None, timeout_s)
        except (ServerError, TransportError) as e:
            return {"server": target.name, "live": False, "ready": False, "error": str(e)}
        try:
            ready = target.call("readyz", None, timeout_s)
            return {"server": target.name, "live": True, "ready": True, "status": ready}
        except ServerError as e:
            return {"server": target.name, "live": True, "ready": False, "status": e.problem}
        except TransportError as e:
            return {"server": target.name, "live": False, "ready": False, "error": str(e)}

    def publish(self, key: str, body: dict) -> None:
        raise RuntimeError(NO_PUBSUB)

    def subscribe(self, key: str, handle: Callable):
        raise RuntimeError(NO_PUBSUB)

    def close(self) -> None:
        for t in self._targets:
            t.close()


class ZenohTransport:
    """A zenoh session: the servers its liveliness tokens announce (or one server id, or P/any)."""

    kind = "zenoh"

    def __init__(self, session, own_session: bool, prefix: str, server_id: str | None, api_key: str | None):
        self.session, self._own_session = session, own_session
        self.prefix, self.server_id, self.api_key = prefix.strip("/"), server_id, api_key
        self._preferred = 0
        self._live: set[str] = set()
        self._live_lock = threading.Lock()
        self._declared: list = []
        if server_id is None:
            self._declared.append(session.liveliness().declare_subscriber(
                f"{self.prefix}/servers/*", self._on_liveliness, history=True))

    def _on_liveliness(self, sample) -> None:
        import zenoh

        server = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._live_lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._live.add(server)
            else:
                self._live.discard(server)

    def live_servers(self) -> list[str]:
        with self._live_lock:
            return sorted(self._live)

    def candidates(self) -> list[_ZenohTarget]:
        if self.server_id is not None:
            return [_ZenohTarget(self.session, self.prefix, self.server_id, self.api_key)]
        live = self.live_servers()
        if not live:
            return [_ZenohTarget(self.session, self.prefix, "any", self.api_key)]
        start = self._preferred % len(live)
        return [_ZenohTarget(self.session, self.prefix, s, self.api_key) for s in live[start:] + live[:start]]

    def fail_over(self) -> None:
        self._preferred += 1

    def health(self, timeout_s: float) -> dict:
        """The live servers, and whether one of them answers `info` (it declares its queryables only
        once ready)."""
        live = self.live_servers()
        try:
            self.candidates()[0].call("info", None, timeout_s)
            return {"servers": live, "live": bool(live), "ready": True}
        except (ServerError, TransportError) as e:
            return {"servers": live, "live": bool(live), "ready": False, "error": str(e)}

    def publish(self, key: str, body: dict) -> None:
        import zenoh

        self.session.put(f"{self.prefix}/{key}", codec.encode_msgpack(body), encoding=zenoh.Encoding(codec.MSGPACK),
                         attachment=f"Bearer {self.api_key}".encode() if self.api_key else None)

    def subscribe(self, key: str, handle: Callable):
        sub = self.session.declare_subscriber(f"{self.prefix}/{key}", handle)
        self._declared.append(sub)
        return sub

    def close(self) -> None:
        for entity in self._declared:
            try:
                entity.undeclare()
            except Exception:  # session already closed
                pass
        self._declared.clear()
        if self._own_session and self.session is not None:
            self.session.close()
            self.session = None


def _as_observation(observation: dict) -> dict:
    images = {cam: np.asarray(img, dtype=np.uint8) for cam, img in observation["images"].items()}
    return {"images": images, "proprio": np.asarray(observation["proprio"], dtype=np.float32)}


def _drop_none(d: dict) -> dict:
    return {k: v for k, v in d.items() if v is not None}


class Client:
    """Client("http://robot-server:8000") or Client(["http://a:8000", "http://b:8000"]) for HTTP;
    Client.zenoh(connect=["tcp/host:7447"]) for zenoh. Every method answers the service's response
    document as a dict (arrays as numpy with msgpack, lists with JSON) or raises ServerError /
    TransportError once the retries are spent. The transport knows the servers; the client retries
    and fails over between them."""

    def __init__(self, servers: str | Sequence[str] = "http://127.0.0.1:8000", *, api_key: str | None = None,
                 timeout_s: float = 30.0, retries: int = 3, encoding: str = "msgpack", backoff_s: float = 0.1,
                 max_wait_s: float = 5.0, transport: Transport | None = None):
        if encoding not in ("msgpack", "json"):
            raise ValueError("encoding must be 'msgpack' or 'json'")
        urls = [servers] if isinstance(servers, str) else list(servers)
        self.transport = transport or HttpTransport(urls, api_key, timeout_s, encoding)
        self.timeout_s, self.retries, self.backoff_s, self.max_wait_s = timeout_s, retries, backoff_s, max_wait_s
        # what request() had to do; duplicates: pub/sub results dropped as a second answer to one request
        self.counters = {"requests": 0, "retries": 0, "failovers": 0, "duplicates": 0}
        self._count_lock = threading.Lock()

    def _count(self, name: str) -> None:
        with self._count_lock:
            self.counters[name] += 1

    @classmethod
    def zenoh(cls, connect: Sequence[str] = (), *, listen: Sequence[str] = (), mode: str | None = None,
              prefix: str = "forewarn", server_id: str | None = None, multicast_scouting: bool | None = None,
              config: str | Path | None = None, session=None, api_key: str | None = None, timeout_s: float = 30.0,
              retries: int = 3, backoff_s: float = 0.1, max_wait_s: float = 5.0) -> Client:
        """A zenoh client. With server_id=None it follows the liveliness tokens P/servers/*, sends to
        one live server and fails over to the next; with no live token known it asks P/any/...;
        server_id="any" always asks P/any/... (a retry asks every replica). `config` is a zenoh JSON5
        file (TLS, mutual TLS, ...) that the other arguments override where given; without it the mode
        is peer and multicast scouting is on only when no endpoint to connect to is given."""
        import zenoh

        own = session is None
        if own:
            if config is None:
                mode = mode or "peer"
                multicast_scouting = (not connect) if multicast_scouting is None else multicast_scouting
            session = zenoh.open(zenoh_config(config, mode=mode, listen=listen, connect=connect,
                                              multicast_scouting=multicast_scouting))
        return cls(timeout_s=timeout_s, retries=retries, backoff_s=backoff_s, max_wait_s=max_wait_s,
                   transport=ZenohTransport(session, own, prefix, server_id, api_key))

    # ------------------------------------------------------------ replicas
    def live_servers(self) -> list[str]:
        """Server ids announced by liveliness tokens (zenoh), or the configured URLs (HTTP)."""
        return self.transport.live_servers()

    def wait_for_servers(self, count: int = 1, timeout_s: float = 10.0) -> list[str]:
        """Block until at least `count` servers are live (zenoh) or the timeout passes."""
        end = time.monotonic() + timeout_s
        while len(self.live_servers()) < count and time.monotonic() < end:
            time.sleep(0.02)
        return self.live_servers()

    def _fail_over(self) -> None:
        self._count("failovers")
        self.transport.fail_over()

    # ------------------------------------------------------------ calls
    def request(self, endpoint: str, body: dict | None = None) -> dict:
        """One call with retries: 429 and 503 wait Retry-After (503 first tries another replica),
        transport errors move to the next replica; other errors raise at once. A body's deadline_ms
        bounds the whole call: each attempt carries the time that is left and waits at most that (plus
        DEADLINE_GRACE_S for the server's 504), and no attempt starts after the deadline."""
        last: Exception | None = None
        self._count("requests")
        deadline_ms = body.get("deadline_ms") if body else None
        end = time.monotonic() + deadline_ms / 1000 if deadline_ms else None
        for attempt in range(self.retries + 1):
            if attempt:
                self._count("retries")
            timeout_s = self.timeout_s
            if end is not None:
                left = end - time.monotonic()
                if left <= 0:
                    break
                body, timeout_s = {**body, "deadline_ms": left * 1000}, min(timeout_s, left + DEADLINE_GRACE_S)
            candidates = self.transport.candidates()
            try:
                return candidates[0].call(endpoint, body, timeout_s, retry=bool(attempt))
            except ServerError as e:
                if e.status not in RETRYABLE:
                    raise
                last = e
                if e.status == 503 and len(candidates) > 1:
                    self._fail_over()
                    continue
                wait = e.retry_after if e.retry_after is not None else self.backoff_s * 2 ** attempt
            except TransportError as e:
                last = e
                self._fail_over()
                if len(candidates) > 1:
                    continue
                wait = self.backoff_s * 2 ** attempt
            if attempt < self.retries:
                left = end - time.monotonic() if end is not None else self.max_wait_s
                time.sleep(max(0.0, min(wait, self.max_wait_s, left)))
        if end is not None and time.monotonic() >= end and not isinstance(last, ServerError):
            raise TransportError(f"{endpoint}: no answer within the deadline of {deadline_ms:g} ms ({last})") from last
        assert last is not None
        raise last

    def steer(self, task: str, observation: dict, plans, k: int | None = None, deadline_ms: float | None = None,
              request_id: str | None = None, return_plans: bool = True, return_latents: bool = False,
              episode: dict | None = None) -> dict:
        """`episode`: {} to start one, then the answer's `episode` after executing its chosen plan (the
        service keeps no memory of it); None decides on this observation alone."""
        body = _drop_none({"task": task, "observation": _as_observation(observation),
                           "plans": np.asarray(plans, dtype=np.float32), "k": k, "deadline_ms": deadline_ms,
                           "request_id": request_id, "episode": episode})
        if not return_plans or return_latents:
            body["return"] = {"plans": return_plans, "latents": return_latents}
        return self.request("steer", body)

    def narrate(self, observation: dict, plans, deadline_ms: float | None = None,
                request_id: str | None = None) -> dict:
        return self.request("narrate", _drop_none({"observation": _as_observation(observation),
                                                   "plans": np.asarray(plans, dtype=np.float32),
                                                   "deadline_ms": deadline_ms, "request_id": request_id}))

    def verify(self, task: str, *, observation: dict | None = None, plans=None, narrations: Sequence[str] | None = None,
               deadline_ms: float | None = None, request_id: str | None = None) -> dict:
        body = _drop_none({"task": task, "deadline_ms": deadline_ms, "request_id": request_id,
                           "narrations": list(narrations) if narrations is not None else None})
        if observation is not None or plans is not None:
            body["observation"] = _as_observation(observation)
            body["plans"] = np.asarray(plans, dtype=np.float32)
        return self.request("verify", body)

    def info(self) -> dict:
        return self.request("info")

    def health(self) -> dict:
        """HTTP: liveness and readiness of the preferred server. zenoh: the live servers, and whether
        one of them answers `info`."""
        return self.transport.health(self.timeout_s)

    # ------------------------------------------------------------ zenoh pub/sub
    def publish_steer(self, robot_id: str, task: str, observation: dict, plans, **fields) -> None:
        """Fire a steer request on P/robots/<robot_id>/steer/request (zenoh only); results arrive on
        the subscriber of `on_steer_result`. The newest waiting request per robot wins."""
        body = _drop_none({"task": task, "observation": _as_observation(observation),
                           "plans": np.asarray(plans, dtype=np.float32), **fields})
        self.transport.publish(f"robots/{robot_id}/steer/request", body)

    def on_steer_result(self, robot_id: str, callback: Callable[[dict | None, ServerError | None], None]):
        """Call callback(result, None) for each result, or callback(None, ServerError) for a problem
        (409: superseded by a newer request; 504: not answered within its deadline). Each request gets
        one call: a second result for the same request id (a replica that took over from a stalled
        owner answering alongside it) is dropped and counted in counters["duplicates"]."""
        seen: OrderedDict[str, None] = OrderedDict()
        lock = threading.Lock()

        def handle(sample) -> None:
            data, encoding = sample.payload.to_bytes(), str(sample.encoding)
            tag = _result_tag(sample.attachment)
            if tag:
                with lock:
                    if tag in seen:
                        self._count("duplicates")
                        return
                    seen[tag] = None
                    if len(seen) > SEEN_RESULTS:
                        seen.popitem(last=False)
            if encoding.startswith(codec.PROBLEM_JSON):
                problem = _problem_from_bytes(data)
                callback(None, ServerError(int(problem.get("status", 500)), problem, server="zenoh-pubsub"))
            else:
                callback(codec.decode(data, encoding), None)

        return self.transport.subscribe(f"robots/{robot_id}/steer/result", handle)

    # ------------------------------------------------------------ lifetime
    def close(self) -> None:
        self.transport.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
