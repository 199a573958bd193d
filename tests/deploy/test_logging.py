"""Structured JSON logs (service/logging_setup.py): one JSON object per line carrying the request id,
both for records formatted directly and for the real app served by uvicorn (its access lines)."""

from __future__ import annotations

import io
import json
import logging
import threading
import time

import httpx
import pytest

from service.logging_setup import JsonFormatter, configure, request_context, request_id_var


@pytest.fixture
def captured():
    """configure() onto a buffer; the root logger and uvicorn's loggers are restored afterwards."""
    root = logging.getLogger()
    saved = (root.level, list(root.handlers),
             {n: (logging.getLogger(n).handlers[:], logging.getLogger(n).propagate, logging.getLogger(n).level)
              for n in ("uvicorn", "uvicorn.error", "uvicorn.access")})
    buf = io.StringIO()
    configure("INFO", "json", stream=buf, static_fields={"service": "forewarn-test"})
    yield buf
    root.setLevel(saved[0])
    root.handlers[:] = saved[1]
    for name, (handlers, propagate, level) in saved[2].items():
        logger = logging.getLogger(name)
        logger.handlers[:], logger.propagate = handlers, propagate
        logger.setLevel(level)


def lines(buf: io.StringIO) -> list[dict]:
    return [json.loads(line) for line in buf.getvalue().splitlines()]


def test_records_are_json_lines_with_the_bound_request_id_and_extra_fields(captured):
    log = logging.getLogger("forewarn.test")
    log.info("outside")
    with request_context("req-1"):
        log.info("inside %d", 7, extra={"batch_size": 3})
        with request_context("req-2"):
            log.warning("nested")
        log.info("back")
    log.info("given", extra={"request_id": "req-explicit"})
    docs = lines(captured)
    assert [d["msg"] for d in docs] == ["outside", "inside 7", "nested", "back", "given"]
    assert [d.get("request_id") for d in docs] == [None, "req-1", "req-2", "req-1", "req-explicit"]
    assert docs[1]["batch_size"] == 3 and docs[1]["level"] == "INFO" and docs[1]["logger"] == "forewarn.test"
    assert all(d["service"] == "forewarn-test" and d["ts"].endswith("+00:00") for d in docs)
    assert request_id_var.get() is None


def test_exceptions_and_uvicorn_access_lines_become_fields(captured):
    try:
        raise KeyError("bundle.json")
    except KeyError:
        logging.getLogger("forewarn.test").exception("load failed")
    logging.getLogger("uvicorn.access").info('%s - "%s %s HTTP/%s" %d', "10.0.0.7:5000", "POST", "/steer", "1.1", 429)
    failed, access = lines(captured)
    assert failed["level"] == "ERROR" and failed["exc_type"] == "KeyError" and "Traceback" in failed["exc"]
    assert access["method"] == "POST" and access["path"] == "/steer" and access["status"] == 429
    assert access["client"] == "10.0.0.7:5000"


def test_configure_replaces_its_handler_and_refuses_unknown_formats(captured):
    text = io.StringIO()
    configure("INFO", "text", stream=text)
    with request_context("abc"):
        logging.getLogger("forewarn.test").info("plain")
    assert captured.getvalue() == ""  # the JSON handler is gone, not doubled
    assert text.getvalue().rstrip().endswith("INFO forewarn.test [abc] plain")
    with pytest.raises(ValueError, match="log format"):
        configure("INFO", "xml")
    assert isinstance(JsonFormatter().format(logging.makeLogRecord({"msg": "x"})), str)


def test_served_app_logs_access_lines_with_the_request_id_it_returns(captured, pick_port, tmp_path):
    import uvicorn

    from service.app import create_app
    from service.settings import Settings

    port = pick_port()
    app = create_app(Settings(bundle=tmp_path / "no-bundle", port=port, zenoh=False))  # fails to load: logged
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_config=None, access_log=True))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=10) as c:
            for _ in range(100):
                try:
                    c.get("/healthz")
                    break
                except httpx.TransportError:
                    time.sleep(0.05)
            given = c.get("/healthz", headers={"X-Request-Id": "robot-7.step-42"})
            fresh = c.get("/readyz")
    finally:
        server.should_exit = True
        thread.join(10)
    docs = lines(captured)
    access = [d for d in docs if d["logger"] == "uvicorn.access"]
    assert given.headers["x-request-id"] == "robot-7.step-42"
    assert any(d["request_id"] == "robot-7.step-42" and d["path"] == "/healthz" and d["status"] == 200 for d in access)
    assert any(d.get("request_id") == fresh.headers["x-request-id"] and d["status"] == 503 for d in access)
    assert any(d["level"] == "ERROR" and "could not load the bundle" in d["msg"] for d in docs)
