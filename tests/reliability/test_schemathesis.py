"""schemathesis against openapi.yaml and the running server: every operation, schema-valid (positive)
and schema-violating (negative) cases, JSON and msgpack bodies. No answer may be a 5xx; every 4xx must
be an RFC 7807 problem document; answers must conform to the documented statuses, content types and
schemas, and negative data must be refused."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import pytest
import requests
import schemathesis
import yaml
from forewarn_client import codec
from hypothesis import HealthCheck, given, settings
from schemathesis import GenerationMode
from schemathesis.checks import (
    content_type_conformance,
    negative_data_rejection,
    response_schema_conformance,
    status_code_conformance,
)

from tests.reliability.conftest import AUTH, REPO
from tests.reliability.test_corpus import PROBLEM_FIELDS

pytestmark = pytest.mark.timeout(240)


def small_tensors(node):
    """Cap the numeric nested arrays (plans, images, proprio) at 3 items per level, in a copy of the
    schema used only for generation: hypothesis then spends its time on variety, not on 64x64x3
    images, and a case takes ~30 ms instead of ~100 ms. String arrays keep their documented bounds."""
    if isinstance(node, dict):
        if node.get("type") == "array" and (node.get("items") or {}).get("type") in ("array", "number", "integer"):
            node = {"maxItems": 3, **node}
        return {k: small_tensors(v) for k, v in node.items()}
    return [small_tensors(v) for v in node] if isinstance(node, list) else node


SCHEMA = schemathesis.openapi.from_dict(small_tensors(yaml.safe_load((Path(REPO) / "openapi.yaml").read_text())))
OPERATIONS = [r.ok() for r in SCHEMA.get_all_operations()]
EXAMPLES_PER_MODE = 170  # per model endpoint and generation mode: 3 x 2 x 170 > 1000 cases in all
CHECKS = [status_code_conformance, content_type_conformance, response_schema_conformance,
          negative_data_rejection]
INT_RANGE = (-2**63, 2**64 - 1)  # what msgpack can carry


def _msgpack_safe(value):
    """JSON Schema integers are unbounded, msgpack's are 64-bit: send larger ones as floats."""
    if isinstance(value, bool):
        return value
    if isinstance(value, int) and not INT_RANGE[0] <= value <= INT_RANGE[1]:
        return float(value)
    if isinstance(value, list):
        return [_msgpack_safe(v) for v in value]
    if isinstance(value, dict):
        return {k: _msgpack_safe(v) for k, v in value.items()}
    return value


@schemathesis.serializer(codec.MSGPACK)
def _msgpack(ctx, value) -> bytes:
    return codec.encode_msgpack(_msgpack_safe(value))


def test_the_schema_documents_every_endpoint():
    assert {(op.method.upper(), op.path) for op in OPERATIONS} >= {
        ("GET", p) for p in ("/healthz", "/readyz", "/metrics", "/info", "/dashboard")} | {
        ("POST", p) for p in ("/steer", "/narrate", "/verify")}


def fuzz(operation, mode: GenerationMode, url: str, statuses: Counter, failures: list[str]) -> None:
    """Send up to EXAMPLES_PER_MODE generated cases; count every status, keep the first failures
    (no shrinking: the count of cases stays known and the run stays bounded)."""
    http = requests.Session()

    @settings(max_examples=EXAMPLES_PER_MODE, deadline=None, database=None, derandomize=True,
              suppress_health_check=list(HealthCheck))
    @given(operation.as_strategy(generation_mode=mode))
    def run(case):
        response = case.call(base_url=url, session=http, headers=AUTH, timeout=30)
        status = response.status_code
        statuses[status] += 1
        try:
            case.validate_response(response, checks=CHECKS)
            if status >= 400:
                assert response.headers["content-type"][0].startswith(codec.PROBLEM_JSON), response.headers
                problem = response.json()
                assert PROBLEM_FIELDS <= set(problem) and problem["status"] == status, problem
                assert all({"loc", "msg"} <= set(e) for e in problem["errors"]), problem
            # the one 5xx in the contract: a deadline the request itself set passed (504)
            assert status < 500 or (status == 504 and problem["type"].endswith("deadline-exceeded")
                                    and isinstance(case.body, dict) and case.body.get("deadline_ms")), status
        except Exception as e:  # noqa: BLE001 - every failure kind is reported below, none shrinks
            if len(failures) < 5:
                failures.append(f"{mode.value} {case.media_type}: {e}\n{case.as_curl_command()[:400]}")

    run()


@pytest.mark.parametrize("operation", OPERATIONS, ids=lambda op: f"{op.method.upper()} {op.path}")
def test_generated_requests_get_no_5xx_and_problem_documents(operation, server):
    post = operation.method.upper() == "POST"
    statuses: Counter = Counter()
    failures: list[str] = []
    for mode in (GenerationMode.POSITIVE, GenerationMode.NEGATIVE) if post else (GenerationMode.POSITIVE,):
        fuzz(operation, mode, server.url, statuses, failures)
    total = sum(statuses.values())
    print(f"{operation.method.upper()} {operation.path}: {total} cases, statuses {dict(statuses)}")
    assert not any(s >= 500 and s != 504 for s in statuses), statuses
    assert not failures, "\n\n".join(failures)
    assert total >= (2 * EXAMPLES_PER_MODE - 20 if post else 1)
