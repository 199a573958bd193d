"""The HTTP frontend (docs/architecture.md): FastAPI over the engine, JSON or msgpack by content
negotiation, RFC 7807 problems for every error, X-Request-Id on every response, optional bearer API key.

Routes: `ops` (probes, metrics, info, stats, dashboard) and `model` (steer, narrate, verify). The API key,
the engine and a model call's decoded body are FastAPI dependencies; the key and readiness checks are
service.gates, which the zenoh bridge passes as well."""

from __future__ import annotations

import asyncio
import logging
import re
import threading
import time
import uuid
from collections.abc import Callable
from contextlib import asynccontextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import anyio
from fastapi import APIRouter, Depends, FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.utils import get_openapi
from fastapi.responses import HTMLResponse, Response
from forewarn_wire import codec
from prometheus_client import CONTENT_TYPE_LATEST
from starlette.datastructures import MutableHeaders
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect

from . import __version__, gates
from .contract import Shapes, narrow
from .engine import Engine, Job
from .errors import Problem, error_item
from .logging_setup import request_context
from .metrics import Metrics
from .schemas import (
    REQUEST_ID_PATTERN,
    NarrateRequest,
    NarrateResponse,
    ProblemDoc,
    SteerRequest,
    SteerResponse,
    VerifyRequest,
    VerifyResponse,
)
from .settings import Settings

log = logging.getLogger("forewarn.http")
STATIC = Path(__file__).parent / "static"
ENDPOINTS = {"/steer", "/narrate", "/verify", "/info", "/healthz", "/readyz", "/metrics", "/stats", "/dashboard",
             "/openapi.json", "/docs"}
_RID = re.compile(REQUEST_ID_PATTERN)
OFFLOAD_BYTES = 256 * 1024  # decode bodies larger than this off the event loop


def problem_response(p: Problem, request: Request | None = None) -> Response:
    rid = request.state.request_id if request is not None and hasattr(request.state, "request_id") else None
    doc = p.to_dict(instance=request.url.path if request is not None else None, request_id=rid)
    return Response(codec.encode_json(doc), status_code=p.status, media_type=codec.PROBLEM_JSON, headers=p.headers)


class RequestContext:
    """Pure ASGI middleware: request id, latency and status metrics, and a problem document (instead
    of a bare 500) for anything unexpected."""

    def __init__(self, app, metrics: Metrics):
        self.app, self.metrics = app, metrics

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        sent = dict(scope.get("headers") or [])
        given = sent.get(b"x-request-id", b"").decode("latin-1")
        state = scope.setdefault("state", {})
        state["request_id"] = given if _RID.match(given) else uuid.uuid4().hex
        state["request_id_given"] = bool(_RID.match(given))
        state["received"] = time.perf_counter()
        status = {"code": 500, "started": False}

        async def send_with_id(message):
            if message["type"] == "http.response.start":
                status["code"], status["started"] = message["status"], True
                MutableHeaders(scope=message)["X-Request-Id"] = state["request_id"]
            await send(message)

        try:
            with request_context(state["request_id"]):
                await self.app(scope, receive, send_with_id)
        except Exception:
            log.exception("unhandled error on %s", scope.get("path"))
            if not status["started"]:
                p = Problem(500, "internal-error", "internal error; the request id is in the logs")
                doc = p.to_dict(instance=scope.get("path"), request_id=state["request_id"])
                await send_with_id({"type": "http.response.start", "status": 500,
                                    "headers": [(b"content-type", codec.PROBLEM_JSON.encode())]})
                await send({"type": "http.response.body", "body": codec.encode_json(doc)})
        finally:
            path = scope.get("path", "")
            self.metrics.observe_request(path.lstrip("/") if path in ENDPOINTS else "other", status["code"], "http",
                                         time.perf_counter() - state["received"])


# ---------------------------------------------------------------- dependencies


def get_settings(request: Request) -> Settings:
    return request.app.state.settings


def get_engine(request: Request) -> Engine:
    return request.app.state.engine


def require_api_key(request: Request) -> None:
    gates.check_api_key(request.app.state.settings, request.headers.get("authorization", ""),
                        "Authorization: Bearer <key>")


@dataclass
class ModelCall:
    job: Job
    content_type: str  # the request's, which the answer follows unless Accept says otherwise
    large: bool  # decoded off the event loop; encoded off it too


def model_call(endpoint: str) -> Callable:
    """The dependency that turns `endpoint`'s request body into an engine job (415, 413, 408, 503, 422)."""

    async def decode(request: Request) -> ModelCall:
        settings, engine = get_settings(request), get_engine(request)
        content_type = codec.media_type(request.headers.get("content-type")) or codec.JSON
        if content_type not in (codec.JSON, codec.MSGPACK):
            raise Problem(415, "unsupported-media-type", f"Content-Type {content_type!r}; send application/json "
                          "or application/msgpack", [error_item(["header", "content-type"], "unsupported")])
        body = await _read_body(request, settings.max_body_bytes, settings.read_timeout_s)
        gates.require_ready(engine)
        state = request.state
        args = (engine, settings, endpoint, body, content_type)
        ids = {"transport": "http", "received": state.received, "default_id": state.request_id,
               "given_id": state.request_id if state.request_id_given else None}
        large = len(body) > OFFLOAD_BYTES
        job = (await anyio.to_thread.run_sync(lambda: gates.admit(*args, **ids)) if large
               else gates.admit(*args, **ids))
        state.request_id = job.request_id
        return ModelCall(job, content_type, large)

    return decode


def _response_type(request: Request, request_type: str) -> str:
    accept = request.headers.get("accept", "")
    if any(codec.is_msgpack(part) for part in accept.split(",")):
        return codec.MSGPACK
    if "application/json" in accept:
        return codec.JSON
    return request_type


def _encoded(obj, request: Request, request_type: str = codec.JSON, status_code: int = 200) -> Response:
    media = _response_type(request, request_type)
    return Response(codec.encode(obj, media), status_code=status_code, media_type=media)


async def _read_body(request: Request, limit: int, timeout_s: float) -> bytes:
    length = request.headers.get("content-length")
    if length and length.isdigit() and int(length) > limit:
        raise Problem(413, "payload-too-large", f"body of {length} bytes, the limit is {limit}",
                      [error_item(["body"], f"{length} bytes, the limit is {limit}")])
    chunks, size = [], 0
    try:
        with anyio.fail_after(timeout_s):  # a stalled or trickling client must not hold a handler for ever
            async for chunk in request.stream():
                size += len(chunk)
                if size > limit:
                    raise Problem(413, "payload-too-large", f"body over the limit of {limit} bytes",
                                  [error_item(["body"], f"more than {limit} bytes")])
                chunks.append(chunk)
    except TimeoutError:
        raise Problem(408, "request-timeout", f"the body did not arrive within {timeout_s:g} s",
                      [error_item(["body"], f"not received within {timeout_s:g} s")],
                      headers={"Connection": "close"}) from None
    except ClientDisconnect:  # nobody reads this answer; it keeps a hang-up out of the 500s
        raise Problem(400, "client-disconnected", "the client went away before sending its body",
                      [error_item(["body"], "incomplete")]) from None
    return b"".join(chunks)


async def _answer(request: Request, engine: Engine, call: ModelCall) -> Response:
    result = await engine.run(call.job)
    if call.large:
        return await anyio.to_thread.run_sync(_encoded, result, request, call.content_type)
    return _encoded(result, request, call.content_type)


AUTH_DOC = {"security": [{"bearer": []}, {}]}  # the key is needed only when the server has one


def _body_doc(model: type, description: str) -> dict:
    ref = {"$ref": f"#/components/schemas/{model.__name__}"}
    return {**AUTH_DOC, "requestBody": {"required": True, "description": description,
                                        "content": {codec.JSON: {"schema": ref}, codec.MSGPACK: {"schema": ref}}}}


def _responses(model: type | None, *codes: int) -> dict:
    problem = {"content": {codec.PROBLEM_JSON: {"schema": {"$ref": "#/components/schemas/ProblemDoc"}}}}
    out: dict = {code: {**problem, "description": desc} for code, desc in (
        (401, "missing or wrong API key"), (413, "body or counts over the limits in /info"),
        (415, "unsupported content type"), (422, "invalid request; errors name the fields"),
        (429, "queue full; see Retry-After"), (503, "loading or shutting down; see Retry-After"),
        (504, "deadline passed")) if code in codes}
    if model is not None:
        ref = {"schema": {"$ref": f"#/components/schemas/{model.__name__}"}}
        out[200] = {"description": "OK", "content": {codec.JSON: ref, codec.MSGPACK: ref}}
    return out


MODEL_ERRORS = (401, 413, 415, 422, 429, 503, 504)
DOC_MODELS = (SteerRequest, NarrateRequest, VerifyRequest, SteerResponse, NarrateResponse, VerifyResponse,
              ProblemDoc)


def build_openapi(app: FastAPI) -> dict:
    """The OpenAPI document of this server: its bundle's shapes (from bundle.json, before the weights
    load) and its limits, in the request schemas."""
    if app.openapi_schema:
        return app.openapi_schema
    schema = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
    components = schema.setdefault("components", {})
    schemas = components.setdefault("schemas", {})
    for model in DOC_MODELS:
        js = model.model_json_schema(by_alias=True, ref_template="#/components/schemas/{model}")
        schemas.update(js.pop("$defs", {}))
        schemas[model.__name__] = js
    settings, spec = app.state.settings, app.state.engine.spec
    narrow(schemas, settings, spec or Shapes.of_bundle_dir(settings.bundle))
    components["securitySchemes"] = {"bearer": {"type": "http", "scheme": "bearer",
                                                "description": "only when the server has an API key"}}
    app.openapi_schema = schema
    return schema


EngineDep = Annotated[Engine, Depends(get_engine)]
SettingsDep = Annotated[Settings, Depends(get_settings)]
AUTH = [Depends(require_api_key)]

ops = APIRouter()  # probes and /metrics stay open for orchestrators and Prometheus


@ops.get("/healthz", summary="liveness: the process answers")
async def healthz():
    return {"status": "ok"}


@ops.get("/readyz", summary="readiness: 200 once the bundle is loaded and warmed up and, with zenoh on, the "
         "zenoh bridge is open", responses={503: {"description": "loading, failed or shutting down; `not_ready` "
                                                  "names the parts (engine, zenoh)"}})
async def readyz(request: Request, engine: EngineDep, settings: SettingsDep):
    bridge = request.app.state.bridge
    zenoh_state = bridge.status() if bridge is not None else {"state": "off" if not settings.zenoh else "idle"}
    p = engine.unavailable()
    not_ready = [part for part, ok in (("engine", p is None),
                                       ("zenoh", zenoh_state["state"] in ("open", "off"))) if not ok]
    if not not_ready:
        return {"status": "ready", "bundle": engine.spec.bundle_id, "zenoh": zenoh_state}
    if p is None:  # the model serves HTTP already; robots on zenoh would find nobody yet
        detail = f"the zenoh bridge is {zenoh_state['state']}" + (f": {zenoh_state['error']}"
                                                                 if zenoh_state.get("error") else "")
        p = Problem(503, "not-ready", detail, headers={"Retry-After": str(settings.retry_after_s)})
    doc = {**p.to_dict(instance="/readyz"), "state": engine.state, "zenoh": zenoh_state, "not_ready": not_ready}
    return Response(codec.encode_json(doc), status_code=503, media_type=codec.PROBLEM_JSON, headers=p.headers)


@ops.get("/metrics", summary="Prometheus metrics", response_class=Response)
async def metrics(engine: EngineDep):
    return Response(engine.metrics.prometheus(), media_type=CONTENT_TYPE_LATEST)


@ops.get("/info", summary="bundle, observation and action spec, limits, versions",
         responses=_responses(None, 401, 503), openapi_extra=AUTH_DOC)
async def get_info(request: Request, engine: EngineDep, settings: SettingsDep):
    return _encoded(gates.info(engine, settings, request.app.state.bridge, request.headers.get("authorization", ""),
                               "Authorization: Bearer <key>"), request)


@ops.get("/stats", summary="recent latencies per stage, queue, batches, latest steer decisions (JSON)",
         responses=_responses(None, 401), openapi_extra=AUTH_DOC, dependencies=AUTH)
async def stats(engine: EngineDep):
    return Response(codec.encode_json(engine.metrics.snapshot()), media_type=codec.JSON)


@ops.get("/dashboard", summary="live latency page", response_class=HTMLResponse)
async def dashboard():
    return HTMLResponse((STATIC / "dashboard.html").read_text())


model = APIRouter(dependencies=AUTH)


@model.post("/steer", summary="N plans -> K modes, imagined, narrated, chosen and judged",
            openapi_extra=_body_doc(SteerRequest, "task, observation and N plans"),
            responses=_responses(SteerResponse, *MODEL_ERRORS))
async def steer(request: Request, engine: EngineDep, call: Annotated[ModelCall, Depends(model_call("steer"))]):
    return await _answer(request, engine, call)


@model.post("/narrate", summary="observation + M plans -> M narrations",
            openapi_extra=_body_doc(NarrateRequest, "observation and M plans"),
            responses=_responses(NarrateResponse, *MODEL_ERRORS))
async def narrate(request: Request, engine: EngineDep, call: Annotated[ModelCall, Depends(model_call("narrate"))]):
    return await _answer(request, engine, call)


@model.post("/verify", summary="task + (observation + plans, or narrations) -> per plan ok, p_success",
            openapi_extra=_body_doc(VerifyRequest, "task and either observation + plans or narrations"),
            responses=_responses(VerifyResponse, *MODEL_ERRORS))
async def verify(request: Request, engine: EngineDep, call: Annotated[ModelCall, Depends(model_call("verify"))]):
    return await _answer(request, engine, call)


def create_app(settings: Settings | None = None, bundle=None, engine: Engine | None = None,
               zenoh_transport: Callable | None = None) -> FastAPI:
    """The HTTP transport. Its lifespan loads settings.bundle (or uses `bundle`, already loaded) in a
    background thread and warms the engine up; then, when settings.zenoh is on, it opens the zenoh
    transport beside it (`zenoh_transport(engine, settings)`, composed by service.server), whose
    state /readyz reports."""
    settings = settings or Settings()
    engine = engine or Engine(settings)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        loader = threading.Thread(target=_load, args=(app,), name="forewarn-load", daemon=True)
        loader.start()
        try:
            yield
        finally:
            engine.begin_shutdown()
            if app.state.bridge is not None:
                await asyncio.to_thread(app.state.bridge.close)
            await asyncio.to_thread(engine.close)

    def _load(app: FastAPI) -> None:
        try:
            loaded = bundle
            if loaded is None:
                from models.bundle import Bundle

                loaded = Bundle.load_for_serving(settings.bundle, settings.device, settings)
            engine.start(loaded)
        except Exception as e:
            if engine.state != "failed":
                engine.fail(f"{type(e).__name__}: {e}")
            log.exception("could not load the bundle %s", settings.bundle)
            if app.state.on_fatal is not None:
                app.state.on_fatal(engine.error)
            return
        if settings.zenoh and engine.state == "ready":
            if zenoh_transport is None:
                engine.fail("settings.zenoh is on but no zenoh transport was given (serve with service.server)")
                return
            app.state.bridge = zenoh_transport(engine, settings)
            app.state.bridge.start()

    # the routers' routes as the app's own (include_router would nest them, and app.routes lists paths)
    app = FastAPI(title="FOREWARN steering service", version=__version__, lifespan=lifespan,
                  routes=[*ops.routes, *model.routes],
                  description="Run-time policy steering: aggregate plans, imagine them with a world model, "
                              "narrate them with a latent-aligned LM, choose and judge.")
    app.state.settings, app.state.engine, app.state.bridge, app.state.on_fatal = settings, engine, None, None
    app.add_middleware(RequestContext, metrics=engine.metrics)
    app.openapi = lambda: build_openapi(app)

    @app.exception_handler(Problem)
    async def _problem(request: Request, exc: Problem):
        return problem_response(exc, request)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException):
        kinds = {404: "not-found", 405: "method-not-allowed"}
        p = Problem(exc.status_code, kinds.get(exc.status_code, "http-error"), str(exc.detail),
                    [error_item(["path"], str(exc.detail))], headers=dict(exc.headers or {}))
        return problem_response(p, request)

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError):
        errors = [error_item(err["loc"], err["msg"]) for err in exc.errors()]
        return problem_response(Problem(422, "validation-error", "invalid request", errors), request)

    return app
