"""RFC 7807 problem documents: every error the service gives, over HTTP or zenoh, is one of these."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

PROBLEM_BASE = "urn:forewarn:problem:"

TITLES = {
    400: "Bad request",
    401: "Unauthorized",
    404: "Not found",
    405: "Method not allowed",
    408: "Request timeout",
    409: "Conflict",
    413: "Payload too large",
    415: "Unsupported media type",
    422: "Invalid request",
    429: "Too many requests",
    500: "Internal error",
    503: "Service unavailable",
    504: "Deadline exceeded",
}


def error_item(loc: Sequence[Any], msg: str) -> dict:
    return {"loc": [p if isinstance(p, int) else str(p) for p in loc], "msg": msg}


class Problem(Exception):
    """An error answer: HTTP status, a short machine-readable kind, a human detail and field errors."""

    def __init__(self, status: int, kind: str, detail: str, errors: Iterable[dict] = (),
                 headers: dict[str, str] | None = None):
        super().__init__(detail)
        self.status, self.kind, self.detail = status, kind, detail
        self.errors = list(errors)
        self.headers = dict(headers or {})

    def to_dict(self, instance: str | None = None, request_id: str | None = None) -> dict:
        doc = {"type": PROBLEM_BASE + self.kind, "title": TITLES.get(self.status, "Error"),
               "status": self.status, "detail": self.detail, "errors": self.errors}
        if instance:
            doc["instance"] = instance
        if request_id:
            doc["request_id"] = request_id
        return doc


def field_problem(status: int, errors: list[dict]) -> Problem:
    """A 422 (invalid) or 413 (over a limit) naming every offending field in `errors`."""
    detail = "; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in errors[:5])
    return Problem(status, "validation-error" if status == 422 else "payload-too-large", detail, errors)


class QueueFull(Problem):
    def __init__(self, retry_after_s: int):
        super().__init__(429, "queue-full", "the request queue is full; retry later",
                         headers={"Retry-After": str(retry_after_s)})


class ShuttingDown(Problem):
    def __init__(self, retry_after_s: int):
        super().__init__(503, "shutting-down", "the server is shutting down; use another replica",
                         headers={"Retry-After": str(retry_after_s)})


class NotReady(Problem):
    def __init__(self, retry_after_s: int):
        super().__init__(503, "not-ready", "the model is still loading", headers={"Retry-After": str(retry_after_s)})


class ModelUnavailable(Problem):
    def __init__(self, error: str | None, retry_after_s: int):
        super().__init__(503, "model-unavailable", f"the bundle failed to load: {error}",
                         headers={"Retry-After": str(retry_after_s)})


class DeadlineExceeded(Problem):
    def __init__(self, deadline_ms: float):
        super().__init__(504, "deadline-exceeded", f"no answer within the deadline of {deadline_ms:g} ms")


class Superseded(Problem):
    def __init__(self, newer: str):
        super().__init__(409, "superseded", f"replaced by the robot's newer request {newer} before it started")


class OwnerSilent(Problem):
    def __init__(self, owner: str):
        super().__init__(504, "deadline-exceeded", f"replica {owner}, which owned this request, did not answer "
                         "within its deadline (it may be hung); answered by a stand-in replica")
