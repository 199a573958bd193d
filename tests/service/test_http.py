"""The HTTP API against a real uvicorn on loopback, in both encodings."""

from __future__ import annotations

import threading

import httpx
import msgpack
import numpy as np
import pytest
from forewarn_wire import codec

ENCODINGS = ["application/json", "application/msgpack"]


def post(url: str, path: str, body: dict, media: str = codec.MSGPACK, **headers) -> httpx.Response:
    return httpx.post(f"{url}{path}", content=codec.encode(body, media),
                      headers={"Content-Type": media, "Accept": media, **headers}, timeout=60)


def decoded(r: httpx.Response):
    return codec.decode(r.content, r.headers["content-type"])


def assert_problem(r: httpx.Response, status: int, loc: list | None = None) -> dict:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    doc = r.json()
    assert doc["status"] == status and doc["type"].startswith("urn:forewarn:problem:") and doc["title"]
    assert r.headers["x-request-id"] == doc["request_id"]
    if loc is not None:
        assert any(e["loc"][:len(loc)] == loc for e in doc["errors"]), doc["errors"]
    return doc


# ---------------------------------------------------------------- probes, info, metrics


def test_health_ready_and_info_describe_the_bundle(server, bundle):
    assert httpx.get(f"{server.url}/healthz").json() == {"status": "ok"}
    ready = httpx.get(f"{server.url}/readyz").json()
    assert ready["status"] == "ready" and ready["bundle"] == bundle.bundle_id and ready["zenoh"]["state"] == "open"
    info = httpx.get(f"{server.url}/info").json()
    assert info["observation"]["cameras"] == ["front", "wrist"]
    assert info["observation"]["image_shape"] == [64, 64, 3] and info["observation"]["proprio_dim"] == 8
    assert info["action"] | {"normalization": None} == {"dim": 8, "horizon": 64, "normalization": None}
    assert info["latent"]["dim"] == bundle.world_model.latent_dim and info["latent"]["n_states"] == 16
    assert info["limits"]["max_plans"] == 64 and info["limits"]["max_k"] == 8
    assert info["k"] == 4 and info["api_version"] == "1" and info["bundle"]["id"] == bundle.bundle_id


def test_info_in_msgpack_when_asked(server):
    r = httpx.get(f"{server.url}/info", headers={"Accept": codec.MSGPACK})
    assert r.headers["content-type"] == codec.MSGPACK
    assert codec.decode_msgpack(r.content)["action"]["horizon"] == 64


def test_metrics_expose_stage_histograms_requests_queue_and_batches(server, rng, make):
    assert post(server.url, "/steer", make.steer(rng)).status_code == 200
    text = httpx.get(f"{server.url}/metrics").text
    for stage in ("queue", "aggregate", "world_model", "narrate", "verify", "total"):
        assert f'forewarn_stage_seconds_bucket{{le="0.001",stage="{stage}"}}' in text
        assert f'forewarn_stage_seconds_bucket{{le="10.0",stage="{stage}"}}' in text
    assert 'forewarn_requests_total{endpoint="steer",status="200",transport="http"}' in text
    assert "forewarn_queue_depth " in text and "forewarn_batch_requests_count" in text


def test_stats_snapshot_and_dashboard_page(server, rng, make):
    post(server.url, "/steer", make.steer(rng, task="stats check"))
    stats = httpx.get(f"{server.url}/stats").json()
    assert stats["ready"] is True and stats["stages_ms"]["total"]["count"] >= 1
    assert stats["stages_ms"]["narrate"]["p50"] > 0
    assert any(d["task"] == "stats check" for d in stats["decisions"])
    page = httpx.get(f"{server.url}/dashboard")
    assert page.status_code == 200 and "text/html" in page.headers["content-type"] and "stats" in page.text


# ---------------------------------------------------------------- the model endpoints


@pytest.mark.parametrize("media", ENCODINGS)
def test_steer_answers_the_design_response(server, rng, make, media):
    body = make.steer(rng, n=12, k=3)
    r = post(server.url, "/steer", body, media, **{"X-Request-Id": "robot-7.step-42"})
    assert r.status_code == 200 and r.headers["content-type"] == media
    assert r.headers["x-request-id"] == "robot-7.step-42"
    doc = decoded(r)
    assert doc["request_id"] == "robot-7.step-42"
    assert len(doc["candidates"]) == 3 and 0 <= doc["chosen"] < 3
    members = sorted(i for c in doc["candidates"] for i in c["members"])
    assert members == list(range(12))  # the modes partition the input plans
    chosen = doc["candidates"][doc["chosen"]]
    np.testing.assert_allclose(np.asarray(doc["plan"]), np.asarray(chosen["plan"]))
    # the chosen plan is one of its mode's own member plans (the medoid), as sampled by the policy
    assert any(np.array_equal(np.asarray(chosen["plan"], np.float32), body["plans"][i]) for i in chosen["members"])
    scores = [c["score"] for c in doc["candidates"]]
    assert doc["chosen"] == int(np.argmax(scores)) and abs(sum(scores) - 1) < 1e-4
    assert doc["abstain"] == (not any(c["p_success"] >= doc["threshold"] for c in doc["candidates"]))
    assert all(isinstance(c["narration"], str) for c in doc["candidates"])
    assert set(doc["timings_ms"]) == {"queue", "aggregate", "world_model", "narrate", "verify", "total"}
    assert doc["timings_ms"]["total"] >= doc["timings_ms"]["narrate"] > 0


def test_json_and_msgpack_give_the_same_answer(server, rng, make):
    body = make.steer(rng, n=10)
    a, b = (decoded(post(server.url, "/steer", body, media)) for media in ENCODINGS)
    assert a["chosen"] == b["chosen"] and [c["narration"] for c in a["candidates"]] == \
        [c["narration"] for c in b["candidates"]]
    np.testing.assert_allclose(np.asarray(a["plan"]), b["plan"], atol=1e-6)


def test_msgpack_response_body_is_openpi_numpy_maps(server, rng, make):
    r = post(server.url, "/steer", make.steer(rng))
    raw = msgpack.unpackb(r.content)
    plan = raw["plan"]
    assert plan[b"__ndarray__"] is True and plan[b"dtype"] == "<f4" and plan[b"shape"] == [64, 8]
    arr = np.ndarray(buffer=plan[b"data"], dtype=np.dtype(plan[b"dtype"]), shape=plan[b"shape"])  # openpi's unpack
    np.testing.assert_array_equal(arr, codec.decode_msgpack(r.content)["plan"])


def test_accept_header_picks_the_response_encoding(server, rng, make):
    body = make.steer(rng, n=6)
    r = httpx.post(f"{server.url}/steer", content=codec.encode_json(body),
                   headers={"Content-Type": codec.JSON, "Accept": codec.MSGPACK}, timeout=60)
    assert r.headers["content-type"] == codec.MSGPACK and "plan" in codec.decode_msgpack(r.content)


def test_no_aggregation_when_n_at_most_k(server, rng, make):
    body = make.steer(rng, n=3, k=5)
    doc = decoded(post(server.url, "/steer", body))
    assert [c["members"] for c in doc["candidates"]] == [[0], [1], [2]]
    assert doc["timings_ms"]["aggregate"] < 50


def test_steer_can_return_latents_and_omit_candidate_plans(server, rng, make):
    doc = decoded(post(server.url, "/steer", make.steer(rng, n=8, k=2, **{"return": {"plans": False,
                                                                                    "latents": True}})))
    assert all("plan" not in c and np.asarray(c["latents"]).shape == (16, 40) for c in doc["candidates"])
    assert np.asarray(doc["plan"]).shape == (64, 8)


@pytest.mark.parametrize("media", ENCODINGS)
def test_narrate_one_narration_per_plan(server, rng, make, media):
    plans, _ = make.plans(rng, n=5)
    doc = decoded(post(server.url, "/narrate", {"observation": make.observation(rng), "plans": plans}, media))
    assert len(doc["narrations"]) == 5 and all(isinstance(n, str) for n in doc["narrations"])
    assert doc["timings_ms"]["aggregate"] == 0 and doc["timings_ms"]["world_model"] > 0


@pytest.mark.parametrize("media", ENCODINGS)
def test_verify_plans_or_narrations(server, rng, make, media):
    plans, _ = make.plans(rng, n=4)
    with_plans = decoded(post(server.url, "/verify", {"task": "pick the cup", "observation": make.observation(rng),
                                                      "plans": plans}, media))
    assert len(with_plans["results"]) == 4
    narrations = [r["narration"] for r in with_plans["results"]]
    text = decoded(post(server.url, "/verify", {"task": "pick the cup", "narrations": narrations}, media))
    assert text["timings_ms"]["world_model"] == 0
    for a, b in zip(with_plans["results"], text["results"], strict=True):  # same narrations, same judgement
        assert a["narration"] == b["narration"] and abs(a["p_success"] - b["p_success"]) < 1e-4
        assert b["ok"] == (b["p_success"] >= text["threshold"])


def test_verify_more_plans_than_option_labels(server, rng, make):
    doc = decoded(post(server.url, "/verify", {"task": "pick the cup", "narrations": [f"step {i}" for i in range(20)]
                                               + ["the cup falls"] * 6}))
    assert len(doc["results"]) == 26


def test_abstains_when_no_candidate_reaches_the_threshold(strict_server, rng, make):
    doc = decoded(post(strict_server.url, "/steer", make.steer(rng, n=6), Authorization="Bearer s3cret"))
    assert doc["threshold"] == 1.0 and doc["abstain"] is True and not any(c["ok"] for c in doc["candidates"])


# ---------------------------------------------------------------- errors


def _bad(rng, make, **change):
    body = make.steer(rng, n=6)
    for path, value in change.items():
        target = body
        *parents, leaf = path.split("__")
        for p in parents:
            target = target[p]
        if value is None:
            del target[leaf]
        else:
            target[leaf] = value
    return body


BAD_REQUESTS = {
    "plans rank": (dict(plans=np.zeros((64, 8), np.float32)), ["body", "plans"]),
    "plans horizon": (dict(plans=np.zeros((6, 32, 8), np.float32)), ["body", "plans"]),
    "plans action dim": (dict(plans=np.zeros((6, 64, 7), np.float32)), ["body", "plans"]),
    "plans NaN": (dict(plans=np.full((6, 64, 8), np.nan, np.float32)), ["body", "plans"]),
    "plans Inf": (dict(plans=np.full((2, 64, 8), np.inf, np.float32)), ["body", "plans"]),
    "plans empty": (dict(plans=np.zeros((0, 64, 8), np.float32)), ["body", "plans"]),
    "plans strings": (dict(plans=[[["a"] * 8] * 64]), ["body", "plans"]),
    "plans ragged": (dict(plans=[[[0.0] * 8] * 64, [[0.0] * 7] * 64]), ["body", "plans"]),
    "plans missing": (dict(plans=None), ["body", "plans"]),
    "unknown camera": (dict(observation__images__side=np.zeros((64, 64, 3), np.uint8)),
                       ["body", "observation", "images", "side"]),
    "missing camera": (dict(observation__images__wrist=None), ["body", "observation", "images"]),
    "image size": (dict(observation__images__front=np.zeros((32, 32, 3), np.uint8)),
                   ["body", "observation", "images", "front"]),
    "image float": (dict(observation__images__front=np.full((64, 64, 3), 0.5, np.float32)),
                    ["body", "observation", "images", "front"]),
    "proprio dim": (dict(observation__proprio=np.zeros(5, np.float32)), ["body", "observation", "proprio"]),
    "proprio NaN": (dict(observation__proprio=np.array([np.nan] * 8)), ["body", "observation", "proprio"]),
    "k zero": (dict(k=0), ["body", "k"]),
    "k string": (dict(k="6"), ["body", "k"]),
    "task blank": (dict(task="   "), ["body", "task"]),
    "task missing": (dict(task=None), ["body", "task"]),
    "unknown field": (dict(temperature=0.7), ["body", "temperature"]),
    "deadline negative": (dict(deadline_ms=-5), ["body", "deadline_ms"]),
}


@pytest.mark.parametrize("media", ENCODINGS)
@pytest.mark.parametrize("case", list(BAD_REQUESTS))
def test_bad_requests_get_422_naming_the_field(server, rng, make, media, case):
    change, loc = BAD_REQUESTS[case]  # over JSON, NaN and Inf travel as the NaN / Infinity literals
    assert_problem(post(server.url, "/steer", _bad(rng, make, **change), media), 422, loc)


@pytest.mark.parametrize("body, loc", [
    ({"task": "t"}, ["body"]),
    ({"task": "t", "narrations": ["a"], "plans": np.zeros((1, 64, 8), np.float32)}, ["body"]),
    ({"task": "t", "narrations": []}, ["body", "narrations"]),
    ({"task": "t", "narrations": ["fine", "  "]}, ["body", "narrations", 1]),
])
def test_verify_needs_exactly_one_source(server, body, loc):
    assert_problem(post(server.url, "/verify", body), 422, loc)


def test_lone_surrogates_in_json_strings_get_422(server, rng, make):
    text = codec.encode_json(make.steer(rng, n=2, task="TASK")).replace(b'"TASK"', b'"pick \\ud800 up"')
    r = httpx.post(f"{server.url}/steer", content=text, headers={"Content-Type": codec.JSON})
    assert_problem(r, 422, ["body", "task"])
    r = httpx.post(f"{server.url}/verify", content=b'{"task": "t", "narrations": ["ok", "\\udfff"]}',
                   headers={"Content-Type": codec.JSON})
    assert_problem(r, 422, ["body", "narrations", 1])


def test_undecodable_bodies_get_422(server):
    r = httpx.post(f"{server.url}/steer", content=b"\x93\x01", headers={"Content-Type": codec.MSGPACK})
    assert_problem(r, 422, ["body"])
    r = httpx.post(f"{server.url}/steer", content=b"[1, 2", headers={"Content-Type": codec.JSON})
    assert "invalid JSON" in assert_problem(r, 422, ["body"])["detail"]
    r = httpx.post(f"{server.url}/steer", content=b"[1, 2]", headers={"Content-Type": codec.JSON})
    assert_problem(r, 422, ["body"])


def test_413_for_bodies_and_counts_over_the_limits(server, rng, make):
    big = httpx.post(f"{server.url}/steer", content=b"0" * 2_100_000, headers={"Content-Type": codec.JSON})
    assert_problem(big, 413, ["body"])
    plans, _ = make.plans(rng, n=65, t=64)
    assert_problem(post(server.url, "/steer", _bad(rng, make, plans=plans)), 413, ["body", "plans"])
    assert_problem(post(server.url, "/steer", _bad(rng, make, k=9)), 413, ["body", "k"])
    assert_problem(post(server.url, "/steer", _bad(rng, make, task="x" * 301)), 413, ["body", "task"])
    assert_problem(post(server.url, "/verify", {"task": "t", "narrations": ["n"] * 27}), 413,
                   ["body", "narrations"])


def test_415_404_405_are_problems(server):
    r = httpx.post(f"{server.url}/steer", content=b"task=x",
                   headers={"Content-Type": "application/x-www-form-urlencoded"})
    assert_problem(r, 415, ["header", "content-type"])
    assert_problem(httpx.get(f"{server.url}/no/such/path"), 404)
    assert_problem(httpx.get(f"{server.url}/steer"), 405)


def test_request_id_is_generated_when_absent_and_taken_from_the_body(server, rng, make):
    r = post(server.url, "/steer", make.steer(rng, n=4))
    assert len(r.headers["x-request-id"]) == 32 and decoded(r)["request_id"] == r.headers["x-request-id"]
    r = post(server.url, "/steer", make.steer(rng, n=4, request_id="body-id-1"))
    assert r.headers["x-request-id"] == "body-id-1" == decoded(r)["request_id"]
    r = post(server.url, "/steer", make.steer(rng, n=4), **{"X-Request-Id": "bad id with spaces"})
    assert r.headers["x-request-id"] != "bad id with spaces"


def test_401_without_or_with_a_wrong_key(strict_server, rng, make):
    body = make.steer(rng, n=4)
    assert_problem(post(strict_server.url, "/steer", body), 401)
    r = post(strict_server.url, "/steer", body, Authorization="Bearer wrong")
    assert assert_problem(r, 401) and r.headers["www-authenticate"].startswith("Bearer")
    assert_problem(httpx.get(f"{strict_server.url}/info"), 401)
    assert post(strict_server.url, "/steer", body, Authorization="Bearer s3cret").status_code == 200
    assert httpx.get(f"{strict_server.url}/readyz").status_code == 200  # probes stay open


def test_429_with_retry_after_when_the_queue_is_full(strict_server, rng, make):
    body = make.steer(rng, n=24, k=6)
    responses: list[httpx.Response] = []
    barrier = threading.Barrier(8)

    def fire():
        barrier.wait()
        responses.append(post(strict_server.url, "/steer", body, Authorization="Bearer s3cret"))

    threads = [threading.Thread(target=fire) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    codes = sorted(r.status_code for r in responses)
    assert set(codes) == {200, 429} and codes.count(200) >= 1, codes
    for r in responses:
        if r.status_code == 429:
            assert_problem(r, 429)
            assert int(r.headers["retry-after"]) >= 1


def test_504_when_the_deadline_passes(server, rng, make):
    doc = assert_problem(post(server.url, "/steer", make.steer(rng, n=12, deadline_ms=1)), 504)
    assert "deadline" in doc["detail"]


def test_concurrent_requests_are_batched_and_answer_as_sequential_ones(server, rng, make):
    bodies = [make.steer(rng, n=8 + 2 * i, task=f"task number {i}", k=3) for i in range(4)]
    sequential = [decoded(post(server.url, "/steer", b)) for b in bodies]
    assert all(d["batch"]["size"] == 1 for d in sequential)
    concurrent: dict[int, dict] = {}
    barrier = threading.Barrier(len(bodies))

    def fire(i):
        barrier.wait()
        concurrent[i] = decoded(post(server.url, "/steer", bodies[i]))

    threads = [threading.Thread(target=fire, args=(i,)) for i in range(len(bodies))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert max(d["batch"]["size"] for d in concurrent.values()) > 1  # they really shared a batch
    for i, seq in enumerate(sequential):
        con = concurrent[i]
        assert con["chosen"] == seq["chosen"]
        assert [c["members"] for c in con["candidates"]] == [c["members"] for c in seq["candidates"]]
        assert [c["narration"] for c in con["candidates"]] == [c["narration"] for c in seq["candidates"]]
        np.testing.assert_allclose([c["score"] for c in con["candidates"]], [c["score"] for c in seq["candidates"]],
                                   atol=1e-4)
        np.testing.assert_allclose([c["p_success"] for c in con["candidates"]],
                                   [c["p_success"] for c in seq["candidates"]], atol=1e-4)


def test_plan_representative_mean_returns_the_members_average(make_server, rng, make):
    srv = make_server(plan_representative="mean")
    body = make.steer(rng, n=12, k=3)
    doc = decoded(post(srv.url, "/steer", body))
    for c in doc["candidates"]:
        np.testing.assert_allclose(np.asarray(c["plan"]), body["plans"][c["members"]].mean(0), atol=1e-5)
