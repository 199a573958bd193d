"""What every transport (HTTP, zenoh) checks before a request reaches the engine: the API key, that the
model is ready, and the decoding of a body into an engine job; and the /info answer behind them."""

from __future__ import annotations

import hmac

from .contract import parse_request
from .engine import Engine, Job
from .errors import Problem
from .info import service_info
from .settings import Settings


def check_api_key(settings: Settings, credentials: str, where: str) -> None:
    """401 unless the server has no key or `credentials` is "Bearer <key>" (the scheme in any case);
    `where` tells the client where the key goes."""
    key = settings.api_key
    if key is None:
        return
    scheme, _, token = credentials.partition(" ")
    given = token.strip().encode("utf-8", "surrogateescape")  # zenoh's bytes come back unchanged
    if scheme.lower() != "bearer" or not hmac.compare_digest(given, key.get_secret_value().encode()):
        raise Problem(401, "unauthorized", f"missing or wrong API key ({where})",
                      headers={"WWW-Authenticate": 'Bearer realm="forewarn"'})


def require_ready(engine: Engine) -> None:
    """503 while loading, failed or shutting down."""
    refusal = engine.unavailable()
    if refusal is not None:
        raise refusal


def admit(engine: Engine, settings: Settings, endpoint: str, body: bytes, content_type: str, *, transport: str,
          received: float, given_id: str | None, default_id: str) -> Job:
    """The engine job of a raw body (413/422 from parse_request). Its id: the one the transport was
    given (HTTP's X-Request-Id), else the body's request_id, else `default_id`."""
    req = parse_request(endpoint, body, content_type, engine.spec, settings)
    return Job(endpoint, req, given_id or req.request_id or default_id,
               req.deadline_ms or settings.default_deadline_ms, transport, received=received)


def info(engine: Engine, settings: Settings, bridge, credentials: str, where: str) -> dict:
    check_api_key(settings, credentials, where)
    require_ready(engine)
    return service_info(engine, settings, bridge)
