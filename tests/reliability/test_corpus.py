"""The bad-input corpus over HTTP and zenoh: every case gets its 4xx as a problem document naming the
field, over both transports, and the server keeps answering well-formed requests afterwards."""

from __future__ import annotations

import json

import httpx
import pytest
import zenoh
from forewarn_wire import codec

from tests.reliability.conftest import AUTH
from tests.reliability.corpus import CASES

pytestmark = pytest.mark.timeout(120)  # the first test also waits for the server to start
PROBLEM_FIELDS = {"type", "title", "status", "detail", "errors"}
RUNS = [pytest.param(case, transport, id=f"{transport}:{case.name}") for case in CASES for transport in case.transports]


def assert_names_the_field(problem: dict, status: int, loc: list) -> None:
    assert PROBLEM_FIELDS <= set(problem), problem
    assert problem["status"] == status and problem["type"].startswith("urn:forewarn:problem:"), problem
    assert problem["errors"] and all(set(e) >= {"loc", "msg"} and e["msg"] for e in problem["errors"]), problem
    locs = [e["loc"] for e in problem["errors"]]
    assert any(got[:len(loc)] == loc for got in locs), f"no error names {loc}: {locs}"


def test_the_corpus_has_at_least_30_kinds_with_distinct_names():
    assert len(CASES) >= 30
    assert len({c.name for c in CASES}) == len(CASES)


def zenoh_query(zsession, key: str, payload: bytes, content_type: str) -> list:
    """The replies to one zenoh query, asked once more when zenoh itself gave up waiting (its own
    "Timeout" reply error, not a problem document): zenoh's routing can lose the final reply of a
    queryable that also publishes (eclipse-zenoh/zenoh#1409; seen once in CI), which is not what
    this corpus tests. A server that never answers still fails, twice."""
    def ask() -> list:
        return list(zsession.get(key, payload=payload, timeout=20, encoding=zenoh.Encoding(content_type),
                                 attachment=AUTH["Authorization"]))

    replies = ask()
    if len(replies) == 1 and replies[0].err is not None and replies[0].err.payload.to_bytes() == b"Timeout":
        replies = ask()
    return replies


@pytest.mark.parametrize("case, transport", RUNS)
def test_bad_input_gets_a_4xx_naming_the_field(case, transport, server, bodies, zsession):
    payload = case.build(bodies)
    if transport == "http":
        r = httpx.post(f"{server.url}/{case.endpoint}", content=payload, timeout=20,
                       headers={**AUTH, "Content-Type": case.content_type})
        assert r.status_code == case.status, r.text[:500]
        assert r.headers["content-type"].startswith(codec.PROBLEM_JSON)
        problem = r.json()
    else:
        replies = zenoh_query(zsession, f"forewarn/rel-main/{case.endpoint}", payload, case.content_type)
        assert len(replies) == 1 and replies[0].ok is None, "expected exactly one reply_err"
        assert str(replies[0].err.encoding).startswith(codec.PROBLEM_JSON)
        problem = json.loads(replies[0].err.payload.to_bytes())
    assert_names_the_field(problem, case.status, case.loc)


def test_the_server_still_answers_after_the_corpus(server, bodies, zsession):
    r = httpx.post(f"{server.url}/steer", content=codec.encode_msgpack(bodies["steer"]), timeout=30,
                   headers={**AUTH, "Content-Type": codec.MSGPACK})
    assert r.status_code == 200 and len(codec.decode_msgpack(r.content)["candidates"]) == 4
    replies = list(zsession.get("forewarn/rel-main/steer", payload=codec.encode_msgpack(bodies["steer"]),
                                timeout=30, attachment=AUTH["Authorization"]))
    assert len(replies) == 1 and replies[0].ok is not None
    metrics = httpx.get(f"{server.url}/metrics", timeout=10).text
    assert 'status="500"' not in metrics
