"""schemathesis against a running server and the OpenAPI document it serves (its bundle's shapes and
its limits, as openapi.yaml states them for the Cup bundle): every operation, schema-valid (positive)
and schema-violating (negative) cases, JSON and msgpack bodies. No answer may be a 5xx; every 4xx must
be an RFC 7807 problem document; answers must conform to the documented statuses, content types and
schemas; negative data must be refused and positive data accepted (the schema says all that the server
enforces). `st run --checks all`, the CLI, finds nothing either.

The server's images are 16 x 16: schemathesis draws every pixel, and a 64 x 64 x 3 image per camera
takes it minutes per case."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from collections import Counter
from pathlib import Path

import httpx
import pytest
import requests
import schemathesis
import yaml
from forewarn_wire import codec
from hypothesis import HealthCheck, given, settings
from schemathesis import GenerationMode
from schemathesis.checks import (
    content_type_conformance,
    negative_data_rejection,
    positive_data_acceptance,
    response_schema_conformance,
    status_code_conformance,
)
from schemathesis.config import SchemathesisConfig

from service.schemas import NOT_BLANK, is_blank
from tests.reliability import st_hooks  # registers the msgpack codec and the episode signing
from tests.reliability.conftest import API_KEY, AUTH, REPO, SMALL_SETTINGS
from tests.reliability.test_corpus import PROBLEM_FIELDS

pytestmark = pytest.mark.timeout(300)
ST_CONFIG = Path(__file__).with_name("schemathesis.toml")
OPENAPI_YAML = yaml.safe_load((Path(REPO) / "openapi.yaml").read_text())
OPERATIONS = [(method.upper(), path) for path, ops in OPENAPI_YAML["paths"].items() for method in ops]
EXAMPLES_PER_MODE = 170  # per model endpoint and generation mode: 3 x 2 x 170 > 1000 cases in all
CHECKS = [status_code_conformance, content_type_conformance, response_schema_conformance,
          negative_data_rejection, positive_data_acceptance]
@pytest.fixture(scope="module")
def served_schema(small_server):
    os.environ[st_hooks.BUNDLE_ID_VARIABLE] = httpx.get(f"{small_server.url}/info", headers=AUTH,
                                                        timeout=10).json()["bundle"]["id"]
    doc = httpx.get(f"{small_server.url}/openapi.json", timeout=10).json()
    return schemathesis.openapi.from_dict(doc, config=SchemathesisConfig.from_path(ST_CONFIG))


def test_the_schema_documents_every_endpoint():
    assert set(OPERATIONS) >= {("GET", p) for p in ("/healthz", "/readyz", "/metrics", "/info", "/dashboard")} | {
        ("POST", p) for p in ("/steer", "/narrate", "/verify")}


def test_openapi_yaml_states_the_cup_bundle_s_shapes_and_the_limits():
    """What the server enforces is in the schema, so that a client generated from it builds only
    requests the server takes: exact array lengths, at least one plan, non-blank strings, limits."""
    schemas = OPENAPI_YAML["components"]["schemas"]
    images = schemas["Observation"]["properties"]["images"]
    assert images["required"] == ["front", "wrist"] and images["additionalProperties"] is False
    front = images["properties"]["front"]
    assert (front["minItems"], front["items"]["maxItems"], front["items"]["items"]["minItems"]) == (64, 64, 3)
    plans = schemas["SteerRequest"]["properties"]["plans"]
    assert (plans["minItems"], plans["maxItems"], plans["items"]["minItems"], plans["items"]["items"]["maxItems"]) \
        == (1, 256, 64, 8)
    assert schemas["SteerRequest"]["properties"]["task"]["pattern"] == NOT_BLANK
    narrations = schemas["VerifyRequest"]["properties"]["narrations"]["anyOf"][0]
    assert narrations["items"]["minLength"] == 1 and narrations["items"]["pattern"] == NOT_BLANK
    # a string the pattern takes is one the server takes: whitespace as Python and ECMA regexes count it
    for text in ("\x1f", "\x85", "\ufeff", " \t"):
        assert is_blank(text) and not re.search(NOT_BLANK, text), repr(text)
    assert re.search(NOT_BLANK, " a\x1f") and not is_blank(" a\x1f")
    assert len(schemas["VerifyRequest"]["oneOf"]) == 2


def test_the_served_schema_states_its_own_bundle_and_limits(served_schema):
    schemas = served_schema.raw_schema["components"]["schemas"]
    assert schemas["Observation"]["properties"]["images"]["properties"]["wrist"]["minItems"] == 16
    assert schemas["SteerRequest"]["properties"]["plans"]["maxItems"] == SMALL_SETTINGS["max_plans"]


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


@pytest.mark.parametrize("method, path", OPERATIONS, ids=lambda v: v)
def test_generated_requests_get_no_5xx_and_problem_documents(method, path, served_schema, small_server):
    operation = served_schema[path][method]
    post = method == "POST"
    statuses: Counter = Counter()
    failures: list[str] = []
    for mode in (GenerationMode.POSITIVE, GenerationMode.NEGATIVE) if post else (GenerationMode.POSITIVE,):
        fuzz(operation, mode, small_server.url, statuses, failures)
    total = sum(statuses.values())
    print(f"{method} {path}: {total} cases, statuses {dict(statuses)}")
    assert not any(s >= 500 and s != 504 for s in statuses), statuses
    assert not failures, "\n\n".join(failures)
    assert total >= (2 * EXAMPLES_PER_MODE - 20 if post else 1)


def test_st_run_checks_all_finds_no_failure(small_server, served_schema, tmp_path):
    """The schemathesis CLI as a user runs it: every check and phase, against the server and the
    document it serves."""
    st = Path(sys.executable).with_name("st")
    run = subprocess.run([str(st), "--config-file", str(ST_CONFIG), "--no-color", "run",
                          f"{small_server.url}/openapi.json", "--url", small_server.url, "--checks", "all",
                          "--max-examples", "30", "--seed", "1", "--request-timeout", "30",
                          "--header", f"Authorization: Bearer {API_KEY}"],
                         cwd=tmp_path, capture_output=True, text=True, timeout=280,
                         env={**os.environ, "SCHEMATHESIS_HOOKS": st_hooks.__name__, "PYTHONPATH": str(REPO)})
    print(run.stdout, run.stderr)
    summary = run.stdout[-6000:] + run.stderr[-2000:]
    print(summary)
    assert run.returncode == 0, summary
