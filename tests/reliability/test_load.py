"""The CI variants of bench.load: 16 concurrent clients for 10 s over mixed endpoints and both
encodings against the main server (a queue of 8, batches of 4, so that overload is answered too);
and the capacity run (steer alone at rising concurrency) on a replica of its own."""

from __future__ import annotations

import pytest

from bench.load import MIX, print_capacity_table, print_table, run_capacity, run_load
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


def test_capacity_run_measures_every_level_and_batches_concurrent_robots(bundle_dir, tmp_path):
    s = run_capacity(bundle_dir, [1, 4], duration_s=4.0, threads=1, n_plans=12, log_dir=tmp_path,
                     settings={"narration_tokens": 8})
    print_capacity_table(s)
    assert [level["clients"] for level in s["levels"]] == [1, 4] and s["cold_start_s"] > 0
    one, four = s["levels"]
    for level in s["levels"]:
        assert level["problems"] == [] and set(level["statuses"]) == {"200"}
        assert level["decisions"] >= level["clients"]
        assert level["decisions_per_s"] == pytest.approx(level["decisions"] / level["wall_s"])
        assert 1.0 <= level["mean_batch"] <= level["clients"]
    assert one["mean_batch"] == 1.0 and four["mean_batch"] > 1.0  # concurrent robots share batches
