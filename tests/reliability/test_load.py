"""The CI variant of bench.load: 16 concurrent clients for 10 s over mixed endpoints and both
encodings against the main server (a queue of 8, batches of 4, so that overload is answered too)."""

from __future__ import annotations

import pytest

from bench.load import MIX, print_table, run_load
from tests.reliability.conftest import API_KEY

pytestmark = pytest.mark.timeout(150)
CLIENTS, SECONDS = 16, 10.0
RSS_GROWTH_LIMIT_MB = 300  # a leak of a request's worth of arrays per request would pass this in seconds


def test_16_clients_each_request_gets_exactly_one_answer(server, info):
    report = run_load(server.url, info, clients=CLIENTS, duration_s=SECONDS, api_key=API_KEY, server=server)
    summary = report.summary()
    print_table(summary)
    assert summary["problems"] == [], summary["problems"][:10]
    assert summary["lost"] == 0 and summary["requests"] == summary["server_counted"]
    assert summary["requests"] >= CLIENTS  # every client got at least one answer
    answered = {(o.kind, o.encoding) for o in report.outcomes if o.status == 200}
    assert {kind for kind, _ in answered} == {kind for kind, _ in MIX}  # every endpoint answered 200 ...
    assert {encoding for _, encoding in answered} == {"json", "msgpack"}  # ... and both encodings
    assert summary["rss_mb_end"] < summary["rss_mb_start"] + RSS_GROWTH_LIMIT_MB
    assert summary["latency_ms_200"]["p99"] is not None
