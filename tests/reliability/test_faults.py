"""Faults: a replica killed under load (zenoh clients fail over, every request answered within its retry
budget); a server restarted while clients stream (zenoh pub/sub and HTTP pick up again); stalled HTTP
clients cut off by the read timeout without holding up others; no zenoh router reachable (HTTP keeps
serving, /readyz is 503 and says that zenoh is down and why)."""

from __future__ import annotations

import signal
import socket
import threading
import time

import httpx
import pytest
from forewarn_client import Client, ServerError, TransportError

from bench.load import request_bodies
from tests.reliability.conftest import AUTH, SERVER_SETTINGS

pytestmark = pytest.mark.timeout(180)
TIMEOUT_S, RETRIES, BACKOFF_S = 3.0, 3, 0.05
RETRY_BUDGET_S = (RETRIES + 1) * TIMEOUT_S + sum(BACKOFF_S * 2 ** i for i in range(RETRIES)) + 1.0


@pytest.fixture(scope="module")
def steer(fleet) -> dict:
    info = httpx.get(f"{fleet['a'].url}/info", timeout=10).json()
    body = request_bodies(info)["steer"]
    return {**body, "plans": body["plans"][:6], "k": 2}


def zenoh_client(*endpoints: str) -> Client:
    return Client.zenoh(list(endpoints), timeout_s=TIMEOUT_S, retries=RETRIES, backoff_s=BACKOFF_S,
                        multicast_scouting=False)


def steer_until(client: Client, body: dict, until: float, log: list, stop: threading.Event | None = None) -> None:
    """Steer in a loop until `until` (or `stop`); log (start, seconds, None or the error) per request."""
    while time.monotonic() < until and not (stop and stop.is_set()):
        t0 = time.monotonic()
        try:
            client.steer(body["task"], body["observation"], body["plans"], k=body["k"])
            log.append((t0, time.monotonic() - t0, None))
        except (ServerError, TransportError) as e:
            log.append((t0, time.monotonic() - t0, e))


def test_with_two_replicas_a_pubsub_request_gets_exactly_one_result(fleet, steer):
    """Both replicas subscribe to P/robots/*/steer/request; a robot's request must still be answered
    once, not once per replica."""
    client = zenoh_client(fleet["a"].zenoh_endpoint, fleet["b"].zenoh_endpoint)
    results: list[str] = []
    try:
        assert client.wait_for_servers(2, 15) == ["rel-a", "rel-b"]
        client.on_steer_result("arm-d", lambda result, error: results.append(result["request_id"] if error is None
                                                                              else f"error {error}"))
        time.sleep(0.5)
        for i in range(3):  # one at a time, so that none is superseded by a newer one
            client.publish_steer("arm-d", steer["task"], steer["observation"], steer["plans"], k=2,
                                 request_id=f"arm-d.{i}")
            end = time.monotonic() + 20
            while f"arm-d.{i}" not in results and time.monotonic() < end:
                time.sleep(0.05)
            time.sleep(1.0)  # a second answer would arrive by now
        assert results == ["arm-d.0", "arm-d.1", "arm-d.2"], results
    finally:
        client.close()


def test_killed_replica_under_load_every_request_answered_within_its_budget(fleet, steer):
    a, b = fleet["a"], fleet["b"]
    clients = [zenoh_client(a.zenoh_endpoint, b.zenoh_endpoint) for _ in range(4)]
    try:
        for c in clients:  # both replicas known: the client sends to rel-a (sorted first)
            assert c.wait_for_servers(2, 15) == ["rel-a", "rel-b"]
        logs: list[list] = [[] for _ in clients]
        start = time.monotonic()
        threads = [threading.Thread(target=steer_until, args=(c, steer, start + 9, log))
                   for c, log in zip(clients, logs, strict=True)]
        for t in threads:
            t.start()
        time.sleep(3)
        killed_at = time.monotonic()
        a.kill()
        for t in threads:
            t.join(9 + RETRY_BUDGET_S + 5)
        entries = [e for log in logs for e in log]
        errors = [e for _, _, e in entries if e is not None]
        assert not errors, errors[:5]
        assert max(seconds for _, seconds, _ in entries) <= RETRY_BUDGET_S
        assert any(t0 < killed_at for t0, _, _ in entries) and sum(t0 > killed_at + 1 for t0, _, _ in entries) >= 4
        # requests in flight on rel-a when it died were retried on rel-b; later ones went there directly
        assert sum(c.counters["failovers"] for c in clients) >= 1
        assert all(c.live_servers() == ["rel-b"] for c in clients)  # rel-a's token went with it
    finally:
        for c in clients:
            c.close()


def test_server_restarted_while_clients_stream_they_pick_up_again(fleet, steer):
    replica = fleet["b"]  # rel-a may lie dead from the test before
    results: list[tuple[float, str]] = []
    http_log: list = []
    stop = threading.Event()
    z = zenoh_client(replica.zenoh_endpoint)
    http = Client(replica.url, timeout_s=TIMEOUT_S, retries=1, backoff_s=BACKOFF_S, encoding="msgpack")
    try:
        assert z.wait_for_servers(1, 15) == ["rel-b"]
        z.on_steer_result("arm-r", lambda result, error: results.append((time.monotonic(), result["request_id"]))
                          if error is None else None)
        time.sleep(0.3)

        def publish() -> None:
            i = 0
            while not stop.wait(0.25):
                z.publish_steer("arm-r", steer["task"], steer["observation"], steer["plans"], k=2,
                                request_id=f"arm-r.{i}")
                i += 1

        publisher = threading.Thread(target=publish)
        http_thread = threading.Thread(target=steer_until, args=(http, steer, time.monotonic() + 60, http_log, stop))
        publisher.start()
        http_thread.start()
        time.sleep(2.5)
        assert results and http_log, "nothing answered before the restart"
        drained = replica.log().count("Application shutdown complete")
        # SIGTERM: a graceful drain, as in a rolling restart (uvicorn re-raises the signal once it is done)
        assert replica.stop() in (0, -signal.SIGTERM)
        assert replica.log().count("Application shutdown complete") == drained + 1
        replica.start().wait_ready()
        back = time.monotonic()
        end = back + 20
        while time.monotonic() < end and not (any(t > back for t, _ in results)
                                               and any(t0 > back and e is None for t0, _, e in http_log)):
            time.sleep(0.1)
        stop.set()
        publisher.join(10)
        http_thread.join(RETRY_BUDGET_S + 5)
        assert any(t > back for t, _ in results), "zenoh results did not come back after the restart"
        assert any(t0 > back and e is None for t0, _, e in http_log), "HTTP did not come back after the restart"
        ids = [rid for _, rid in results]
        assert len(ids) == len(set(ids)), "a pub/sub result came twice"
        assert all(isinstance(e, TransportError | ServerError) and seconds <= RETRY_BUDGET_S
                   for _, seconds, e in http_log if e is not None)
    finally:
        stop.set()
        http.close()
        z.close()


# ---------------------------------------------------------------- slow and stalled HTTP clients

READ_TIMEOUT_S = SERVER_SETTINGS["read_timeout_s"]
HEAD = (b"POST /steer HTTP/1.1\r\nHost: 127.0.0.1\r\nAuthorization: " + AUTH["Authorization"].encode() +
        b"\r\nContent-Type: application/json\r\nContent-Length: 5000\r\n\r\n")


def stalled(server, payload: bytes) -> socket.socket:
    s = socket.create_connection(("127.0.0.1", server.port), timeout=READ_TIMEOUT_S + 8)
    s.sendall(payload)
    return s


def read_until_closed(s: socket.socket) -> tuple[bytes, float]:
    """Everything the server sends until it closes the connection, and how long that took."""
    t0, data = time.monotonic(), b""
    try:
        while chunk := s.recv(65536):
            data += chunk
    except TimeoutError:
        return data, float("inf")
    finally:
        s.close()
    return data, time.monotonic() - t0


@pytest.mark.parametrize("name, payload, status", [
    ("partial body", HEAD + b'{"task": "pick', b" 408 "),
    ("partial head", b"POST /steer HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Ty", None),
    ("nothing sent", b"", None),
])
def test_a_stalled_client_is_cut_off_by_the_read_timeout(server, name, payload, status):
    data, seconds = read_until_closed(stalled(server, payload))
    assert seconds <= READ_TIMEOUT_S + 3, f"{name}: connection still open after {seconds:.1f} s"
    if status is not None:
        assert data.startswith(b"HTTP/1.1") and status in data.split(b"\r\n", 1)[0], data[:200]
        assert b"application/problem+json" in data and b'"loc":["body"]' in data


def test_stalled_clients_do_not_hold_up_others(server, bodies):
    from forewarn_wire import codec

    sockets = [stalled(server, HEAD + b"{") for _ in range(24)] + [stalled(server, b"GET /he") for _ in range(24)]
    try:
        t0 = time.monotonic()
        r = httpx.post(f"{server.url}/steer", content=codec.encode_msgpack(bodies["steer"]), timeout=30,
                       headers={**AUTH, "Content-Type": codec.MSGPACK})
        assert r.status_code == 200 and time.monotonic() - t0 < 15
        assert httpx.get(f"{server.url}/healthz", timeout=5).status_code == 200
    finally:
        for s in sockets:
            s.close()


# ---------------------------------------------------------------- no zenoh peer


def test_no_zenoh_router_reachable_http_serves_and_readyz_says_so(fleet, steer):
    lonely = fleet["lonely"]
    r = httpx.get(f"{lonely.url}/readyz", timeout=10)
    assert r.status_code == 503 and r.json()["not_ready"] == ["zenoh"], r.text  # robots on zenoh find nobody
    zenoh_state = r.json()["zenoh"]
    assert zenoh_state["state"] == "failed" and zenoh_state["mode"] == "client"
    assert "connect" in zenoh_state["error"].lower(), zenoh_state
    with Client(lonely.url, timeout_s=30) as http:
        assert len(http.steer(steer["task"], steer["observation"], steer["plans"], k=2)["candidates"]) == 2
