"""The zenoh frontend (docs/architecture.md), over the same engine and the same gates as HTTP.

  P/<server_id>/{steer,narrate,verify,info}  and  P/any/{...}   queryables; msgpack or JSON in (the
                                              encoding says which; without one, a payload that starts
                                              with '{' is JSON), the same out; reply_err carries the
                                              problem JSON of the HTTP API
  P/robots/<robot_id>/steer/request -> P/robots/<robot_id>/steer/result
                                              pub/sub; per robot one request runs, the newest waiting
                                              one replaces older waiting ones (which get a 409); every
                                              replica hears the request and the answers, the owner
                                              answers, a stand-in does when the owner is silent
                                              (service.ownership); each answer's attachment names the
                                              request and the replica
  P/servers/<server_id>                       liveliness token: clients discover replicas, fail over
  P/servers/<server_id>/stats                 periodic JSON stats for dashboards

Callbacks only decode, validate and submit (they never wait for the models); answers are sent from a
small thread pool when the engine's future completes. A session that fails to open is retried every
zenoh_retry_s; /readyz is 503 until it is open.
"""

from __future__ import annotations

import hashlib
import json
import logging
import re
import threading
import time
import uuid
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass

import zenoh
from forewarn_wire import codec
from forewarn_wire.zenoh_session import read_result_attachment, result_attachment
from forewarn_wire.zenoh_session import zenoh_config as session_config

from . import gates
from .engine import Engine, Job
from .errors import OwnerSilent, Problem, Superseded, error_item
from .ownership import Ownership, Pending
from .schemas import REQUEST_ID_PATTERN
from .settings import Settings

log = logging.getLogger("forewarn.zenoh")
MODEL_ENDPOINTS = ("steer", "narrate", "verify")
PROBLEM_ENCODING = zenoh.Encoding(codec.PROBLEM_JSON)
KEY_HINT = "attachment 'Bearer <key>'"


_RID = re.compile(REQUEST_ID_PATTERN)
SESSION_KEYS = ("zenoh_mode", "zenoh_listen", "zenoh_connect", "zenoh_multicast_scouting")


def zenoh_config(settings: Settings) -> zenoh.Config:
    """The service's session: FOREWARN_ZENOH_CONFIG's file when given, with the mode, endpoints and
    scouting settings on top (with a file, only those set explicitly)."""
    given = {k: getattr(settings, k) for k in SESSION_KEYS
             if settings.zenoh_config is None or k in settings.model_fields_set}
    return session_config(settings.zenoh_config, mode=given.get("zenoh_mode"), listen=given.get("zenoh_listen"),
                          connect=given.get("zenoh_connect"),
                          multicast_scouting=given.get("zenoh_multicast_scouting"))


def payload_media(encoding, payload: bytes) -> str:
    """JSON when the encoding says so, or when there is none (zenoh/bytes, as zenoh's CLI sends) and the
    payload starts with '{'; msgpack otherwise (a msgpack request, a map, never starts with '{')."""
    text = str(encoding) if encoding is not None else ""
    if text.startswith(codec.JSON):
        return codec.JSON
    if text in ("", str(zenoh.Encoding.ZENOH_BYTES)) and payload.lstrip()[:1] == b"{":
        return codec.JSON
    return codec.MSGPACK


def _problem_bytes(p: Problem, key: str, request_id: str | None) -> bytes:
    return codec.encode_json(p.to_dict(instance=key, request_id=request_id))


@dataclass(eq=False)
class _Ask:
    """A robot's pub/sub request that this replica owns."""

    robot: str
    result_key: str
    job: Job
    pending: Pending
    media: str  # the request's encoding, which the result follows


class _Robot:
    """Pub/sub state of one robot: at most one request computing and one waiting."""

    def __init__(self) -> None:
        self.running = False
        self.waiting: _Ask | None = None


class ZenohBridge:
    def __init__(self, engine: Engine, settings: Settings, session: zenoh.Session | None = None):
        self.engine, self.settings = engine, settings
        self.prefix, self.server_id = settings.zenoh_prefix, settings.server_id
        self._own_session = session is None
        self.session = session
        self.state, self.error = "idle", None
        self.mode = settings.zenoh_mode  # the configuration file's, once opened with one
        self._declared: list = []
        self._pool = ThreadPoolExecutor(max_workers=2, thread_name_prefix="forewarn-zenoh-reply")
        self._robots: dict[str, _Robot] = {}
        self._robots_lock = threading.Lock()
        self.ownership = Ownership(self.server_id, settings.takeover_margin_s, self._take_over, self._rejoin)
        self._token = None
        self._token_lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []

    # ------------------------------------------------------------ lifecycle
    def start(self) -> None:
        """Open the session and declare everything. A failure leaves HTTP serving and retries in the
        background every zenoh_retry_s; status() says why, and /readyz is 503 meanwhile."""
        if not self._open():
            self._spawn(self._retry_open, "forewarn-zenoh-retry")

    def _open(self) -> bool:
        s = self.settings
        try:
            if self.session is None:
                cfg = zenoh_config(s)
                self.mode = json.loads(cfg.get_json("mode"))
                self.session = zenoh.open(cfg)
            for scope in (self.server_id, "any"):
                for endpoint in (*MODEL_ENDPOINTS, "info"):
                    key = f"{self.prefix}/{scope}/{endpoint}"
                    self._declared.append(self.session.declare_queryable(
                        key, lambda q, e=endpoint: self._on_query(q, e), complete=True))
            robots = f"{self.prefix}/robots/*/steer"
            self._declared.append(self.session.declare_subscriber(f"{robots}/request", self._on_robot_request))
            self._declared.append(self.session.declare_subscriber(f"{robots}/result", self._on_robot_result))
            self._declared.append(self.session.liveliness().declare_subscriber(
                f"{self.prefix}/servers/*", self._on_replica, history=True))
            self._announce()
        except Exception as e:
            self.state, self.error = "failed", f"{type(e).__name__}: {e}"
            log.error("zenoh bridge failed to start: %s", self.error)
            self._undeclare()
            return False
        self.state, self.error = "open", None
        self.ownership.start()
        self._spawn(self._publish_stats, "forewarn-zenoh-stats")
        log.info("zenoh bridge open: prefix %s, server id %s, mode %s", self.prefix, self.server_id,
                 self.mode)
        return True

    def _retry_open(self) -> None:
        while not self._stop.wait(self.settings.zenoh_retry_s):
            if self._open():
                return

    def _spawn(self, target, name: str) -> None:
        t = threading.Thread(target=target, name=name, daemon=True)
        t.start()
        self._threads.append(t)

    def _undeclare(self) -> None:
        with self._token_lock:
            entities, self._token = [*self._declared, *([self._token] if self._token else [])], None
        for entity in reversed(entities):
            try:
                entity.undeclare()
            except Exception:  # the session may be closing already
                pass
        self._declared.clear()

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(2.0)
        self.ownership.close()
        self._undeclare()
        self._pool.shutdown(wait=True)
        if self._own_session and self.session is not None:
            self.session.close()
        self.state = "closed"

    # ------------------------------------------------------------ the liveliness token
    def _announce(self) -> None:
        """Declare our token: a PUT, which clears any suspicion of us (service.ownership)."""
        with self._token_lock:
            self._token = self.session.liveliness().declare_token(f"{self.prefix}/servers/{self.server_id}")
        self.ownership.announced()

    def _withdraw(self) -> None:
        with self._token_lock:
            token, self._token = self._token, None
        if token is not None:
            token.undeclare()

    def _rejoin(self, quiet_s: float) -> None:
        """We may be stale (frozen, or answered for): leave the fleet at once, so that nobody counts on
        us; hear out the backlog of what arrived meanwhile for quiet_s; then announce again. Not from
        inside a zenoh callback, which must not undeclare."""

        def run() -> None:
            self._withdraw()
            if not self._stop.wait(quiet_s):
                self._announce()

        if not self._stop.is_set():
            self._spawn(run, "forewarn-zenoh-rejoin")

    def status(self) -> dict:
        doc = {"state": self.state, "prefix": self.prefix, "server_id": self.server_id,
               "mode": self.mode}
        if self.error:
            doc["error"] = self.error
        if self.state == "open":
            try:
                info = self.session.info
                doc["peers"], doc["routers"] = len(list(info.peers_zid())), len(list(info.routers_zid()))
            except Exception:  # session closing
                pass
        return doc

    # ------------------------------------------------------------ shared decoding
    @staticmethod
    def _credentials(attachment) -> str:
        # bytes as they came (surrogateescape): check_api_key encodes them back unchanged
        return attachment.to_bytes().decode("utf-8", "surrogateescape") if attachment is not None else ""

    def _job(self, endpoint: str, payload: bytes, content_type: str, attachment, received: float,
             default_id: str | None = None) -> Job:
        gates.check_api_key(self.settings, self._credentials(attachment), KEY_HINT)
        gates.require_ready(self.engine)
        if not payload:
            raise Problem(422, "validation-error", "empty payload; send a msgpack request",
                          [error_item(["body"], "empty")])
        return gates.admit(self.engine, self.settings, endpoint, payload, content_type, transport="zenoh",
                           received=received, given_id=None, default_id=default_id or uuid.uuid4().hex)

    # ------------------------------------------------------------ queryables
    def _on_query(self, query: zenoh.Query, endpoint: str) -> None:
        received = time.perf_counter()
        key = str(query.key_expr)
        payload = query.payload.to_bytes() if query.payload is not None else b""
        content_type = payload_media(query.encoding, payload)
        try:
            if endpoint == "info":
                doc = gates.info(self.engine, self.settings, self, self._credentials(query.attachment), KEY_HINT)
                self._reply(query, key, endpoint, received, doc, content_type)
                return
            job = self._job(endpoint, payload, content_type, query.attachment, received)
            future = self.engine.submit(job)
        except Problem as p:
            self._reply_problem(query, key, endpoint, received, p, None)
            return
        except Exception as e:  # the bridge keeps serving whatever a payload does
            log.exception("zenoh query on %s", key)
            self._reply_problem(query, key, endpoint, received, Problem(500, "internal-error", str(e)), None)
            return
        future.add_done_callback(lambda f: self._pool.submit(self._answer, query, key, endpoint, received, job, f,
                                                             content_type))

    def _answer(self, query, key, endpoint, received, job: Job, future: Future, content_type: str) -> None:
        error = future.exception()
        if error is None:
            self._reply(query, key, endpoint, received, future.result(), content_type)
        else:
            p = error if isinstance(error, Problem) else Problem(500, "internal-error", str(error))
            self._reply_problem(query, key, endpoint, received, p, job.request_id)

    def _reply(self, query, key, endpoint, received, doc: dict, content_type: str) -> None:
        try:
            query.reply(key, codec.encode(doc, content_type), encoding=zenoh.Encoding(content_type))
        finally:
            query.drop()  # tells the getter that no more replies come
        self.engine.metrics.observe_request(endpoint, 200, "zenoh", time.perf_counter() - received)

    def _reply_problem(self, query, key, endpoint, received, p: Problem, request_id: str | None) -> None:
        try:
            query.reply_err(_problem_bytes(p, key, request_id), encoding=PROBLEM_ENCODING)
        finally:
            query.drop()
        self.engine.metrics.observe_request(endpoint, p.status, "zenoh", time.perf_counter() - received)

    # ------------------------------------------------------------ pub/sub
    def _on_replica(self, sample: zenoh.Sample) -> None:
        server = str(sample.key_expr).rsplit("/", 1)[-1]
        if sample.kind == zenoh.SampleKind.PUT:
            self.ownership.joined(server)
        else:
            self.ownership.left(server)

    def _tracking(self, key: str, payload: bytes, media: str) -> tuple[str, float]:
        """The request id and deadline (ms) that every replica derives alike from a request: the body's
        (when valid), else a hash of the request and the default deadline."""
        try:
            body = codec.decode(payload, media)
        except codec.CodecError:
            body = None
        body = body if isinstance(body, dict) else {}
        rid = body.get("request_id")
        if not (isinstance(rid, str) and _RID.match(rid)):
            rid = hashlib.sha256(key.encode() + b"\0" + payload).hexdigest()[:32]
        deadline = body.get("deadline_ms")
        if isinstance(deadline, bool) or not isinstance(deadline, int | float) or not 0 < deadline < float("inf"):
            deadline = self.settings.default_deadline_ms
        return rid, min(deadline, self.settings.max_deadline_ms)

    def _on_robot_request(self, sample: zenoh.Sample) -> None:
        received = time.perf_counter()
        key = str(sample.key_expr)
        robot = key.split("/")[-3]
        payload = sample.payload.to_bytes()
        media = payload_media(sample.encoding, payload)
        rid, deadline_ms = self._tracking(key, payload, media)
        pending = self.ownership.track(rid, robot, received + deadline_ms / 1000)
        if pending.rank != 0 or pending.answered_by is not None:
            return  # another replica owns it (ownership answers for it if it stays silent), or answered it
        result_key = f"{self.prefix}/robots/{robot}/steer/result"
        try:
            job = self._job("steer", payload, media, sample.attachment, received, default_id=rid)
        except Problem as p:
            self._publish_problem(result_key, p, pending, received)
            return
        except Exception as e:
            log.exception("zenoh robot request on %s", key)
            self._publish_problem(result_key, Problem(500, "internal-error", str(e)), pending, received)
            return
        ask = _Ask(robot, result_key, job, pending, media)
        with self._robots_lock:
            state = self._robots.setdefault(robot, _Robot())
            if state.running:
                replaced, state.waiting = state.waiting, ask  # newest wins
                if replaced is not None:
                    self.engine.metrics.superseded.inc()
                    self._publish_problem(result_key, Superseded(job.request_id), replaced.pending,
                                          replaced.job.received)
                return
            state.running = True
        self._run_robot_job(ask)

    def _run_robot_job(self, ask: _Ask) -> None:
        try:
            future = self.engine.submit(ask.job)
        except Problem as p:
            self._publish_problem(ask.result_key, p, ask.pending, ask.job.received)
            self._next_robot_job(ask.robot)
            return
        future.add_done_callback(lambda f: self._pool.submit(self._robot_done, ask, f))

    def _robot_done(self, ask: _Ask, future: Future) -> None:
        error = future.exception()
        if error is None:
            self._publish(ask.result_key, codec.encode(future.result(), ask.media), ask.media, ask.pending, 200,
                          ask.job.received)
        else:
            p = error if isinstance(error, Problem) else Problem(500, "internal-error", str(error))
            self._publish_problem(ask.result_key, p, ask.pending, ask.job.received)
        self._next_robot_job(ask.robot)

    def _next_robot_job(self, robot: str) -> None:
        with self._robots_lock:
            state = self._robots[robot]
            waiting, state.waiting = state.waiting, None
            state.running = waiting is not None
        if waiting is not None:
            self._run_robot_job(waiting)

    def _publish_problem(self, key: str, p: Problem, pending: Pending, received: float) -> None:
        self._publish(key, _problem_bytes(p, key, pending.request_id), codec.PROBLEM_JSON, pending, p.status,
                      received)

    def _publish(self, key: str, data: bytes, media: str, pending: Pending, status: int, received: float) -> None:
        """The owner's answer, unless a stand-in is due to answer instead (service.ownership)."""
        if not self.ownership.may_answer(pending):
            self.engine.metrics.takeovers.labels("left").inc()
            log.warning("left request %s of robot %s to a stand-in: answered %s", pending.request_id,
                        pending.robot, "elsewhere" if pending.answered_by else "too late or while suspected")
            return
        self._put(key, data, media, pending, status, received)

    def _put(self, key: str, data: bytes, media: str, pending: Pending, status: int, received: float) -> None:
        try:
            self.session.put(key, data, encoding=zenoh.Encoding(media),
                             attachment=result_attachment(pending.request_id, self.server_id))
        except Exception:  # session closing
            log.warning("could not publish on %s", key)
        self.ownership.answered(pending.request_id, self.server_id)
        self.engine.metrics.observe_request("steer", status, "zenoh-pubsub", time.perf_counter() - received)

    def _on_robot_result(self, sample: zenoh.Sample) -> None:
        tag = read_result_attachment(sample.attachment)
        if isinstance(tag.get("request_id"), str) and isinstance(tag.get("server_id"), str):
            self.ownership.answered(tag["request_id"], tag["server_id"])

    def _take_over(self, pending: Pending) -> None:
        """Our turn came for a request nobody answered: the robot gets a 504 rather than silence."""
        key = f"{self.prefix}/robots/{pending.robot}/steer/result"
        problem = OwnerSilent(pending.owner)
        log.warning("answering request %s of robot %s for %s, silent past its deadline", pending.request_id,
                    pending.robot, pending.owner)
        self.engine.metrics.takeovers.labels("answered").inc()
        self._put(key, _problem_bytes(problem, key, pending.request_id), codec.PROBLEM_JSON, pending, 504,
                  time.perf_counter())

    # ------------------------------------------------------------ stats
    def _publish_stats(self) -> None:
        key = f"{self.prefix}/servers/{self.server_id}/stats"
        while not self._stop.wait(self.settings.stats_interval_s):
            try:
                doc = {"server_id": self.server_id, **self.engine.metrics.snapshot(decisions=False)}
                doc.pop("recent", None)
                self.session.put(key, codec.encode_json(doc), encoding=zenoh.Encoding(codec.JSON))
            except Exception:
                if self._stop.is_set():
                    return
                log.warning("could not publish stats on %s", key)
