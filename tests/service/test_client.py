"""The thin robot client and its CLI against real servers: retries on 429 honouring Retry-After,
failover between HTTP replicas, health, and replaying a recorded request file."""

from __future__ import annotations

import json
import threading
import time

import pytest
from forewarn_client import Client, ServerError, TransportError
from forewarn_client.cli import main as cli_main
from forewarn_wire import codec


def test_client_methods_over_http(server, rng, make, bundle):
    body = make.steer(rng, n=8)
    with Client(server.url, encoding="json") as c:
        doc = c.steer(body["task"], body["observation"], body["plans"], k=2, request_id="c-1")
        assert doc["request_id"] == "c-1" and len(doc["candidates"]) == 2
        assert len(c.narrate(body["observation"], body["plans"][:2])["narrations"]) == 2
        assert len(c.verify("t", narrations=["a", "b"])["results"]) == 2
        assert c.info()["bundle"]["id"] == bundle.bundle_id
        health = c.health()
        assert health["live"] and health["ready"] and health["status"]["status"] == "ready"


def test_retries_on_429_honour_retry_after_and_then_succeed(strict_server, rng, make):
    body = make.steer(rng, n=24, k=6)
    clients = [Client(strict_server.url, api_key="s3cret", retries=8, max_wait_s=1.0) for _ in range(5)]
    results, started = [], time.monotonic()
    barrier = threading.Barrier(len(clients))

    def fire(c):
        barrier.wait()
        results.append(c.steer(body["task"], body["observation"], body["plans"], k=6))

    threads = [threading.Thread(target=fire, args=(c,)) for c in clients]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(results) == 5 and all("chosen" in r for r in results)
    retried = [c for c in clients if c.counters["retries"]]
    assert retried  # the queue of one turned some away with 429 ...
    assert time.monotonic() - started >= 1.0  # ... and they waited the server's Retry-After (1 s)
    for c in clients:
        c.close()


def test_no_retry_on_client_errors(server, rng, make):
    body = make.steer(rng, n=4)
    with Client(server.url, retries=5) as c:
        with pytest.raises(ServerError) as err:
            c.steer(body["task"], body["observation"], body["plans"][:, :8])
        assert err.value.status == 422 and c.counters["retries"] == 0


def test_http_failover_to_the_next_replica(server, rng, make, free_port):
    dead = f"http://127.0.0.1:{free_port()}"
    body = make.steer(rng, n=4)
    with Client([dead, server.url], timeout_s=5) as c:
        assert "chosen" in c.steer(body["task"], body["observation"], body["plans"])
        assert c.counters["failovers"] == 1
    with Client(dead, timeout_s=1, retries=1, backoff_s=0.01) as c:
        with pytest.raises(TransportError):
            c.info()
        health = c.health()
        assert health["server"] == dead and health["live"] is False and health["ready"] is False


def test_cli_replays_a_request_file_and_prints_percentiles(server, rng, make, tmp_path, capsys):
    episode = codec.write_request_file(tmp_path / "episode.msgpack", [make.steer(rng, n=6) for _ in range(3)])
    out = tmp_path / "report.json"
    assert cli_main(["steer", "--server", server.url, "--episode", str(episode), "--repeat", "2",
                     "--concurrency", "2", "--json-out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "steer: 6/6 ok" in text and "p50" in text and "p95" in text and "server median ms" in text
    report = json.loads(out.read_text())
    assert report["ok"] == 6 and report["latency_ms"]["p50"] > 0 and report["server_stages_ms"]["narrate"] > 0


def test_cli_synth_writes_requests_the_server_accepts(server, tmp_path, capsys):
    path = tmp_path / "synth.json"
    assert cli_main(["synth", "--server", server.url, "--out", str(path), "--count", "2", "--plans", "5"]) == 0
    endpoint, requests = codec.read_request_file(path)
    assert endpoint == "steer" and len(requests) == 2
    assert cli_main(["steer", "--server", server.url, "--episode", str(path), "--encoding", "json"]) == 0
    assert "steer: 2/2 ok" in capsys.readouterr().out


def test_cli_over_zenoh_and_health(server, rng, make, tmp_path, capsys):
    episode = codec.write_request_file(tmp_path / "e.json", [make.steer(rng, n=4)])
    assert cli_main(["steer", "--server", f"zenoh:{server.zenoh_endpoint}", "--episode", str(episode)]) == 0
    assert "steer: 1/1 ok" in capsys.readouterr().out
    assert cli_main(["health", "--server", server.url]) == 0
    assert json.loads(capsys.readouterr().out)["ready"] is True


def test_the_client_package_does_not_import_torch():
    import subprocess
    import sys

    code = ("import sys, forewarn_client, forewarn_client.cli; c = forewarn_client.Client('http://127.0.0.1:1'); "
            "print('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.strip() == "False", out.stderr


# ---------------------------------------------------------------- deadlines and pub/sub duplicates over zenoh


@pytest.fixture
def hung_replica(free_port):
    """A zenoh peer that poses as replica "hung-1": a liveliness token and a steer queryable that never
    replies (what a client sees of a replica that is alive but stuck)."""
    import zenoh
    from forewarn_wire.zenoh_session import zenoh_config

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = zenoh.open(zenoh_config(mode="peer", listen=[endpoint], multicast_scouting=False))
    held = []  # queries held unanswered; dropping one would tell the client that no reply comes
    entities = [session.liveliness().declare_token("forewarn/servers/hung-1"),
                session.declare_queryable("forewarn/hung-1/steer", held.append, complete=True)]
    yield endpoint
    held.clear()
    for entity in entities:
        entity.undeclare()
    session.close()


def test_a_body_deadline_bounds_every_attempt_and_the_whole_call(hung_replica, rng, make):
    """Against a replica that never answers, a 1.5 s deadline ends the call within the deadline + the
    grace for the server's 504, however long the attempt timeout and however many retries."""
    from forewarn_client.client import DEADLINE_GRACE_S

    body = make.steer(rng, n=4)
    with Client.zenoh([hung_replica], timeout_s=30, retries=5, multicast_scouting=False) as client:
        assert client.wait_for_servers(1, 10) == ["hung-1"]
        t0 = time.monotonic()
        with pytest.raises(TransportError, match="deadline of 1500 ms"):
            client.steer(body["task"], body["observation"], body["plans"], deadline_ms=1500)
        assert time.monotonic() - t0 <= 1.5 + DEADLINE_GRACE_S + 0.5


def test_a_second_result_for_one_request_is_dropped_and_counted(free_port):
    """Two replicas answering one pub/sub request (a stand-in beside a late owner): the robot's callback
    runs once per request id; the second answer is counted in counters["duplicates"]."""
    import zenoh
    from forewarn_wire.zenoh_session import result_attachment, zenoh_config

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    publisher = zenoh.open(zenoh_config(mode="peer", listen=[endpoint], multicast_scouting=False))
    got = []
    try:
        with Client.zenoh([endpoint], multicast_scouting=False) as robot:
            robot.on_steer_result("arm-dup", lambda result, error: got.append(result or error.status))
            time.sleep(0.5)
            key = "forewarn/robots/arm-dup/steer/result"
            for server_id in ("replica-x", "replica-y"):
                publisher.put(key, codec.encode_msgpack({"request_id": "dup.1"}),
                              encoding=zenoh.Encoding(codec.MSGPACK), attachment=result_attachment("dup.1", server_id))
            publisher.put(key, codec.encode_json({"request_id": "dup.2"}), encoding=zenoh.Encoding(codec.JSON),
                          attachment=result_attachment("dup.2", "replica-x"))
            end = time.monotonic() + 5
            while len(got) < 2 and time.monotonic() < end:
                time.sleep(0.05)
            time.sleep(0.3)
            assert got == [{"request_id": "dup.1"}, {"request_id": "dup.2"}]  # JSON results decoded too
            assert robot.counters["duplicates"] == 1
    finally:
        publisher.close()
