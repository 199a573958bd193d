"""bench.bundle_latency: two real servers, the same requests to each in turn, every stage timed and
the ratio against the baseline reported."""

from bench.bundle_latency import markdown, measure
from bench.service_latency import fixed_requests
from service.metrics import STAGES


def test_both_bundles_answer_the_same_requests_and_the_ratio_is_reported(bundle):
    requests, source = fixed_requests(bundle, 2)
    assert source == "synthetic"  # the tiny bundle is no simulator task's
    results = measure({"baseline": bundle.path, "bundle": bundle.path}, requests, threads=1)
    for name in ("baseline", "bundle"):
        assert set(results[name]) == {"end_to_end", *STAGES}
        assert results[name]["end_to_end"]["n"] == 2 and results[name]["end_to_end"]["median"] > 0
    md = markdown({"bundle": "b", "baseline": "a", "requests": "2 synthetic", "machine": "m", "threads": 1,
                   "results": results})
    ratio = next(line for line in md.splitlines() if line.startswith("| ratio of medians"))
    assert ratio.count("x") >= 2
