"""The zenoh bridge with two (and more) real sessions on loopback: queryables, reply_err, pub/sub with
newest-wins, liveliness tokens, stats, client failover between replicas, payloads without an encoding,
and readiness that waits for the bridge."""

from __future__ import annotations

import json
import threading
import time

import httpx
import numpy as np
import pytest
import zenoh
from forewarn_client import Client, ServerError
from forewarn_wire import codec
from forewarn_wire.zenoh_session import read_result_attachment, zenoh_config

from service.server import create_server
from service.zenoh_bridge import ZenohBridge
from tests.service.conftest import service_settings


@pytest.fixture(scope="module")
def zclient(server):
    c = Client.zenoh([server.zenoh_endpoint], timeout_s=20)
    assert c.wait_for_servers(1, 10) == ["replica-a"]
    yield c
    c.close()


@pytest.fixture(scope="module")
def session(server):
    s = zenoh.open(zenoh_config(mode="peer", connect=[server.zenoh_endpoint], multicast_scouting=False))
    time.sleep(0.3)
    yield s
    s.close()


def _get(session, key: str, payload: bytes | None, encoding: str | None = codec.MSGPACK):
    kwargs = {"timeout": 20.0}
    if payload is not None:
        kwargs["payload"] = payload
    if payload is not None and encoding is not None:
        kwargs["encoding"] = zenoh.Encoding(encoding)
    replies = list(session.get(key, **kwargs))
    assert len(replies) == 1
    return replies[0]


def test_queryable_steer_matches_http(server, zclient, rng, make):
    import httpx

    body = make.steer(rng, n=10, k=3)
    over_zenoh = zclient.steer(body["task"], body["observation"], body["plans"], k=3)
    r = httpx.post(f"{server.url}/steer", content=codec.encode_msgpack({**body, "k": 3}),
                   headers={"Content-Type": codec.MSGPACK, "Accept": codec.MSGPACK}, timeout=60)
    over_http = codec.decode_msgpack(r.content)
    assert over_zenoh["chosen"] == over_http["chosen"]
    assert [c["narration"] for c in over_zenoh["candidates"]] == [c["narration"] for c in over_http["candidates"]]
    np.testing.assert_array_equal(over_zenoh["plan"], over_http["plan"])


def test_queryables_narrate_verify_info(zclient, rng, make, bundle):
    plans, _ = make.plans(rng, n=3)
    obs = make.observation(rng)
    assert len(zclient.narrate(obs, plans)["narrations"]) == 3
    assert len(zclient.verify("pick the cup", observation=obs, plans=plans)["results"]) == 3
    assert len(zclient.verify("pick the cup", narrations=["it lifts the cup"])["results"]) == 1
    assert zclient.info()["bundle"]["id"] == bundle.bundle_id


def test_shared_any_key_and_json_payloads(session, rng, make):
    body = make.steer(rng, n=6)
    reply = _get(session, "forewarn/any/steer", codec.encode_json(body), codec.JSON)
    assert reply.ok is not None and str(reply.ok.encoding).startswith(codec.JSON)
    assert len(json.loads(reply.ok.payload.to_bytes())["candidates"]) == 4


def test_a_json_payload_without_an_encoding_is_answered_in_json(session, rng, make):
    """zenoh's CLI (`z_get -p '{...}'`) sends JSON as zenoh/bytes: sniffed, and answered in JSON."""
    body = make.steer(rng, n=6, request_id="no-encoding.1")
    reply = _get(session, "forewarn/any/steer", b"  " + codec.encode_json(body), encoding=None)
    assert reply.ok is not None, reply.err.payload.to_bytes()[:300]
    assert str(reply.ok.encoding).startswith(codec.JSON)
    answer = json.loads(reply.ok.payload.to_bytes())
    assert answer["request_id"] == "no-encoding.1" and len(answer["candidates"]) == 4
    # the same for a malformed one: the 422 names a JSON problem, not "invalid msgpack"
    reply = _get(session, "forewarn/any/steer", b'{"task": "pick"', encoding=None)
    problem = json.loads(reply.err.payload.to_bytes())
    assert problem["status"] == 422 and "msgpack" not in problem["detail"], problem


def test_a_json_pubsub_request_without_an_encoding_gets_a_json_result(session, rng, make):
    got, samples = threading.Event(), []
    sub = session.declare_subscriber("forewarn/robots/arm-json/steer/result",
                                     lambda sample: (samples.append(sample), got.set()))
    try:
        time.sleep(0.3)
        session.put("forewarn/robots/arm-json/steer/request",
                    codec.encode_json(make.steer(rng, n=6, request_id="arm-json.0")))
        assert got.wait(20)
    finally:
        sub.undeclare()
    assert str(samples[0].encoding).startswith(codec.JSON)
    assert json.loads(samples[0].payload.to_bytes())["request_id"] == "arm-json.0"
    assert read_result_attachment(samples[0].attachment) == {"request_id": "arm-json.0", "server_id": "replica-a"}


@pytest.mark.parametrize("payload, loc", [
    (b"\xc1garbage", ["body"]),
    (codec.encode_msgpack({"task": "t"}), ["body", "observation"]),
    (b"", ["body"]),
])
def test_malformed_payloads_get_reply_err_and_the_bridge_keeps_serving(session, zclient, rng, make, payload, loc):
    reply = _get(session, "forewarn/replica-a/steer", payload)
    assert reply.ok is None and str(reply.err.encoding).startswith(codec.PROBLEM_JSON)
    problem = json.loads(reply.err.payload.to_bytes())
    assert problem["status"] == 422 and any(e["loc"][:len(loc)] == loc for e in problem["errors"])
    body = make.steer(rng, n=4)
    assert "chosen" in zclient.steer(body["task"], body["observation"], body["plans"])


def test_client_raises_server_error_naming_the_field(zclient, rng, make):
    body = make.steer(rng, n=4)
    body["observation"]["images"]["side"] = body["observation"]["images"].pop("wrist")
    with pytest.raises(ServerError) as err:
        zclient.steer(body["task"], body["observation"], body["plans"])
    assert err.value.status == 422
    assert ["body", "observation", "images", "side"] in [e["loc"] for e in err.value.errors]


def test_deadline_over_zenoh_gets_504(zclient, rng, make):
    body = make.steer(rng, n=12)
    with pytest.raises(ServerError) as err:
        zclient.steer(body["task"], body["observation"], body["plans"], deadline_ms=1)
    assert err.value.status == 504


def _collect_results(client, robot):
    results, errors, event = [], [], threading.Event()

    def on_result(result, error):
        (results if error is None else errors).append(result if error is None else error)
        event.set()

    client.on_steer_result(robot, on_result)
    time.sleep(0.3)  # let the subscriber's declaration reach the server
    return results, errors, event


def test_pubsub_round_trip(zclient, rng, make):
    results, errors, event = _collect_results(zclient, "arm-1")
    body = make.steer(rng, n=6)
    zclient.publish_steer("arm-1", body["task"], body["observation"], body["plans"], request_id="arm-1.0")
    assert event.wait(20) and not errors
    assert results[0]["request_id"] == "arm-1.0" and len(results[0]["candidates"]) == 4


def test_pubsub_bad_request_publishes_a_problem(zclient, rng, make):
    results, errors, event = _collect_results(zclient, "arm-2")
    body = make.steer(rng, n=6)
    zclient.publish_steer("arm-2", body["task"], body["observation"], body["plans"][:, :10])
    assert event.wait(20) and not results
    assert errors[0].status == 422 and ["body", "plans"] in [e["loc"] for e in errors[0].errors]


def test_pubsub_newest_waiting_request_wins(server, zclient, rng, make):
    """The first runs; 1 and 2 are replaced while they wait (each answered 409, naming its successor);
    3 runs after the first. Every request gets exactly one answer."""
    results, errors, _ = _collect_results(zclient, "arm-3")
    body = make.steer(rng, n=12)
    superseded = lambda: server.engine.metrics.registry.get_sample_value("forewarn_superseded_total")  # noqa: E731
    before = superseded()
    for i in range(4):
        zclient.publish_steer("arm-3", body["task"], body["observation"], body["plans"], request_id=f"arm-3.{i}")
    end = time.monotonic() + 20
    while len(results) < 2 and time.monotonic() < end:
        time.sleep(0.05)
    time.sleep(0.5)  # nothing else may arrive
    assert [r["request_id"] for r in results] == ["arm-3.0", "arm-3.3"]
    assert [(e.status, e.problem["request_id"]) for e in errors] == [(409, "arm-3.1"), (409, "arm-3.2")]
    assert "arm-3.2" in errors[0].problem["detail"] and "arm-3.3" in errors[1].problem["detail"]
    assert superseded() - before == 2


def test_periodic_stats_are_published(session):
    got = threading.Event()
    docs = []

    def on_stats(sample):
        docs.append(json.loads(sample.payload.to_bytes()))
        got.set()

    sub = session.declare_subscriber("forewarn/servers/*/stats", on_stats)
    try:
        assert got.wait(5)
    finally:
        sub.undeclare()
    assert docs[0]["server_id"] == "replica-a" and "stages_ms" in docs[0] and "queue_depth" in docs[0]


def test_api_key_over_zenoh(strict_server, rng, make):
    body = make.steer(rng, n=4)
    with Client.zenoh([strict_server.zenoh_endpoint], timeout_s=20, server_id="strict") as anonymous:
        with pytest.raises(ServerError) as err:
            anonymous.steer(body["task"], body["observation"], body["plans"])
        assert err.value.status == 401
    with Client.zenoh([strict_server.zenoh_endpoint], timeout_s=20, server_id="strict", api_key="s3cret") as keyed:
        assert "chosen" in keyed.steer(body["task"], body["observation"], body["plans"])


def test_liveliness_discovery_and_failover_between_replicas(server, rng, make, free_port):
    """Two more replicas (bridges on their own sessions over the same engine) and a hung one (a live
    token, nothing answering); the client connects to all, follows the tokens, and keeps getting
    answers when a replica leaves in order or stops answering without notice."""
    settings = server.app.state.settings
    replicas, endpoints = [], []
    for name in ("replica-b", "replica-c"):
        endpoints.append(f"tcp/127.0.0.1:{free_port()}")
        bridge = ZenohBridge(server.engine, settings.model_copy(update={"server_id": name,
                                                                         "zenoh_listen": [endpoints[-1]]}))
        bridge.start()
        replicas.append(bridge)
    endpoints.append(f"tcp/127.0.0.1:{free_port()}")
    hung = zenoh.open(zenoh_config(mode="peer", listen=[endpoints[-1]], multicast_scouting=False))
    body = make.steer(rng, n=6)
    try:
        with Client.zenoh(endpoints, timeout_s=3, retries=3, backoff_s=0.05) as client:
            assert client.wait_for_servers(2, 10) == ["replica-b", "replica-c"]
            assert "chosen" in client.steer(body["task"], body["observation"], body["plans"])
            replicas[0].close()  # an orderly exit: its token goes away
            end = time.monotonic() + 10
            while client.live_servers() != ["replica-c"] and time.monotonic() < end:
                time.sleep(0.05)
            assert client.live_servers() == ["replica-c"]
            assert "chosen" in client.steer(body["task"], body["observation"], body["plans"])
            token = hung.liveliness().declare_token("forewarn/servers/replica-0-hung")  # sorts first
            assert client.wait_for_servers(2, 10) == ["replica-0-hung", "replica-c"]
            failovers = client.counters["failovers"]
            assert "chosen" in client.steer(body["task"], body["observation"], body["plans"])
            assert client.counters["failovers"] == failovers + 1
            token.undeclare()
    finally:
        replicas[1].close()
        hung.close()


def test_client_mode_against_a_bridge_in_router_mode(server, rng, make, free_port):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    settings = server.app.state.settings.model_copy(update={"server_id": "routed", "zenoh_mode": "router",
                                                            "zenoh_listen": [endpoint]})
    bridge = ZenohBridge(server.engine, settings)
    bridge.start()
    try:
        assert bridge.status()["state"] == "open"
        body = make.steer(rng, n=4)
        with Client.zenoh([endpoint], mode="client", timeout_s=20) as client:
            assert client.wait_for_servers(1, 10) == ["routed"]
            assert "chosen" in client.steer(body["task"], body["observation"], body["plans"])
    finally:
        bridge.close()


def test_an_unreachable_zenoh_setting_leaves_http_serving(server):
    settings = server.app.state.settings.model_copy(update={"server_id": "broken",
                                                            "zenoh_listen": ["tcp/203.0.113.1:1"]})
    bridge = ZenohBridge(server.engine, settings)  # TEST-NET-3 address: not ours, so listening fails
    bridge.start()
    assert bridge.status()["state"] == "failed" and bridge.status()["error"]
    bridge.close()


def test_readyz_is_503_until_the_zenoh_bridge_is_open(bundle, serve_app, free_port):
    """zenoh on, its router not there yet: HTTP serves the model, but /readyz says 503 naming zenoh; once
    a router listens, the bridge's retry opens it and /readyz turns 200."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    settings = service_settings(zenoh=True, zenoh_mode="client", zenoh_connect=[endpoint], zenoh_listen=[],
                                zenoh_retry_s=0.3, server_id="late-router")
    srv = serve_app(create_server(settings, bundle=bundle), probe="/healthz")
    end = time.monotonic() + 60
    while srv.engine.state != "ready" and time.monotonic() < end:
        time.sleep(0.05)
    r = httpx.get(f"{srv.url}/readyz", timeout=5)
    assert r.status_code == 503 and r.headers["retry-after"], r.text
    doc = r.json()
    assert doc["not_ready"] == ["zenoh"] and doc["zenoh"]["state"] == "failed" and doc["state"] == "ready"
    assert "zenoh" in doc["detail"]
    router = zenoh.open(zenoh_config(mode="router", listen=[endpoint], multicast_scouting=False))
    try:
        end = time.monotonic() + 20
        while httpx.get(f"{srv.url}/readyz", timeout=5).status_code != 200 and time.monotonic() < end:
            time.sleep(0.1)
        r = httpx.get(f"{srv.url}/readyz", timeout=5)
        assert r.status_code == 200 and r.json()["zenoh"]["state"] == "open", r.text
        with Client.zenoh([endpoint], mode="client", timeout_s=20, server_id="late-router") as client:
            assert client.info()["server_id"] == "late-router"
    finally:
        srv.stop()
        router.close()
