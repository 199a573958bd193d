"""Structured logs: one JSON object per line, carrying the id of the request being served.

The HTTP middleware (and the engine, per job) binds the request id with `request_context(rid)`; every
record logged inside carries it, also uvicorn's access lines, which are logged from the request's task.
Worker threads do not inherit context variables: log there with `extra={"request_id": rid}` or bind
the id again in the thread."""

from __future__ import annotations

import json
import logging
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from datetime import UTC, datetime
from typing import Literal, TextIO

request_id_var: ContextVar[str | None] = ContextVar("forewarn_request_id", default=None)

# attributes every LogRecord has; anything else on a record came through `extra=` and is logged as a field
_RECORD_ATTRS = frozenset(vars(logging.LogRecord("", 0, "", 0, "", None, None))) | {"message", "asctime"}
TEXT_FORMAT = "%(asctime)s %(levelname)s %(name)s [%(request_id)s] %(message)s"


@contextmanager
def request_context(request_id: str | None) -> Iterator[None]:
    """Bind `request_id` to the records logged inside the block (same task or thread)."""
    token = request_id_var.set(request_id)
    try:
        yield
    finally:
        request_id_var.reset(token)


class RequestIdFilter(logging.Filter):
    """Puts the bound request id on the record (`record.request_id`) unless `extra=` already gave one."""

    def filter(self, record: logging.LogRecord) -> bool:
        if getattr(record, "request_id", None) is None:
            record.request_id = request_id_var.get() or "-"
        return True


def _access_fields(record: logging.LogRecord) -> dict:
    """uvicorn's access line `%s - "%s %s HTTP/%s" %d` as fields, so log queries can filter on them."""
    if record.name != "uvicorn.access" or not isinstance(record.args, tuple) or len(record.args) != 5:
        return {}
    client, method, path, http_version, status = record.args
    return {"client": client, "method": method, "path": path, "http_version": http_version, "status": status}


class JsonFormatter(logging.Formatter):
    """A record -> one line of JSON: ts (UTC, ISO 8601), level, logger, msg, request_id when bound,
    the fields given with `extra=`, and exc_type/exc for exceptions."""

    def __init__(self, static_fields: dict | None = None):
        super().__init__()
        self.static_fields = dict(static_fields or {})

    def format(self, record: logging.LogRecord) -> str:
        doc = {"ts": datetime.fromtimestamp(record.created, UTC).isoformat(timespec="milliseconds"),
               "level": record.levelname, "logger": record.name, "msg": record.getMessage(), **self.static_fields}
        rid = getattr(record, "request_id", None)
        rid = request_id_var.get() if rid in (None, "-") else rid
        if rid:
            doc["request_id"] = rid
        doc.update(_access_fields(record))
        doc.update({k: v for k, v in vars(record).items() if k not in _RECORD_ATTRS and k != "request_id"
                    and not k.startswith("_")})
        if record.exc_info:
            doc["exc_type"] = record.exc_info[0].__name__ if record.exc_info[0] else None
            doc["exc"] = self.formatException(record.exc_info)
        if record.stack_info:
            doc["stack"] = self.formatStack(record.stack_info)
        return json.dumps(doc, default=str, ensure_ascii=False)


def configure(level: int | str = "INFO", fmt: Literal["json", "text"] = "json", stream: TextIO | None = None,
              static_fields: dict | None = None) -> logging.Handler:
    """Send all logs (ours, uvicorn's, libraries') to one handler on the root logger, as JSON lines or
    as text with the request id. Calling it again replaces the handler it installed before."""
    if fmt not in ("json", "text"):
        raise ValueError(f"log format must be 'json' or 'text', got {fmt!r}")
    handler = logging.StreamHandler(stream or sys.stderr)
    handler.addFilter(RequestIdFilter())
    handler.setFormatter(JsonFormatter(static_fields) if fmt == "json" else logging.Formatter(TEXT_FORMAT))
    handler._forewarn = True  # marks the handler a later call replaces
    root = logging.getLogger()
    for old in [h for h in root.handlers if getattr(h, "_forewarn", False)]:
        root.removeHandler(old)
    root.addHandler(handler)
    root.setLevel(level.upper() if isinstance(level, str) else level)
    for name in ("uvicorn", "uvicorn.error", "uvicorn.access"):  # uvicorn installs its own handlers and levels
        logger = logging.getLogger(name)
        logger.handlers.clear()
        logger.setLevel(logging.NOTSET)
        logger.propagate = True
    return handler
