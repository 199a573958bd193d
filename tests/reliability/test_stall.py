"""A replica that is alive but hung (SIGSTOP: its sockets and its liveliness token stay up, it answers
nothing): a robot's pub/sub request that it owns is answered by the other replica within deadline + 1 s,
the robot's next requests go to the live replica, and once the hung one resumes every request still
gets exactly one answer; a query to P/any/steer that zenoh routes to it times out into failover."""

from __future__ import annotations

import os
import signal
import threading
import time
from collections import defaultdict
from contextlib import contextmanager

import httpx
import pytest
from forewarn_client import Client
from forewarn_wire import codec
from forewarn_wire.zenoh_session import read_result_attachment

from bench.load import request_bodies
from tests.reliability.conftest import zenoh_session

pytestmark = pytest.mark.timeout(180)
DEADLINE_MS = 3000
BOUND_S = DEADLINE_MS / 1000 + 1.0  # the promise: an answer before the deadline + 1 s


@pytest.fixture(scope="module")
def steer(pair) -> dict:
    body = request_bodies(httpx.get(f"{pair['p1'].url}/info", timeout=10).json())["steer"]
    return {**body, "plans": body["plans"][:6], "k": 2}


@contextmanager
def stopped(server):
    """SIGSTOP the replica's process; SIGCONT it whatever happens."""
    os.kill(server.proc.pid, signal.SIGSTOP)
    try:
        yield
    finally:
        os.kill(server.proc.pid, signal.SIGCONT)


class Robot:
    """A raw zenoh peer connected to both replicas: publishes steer requests and records every result
    sample (no deduplication), with its arrival time and the attachment's request id and server."""

    def __init__(self, robot: str, endpoints: list[str]):
        self.robot, self.session = robot, zenoh_session(endpoints)
        self.answers: dict[str, list[tuple[float, int, str]]] = defaultdict(list)  # id -> (time, status, server)
        self.arrived = threading.Condition()
        self.session.declare_subscriber(f"forewarn/robots/{robot}/steer/result", self._on_result)
        self.wait_for_peers(2)

    def wait_for_peers(self, n: int) -> None:
        end = time.monotonic() + 15
        while len(list(self.session.info.peers_zid())) < n and time.monotonic() < end:
            time.sleep(0.05)
        time.sleep(0.5)  # the subscriber's declaration reaches both replicas

    def _on_result(self, sample) -> None:
        tag = read_result_attachment(sample.attachment)
        status = 200
        if str(sample.encoding).startswith(codec.PROBLEM_JSON):
            status = codec.decode(sample.payload.to_bytes(), codec.JSON)["status"]
        with self.arrived:
            self.answers[tag.get("request_id", "?")].append((time.monotonic(), status, tag.get("server_id", "?")))
            self.arrived.notify_all()

    def publish(self, body: dict, request_id: str) -> float:
        import zenoh

        payload = codec.encode_msgpack({**body, "request_id": request_id, "deadline_ms": DEADLINE_MS})
        t0 = time.monotonic()
        self.session.put(f"forewarn/robots/{self.robot}/steer/request", payload,
                         encoding=zenoh.Encoding(codec.MSGPACK))
        return t0

    def first_answer(self, request_id: str, timeout_s: float) -> tuple[float, int, str] | None:
        with self.arrived:
            self.arrived.wait_for(lambda: self.answers.get(request_id), timeout_s)
            return self.answers[request_id][0] if self.answers.get(request_id) else None

    def close(self) -> None:
        self.session.close()


def test_a_hung_owner_s_pubsub_request_is_answered_by_the_other_replica_in_time(pair, steer):
    replicas = {"rel-p1": pair["p1"], "rel-p2": pair["p2"]}
    robot = Robot("arm-stall", [pair["p1"].zenoh_endpoint, pair["p2"].zenoh_endpoint])
    try:
        t0 = robot.publish(steer, "stall.0")  # who owns arm-stall: the replica that answers
        first = robot.first_answer("stall.0", 30)
        assert first is not None and first[1] == 200, robot.answers
        owner = first[2]
        (other,) = set(replicas) - {owner}
        with stopped(replicas[owner]):
            t0 = robot.publish(steer, "stall.1")  # lands in the hung owner's socket, unanswered there
            answer = robot.first_answer("stall.1", BOUND_S + 5)
            assert answer is not None, "no answer for the hung owner's request"
            assert answer[0] - t0 <= BOUND_S, f"answered after {answer[0] - t0:.2f} s"
            assert answer[2] == other and answer[1] == 504  # the stand-in: the deadline passed unanswered
            # the owner is now suspected: the robot's next request is served by the live replica
            t0 = robot.publish(steer, "stall.2")
            answer = robot.first_answer("stall.2", BOUND_S + 5)
            assert answer is not None and answer[0] - t0 <= BOUND_S
            assert answer[1:] == (200, other), answer
        # resumed: it learns that it was answered for, announces itself again; one answer per request
        time.sleep(2.0)
        for i in range(3, 8):
            t0 = robot.publish(steer, f"stall.{i}")
            answer = robot.first_answer(f"stall.{i}", BOUND_S + 5)
            assert answer is not None and answer[0] - t0 <= BOUND_S, (i, robot.answers)
            assert answer[1] == 200, (i, answer)
        time.sleep(BOUND_S)  # a late second answer would have come by now
        answered = {rid: [(status, server) for _, status, server in got] for rid, got in robot.answers.items()}
        assert all(len(got) == 1 for got in answered.values()), answered
        assert replicas[owner].proc.poll() is None and "announcing again" in replicas[owner].log()
    finally:
        robot.close()


def test_a_query_to_p_any_that_zenoh_routes_to_a_hung_replica_fails_over(pair, steer):
    endpoints = [pair["p1"].zenoh_endpoint, pair["p2"].zenoh_endpoint]
    replicas = {"rel-p1": pair["p1"], "rel-p2": pair["p2"]}
    with Client.zenoh(endpoints, server_id="any", timeout_s=1.5, retries=2, backoff_s=0.05,
                      multicast_scouting=False) as client:
        time.sleep(1.0)  # both replicas' queryables known
        routed = client.info()["server_id"]  # the replica that zenoh picks for P/any
        with stopped(replicas[routed]):
            t0 = time.monotonic()
            answer = client.steer(steer["task"], steer["observation"], steer["plans"], k=2, deadline_ms=DEADLINE_MS)
            elapsed = time.monotonic() - t0
        assert len(answer["candidates"]) == 2
        assert elapsed <= BOUND_S, f"answered after {elapsed:.2f} s"
        assert client.counters["failovers"] >= 1  # the first attempt went to the hung replica and timed out
