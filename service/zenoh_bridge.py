"""The zenoh frontend (docs/architecture.md), over the same engine and the same gates as HTTP.

  P/<server_id>/{steer,narrate,verify,info}  and  P/any/{...}   queryables; msgpack in and out (JSON
                                              when the query's encoding says so); reply_err carries the
                                              problem JSON of the HTTP API
  P/robots/<robot_id>/steer/request -> P/robots/<robot_id>/steer/result
                                              pub/sub; per robot one request runs, the newest waiting
                                              one replaces older waiting ones; every replica hears the
                                              request, the one that owns the robot (rendezvous hash over
                                              the live replicas' tokens) answers it
  P/servers/<server_id>                       liveliness token: clients discover replicas, fail over
  P/servers/<server_id>/stats                 periodic JSON stats for dashboards

Callbacks only decode, validate and submit (they never wait for the models); answers are sent from a
small thread pool when the engine's future completes.
"""

from __future__ import annotations

import hashlib
import json
import logging
import threading
import time
import uuid
from concurrent.futures import Future, ThreadPoolExecutor

import zenoh
from forewarn_client import codec

from . import gates
from .engine import Engine, Job
from .errors import Problem, error_item
from .settings import Settings

log = logging.getLogger("forewarn.zenoh")
MODEL_ENDPOINTS = ("steer", "narrate", "verify")
PROBLEM_ENCODING = zenoh.Encoding(codec.PROBLEM_JSON)
KEY_HINT = "attachment 'Bearer <key>'"


def zenoh_config(mode: str, listen: list[str], connect: list[str], multicast_scouting: bool) -> zenoh.Config:
    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps(mode))
    cfg.insert_json5("scouting/multicast/enabled", json.dumps(multicast_scouting))
    if listen:
        cfg.insert_json5("listen/endpoints", json.dumps(listen))
    if connect:
        cfg.insert_json5("connect/endpoints", json.dumps(connect))
    return cfg


def _problem_bytes(p: Problem, key: str, request_id: str | None) -> bytes:
    return codec.encode_json(p.to_dict(instance=key, request_id=request_id))


class _Robot:
    """Pub/sub state of one robot: at most one request computing and one waiting."""

    def __init__(self) -> None:
        self.running = False
        self.waiting: Job | None = None


class ZenohBridge:
    def __init__(self, engine: Engine, settings: Settings, session: zenoh.Session | None = None):
        self.engine, self.settings = engine, settings
        self.prefix, self.server_id = settings.zenoh_prefix, settings.server_id
        self._own_session = session is None
        self.session = session
        self.state, self.error = "idle", None
        self._declared: list = []
        self._pool = ThreadPoolExecutor(max_workers=2, thread_name_prefix="forewarn-zenoh-reply")
        self._robots: dict[str, _Robot] = {}
        self._robots_lock = threading.Lock()
        self._replicas = {self.server_id}  # live server ids, from the liveliness tokens
        self._stop = threading.Event()
        self._stats_thread: threading.Thread | None = None

    # ------------------------------------------------------------ lifecycle
    def start(self) -> None:
        """Open the session and declare everything. A failure leaves HTTP serving; status() says why."""
        s = self.settings
        try:
            if self.session is None:
                self.session = zenoh.open(zenoh_config(s.zenoh_mode, s.zenoh_listen, s.zenoh_connect,
                                                       s.zenoh_multicast_scouting))
            for scope in (self.server_id, "any"):
                for endpoint in (*MODEL_ENDPOINTS, "info"):
                    key = f"{self.prefix}/{scope}/{endpoint}"
                    self._declared.append(self.session.declare_queryable(
                        key, lambda q, e=endpoint: self._on_query(q, e), complete=True))
            self._declared.append(self.session.declare_subscriber(f"{self.prefix}/robots/*/steer/request",
                                                                  self._on_robot_request))
            self._declared.append(self.session.liveliness().declare_token(f"{self.prefix}/servers/{self.server_id}"))
            self._declared.append(self.session.liveliness().declare_subscriber(
                f"{self.prefix}/servers/*", self._on_replica, history=True))
        except Exception as e:
            self.state, self.error = "failed", f"{type(e).__name__}: {e}"
            log.error("zenoh bridge failed to start: %s", self.error)
            return
        self.state = "open"
        self._stats_thread = threading.Thread(target=self._publish_stats, name="forewarn-zenoh-stats", daemon=True)
        self._stats_thread.start()
        log.info("zenoh bridge open: prefix %s, server id %s, mode %s", self.prefix, self.server_id, s.zenoh_mode)

    def close(self) -> None:
        self._stop.set()
        if self._stats_thread is not None:
            self._stats_thread.join(2.0)
        for entity in reversed(self._declared):
            try:
                entity.undeclare()
            except Exception:  # the session may be closing already
                pass
        self._declared.clear()
        self._pool.shutdown(wait=True)
        if self._own_session and self.session is not None:
            self.session.close()
        self.state = "closed"

    def status(self) -> dict:
        doc = {"state": self.state, "prefix": self.prefix, "server_id": self.server_id,
               "mode": self.settings.zenoh_mode}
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

    def _job(self, endpoint: str, payload: bytes, content_type: str, attachment, received: float) -> Job:
        gates.check_api_key(self.settings, self._credentials(attachment), KEY_HINT)
        gates.require_ready(self.engine)
        if not payload:
            raise Problem(422, "validation-error", "empty payload; send a msgpack request",
                          [error_item(["body"], "empty")])
        return gates.admit(self.engine, self.settings, endpoint, payload, content_type, transport="zenoh",
                           received=received, given_id=None, default_id=uuid.uuid4().hex)

    @staticmethod
    def _content_type(encoding) -> str:
        text = str(encoding) if encoding is not None else ""
        return codec.JSON if text.startswith(codec.JSON) else codec.MSGPACK

    # ------------------------------------------------------------ queryables
    def _on_query(self, query: zenoh.Query, endpoint: str) -> None:
        received = time.perf_counter()
        key = str(query.key_expr)
        content_type = self._content_type(query.encoding)
        try:
            if endpoint == "info":
                doc = gates.info(self.engine, self.settings, self, self._credentials(query.attachment), KEY_HINT)
                self._reply(query, key, endpoint, received, doc, content_type)
                return
            payload = query.payload.to_bytes() if query.payload is not None else b""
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
            self._replicas = self._replicas | {server}
        elif server != self.server_id:
            self._replicas = self._replicas - {server}

    def _owns(self, robot: str) -> bool:
        """Rendezvous hashing: every replica computes the same owner from the same tokens, so a robot's
        request, which all of them hear, gets one answer; a robot moves only when its owner leaves."""
        return max(self._replicas, key=lambda s: hashlib.sha256(f"{robot}/{s}".encode()).digest()) == self.server_id

    def _on_robot_request(self, sample: zenoh.Sample) -> None:
        received = time.perf_counter()
        key = str(sample.key_expr)
        robot = key.split("/")[-3]
        if not self._owns(robot):
            return
        result_key = f"{self.prefix}/robots/{robot}/steer/result"
        try:
            job = self._job("steer", sample.payload.to_bytes(), self._content_type(sample.encoding),
                            sample.attachment, received)
        except Problem as p:
            self._publish_problem(result_key, p, None, received)
            return
        except Exception as e:
            log.exception("zenoh robot request on %s", key)
            self._publish_problem(result_key, Problem(500, "internal-error", str(e)), None, received)
            return
        with self._robots_lock:
            state = self._robots.setdefault(robot, _Robot())
            if state.running:
                if state.waiting is not None:
                    self.engine.metrics.superseded.inc()
                state.waiting = job  # newest wins
                return
            state.running = True
        self._run_robot_job(robot, result_key, job)

    def _run_robot_job(self, robot: str, result_key: str, job: Job) -> None:
        try:
            future = self.engine.submit(job)
        except Problem as p:
            self._publish_problem(result_key, p, job.request_id, job.received)
            self._next_robot_job(robot, result_key)
            return
        future.add_done_callback(lambda f: self._pool.submit(self._robot_done, robot, result_key, job, f))

    def _robot_done(self, robot: str, result_key: str, job: Job, future: Future) -> None:
        error = future.exception()
        if error is None:
            self.session.put(result_key, codec.encode_msgpack(future.result()), encoding=zenoh.Encoding(codec.MSGPACK))
            self.engine.metrics.observe_request("steer", 200, "zenoh-pubsub", time.perf_counter() - job.received)
        else:
            p = error if isinstance(error, Problem) else Problem(500, "internal-error", str(error))
            self._publish_problem(result_key, p, job.request_id, job.received)
        self._next_robot_job(robot, result_key)

    def _next_robot_job(self, robot: str, result_key: str) -> None:
        with self._robots_lock:
            state = self._robots[robot]
            job, state.waiting = state.waiting, None
            state.running = job is not None
        if job is not None:
            self._run_robot_job(robot, result_key, job)

    def _publish_problem(self, key: str, p: Problem, request_id: str | None, received: float) -> None:
        try:
            self.session.put(key, _problem_bytes(p, key, request_id), encoding=PROBLEM_ENCODING)
        except Exception:  # session closing
            log.warning("could not publish a problem on %s", key)
        self.engine.metrics.observe_request("steer", p.status, "zenoh-pubsub", time.perf_counter() - received)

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
