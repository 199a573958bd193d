"""Every /steer and /verify answer says, per candidate, which requirements the verifier checked and which
one it judged violated: over HTTP (JSON and msgpack), over zenoh, and in the dashboard's latest
decisions. The server is real (uvicorn and a zenoh session on loopback) over the tiny bundle with the
shipped cross-encoder (the real all-MiniLM-L6-v2 encoder) at its default reading."""

from __future__ import annotations

from pathlib import Path

import httpx
import pytest
from forewarn_client import Client
from forewarn_wire import codec

from bench.harness import free_port
from models.bundle import make_tiny_bundle
from service.server import create_server
from tests.service.conftest import service_settings
from training.sensitivity import sim_texts

REPO = Path(__file__).resolve().parents[2]
TASK = "Put the fork in the bowl. Handle only, and gently please."
CLAUSES = ["Put the fork in the bowl", "Handle only", "gently please"]
LOW = f"{sim_texts('fork', 'handle_pick')[0]} {sim_texts('fork', 'placed_in_bowl')[0]}"
HIGH = f"{sim_texts('fork', 'handle_pick')[0]} {sim_texts('fork', 'dropped_into_bowl')[0]}"
TINES = f"{sim_texts('fork', 'tines_pick')[0]} {sim_texts('fork', 'placed_in_bowl')[0]}"


@pytest.fixture(scope="module")
def explaining(tmp_path_factory, serve_app):
    from models.bundle import Bundle

    path = make_tiny_bundle(tmp_path_factory.mktemp("explain") / "tiny")
    bundle = Bundle.load(path, device="cpu", verifier={
        "kind": "cross_encoder", "choice_method": "judge",
        "dir": str(REPO / "bundles" / "fork" / "verifier_cross_encoder")})
    zport = free_port()
    srv = serve_app(create_server(service_settings(zenoh=True, zenoh_listen=[f"tcp/127.0.0.1:{zport}"],
                                                server_id="explainer"), bundle=bundle))
    srv.zenoh_endpoint = f"tcp/127.0.0.1:{zport}"
    return srv


def _assert_verify_explains(doc: dict) -> None:
    results = doc["results"]
    assert [r["requirements"] for r in results] == [CLAUSES] * 3
    assert [r["ok"] for r in results] == [True, False, False]
    assert [r["violated"] for r in results] == [None, "gently please", "Handle only"]


def _assert_steer_explains(doc: dict, task_clauses: list[str]) -> None:
    for c in doc["candidates"]:
        assert c["requirements"] == task_clauses
        assert (c["violated"] is None) == c["ok"]
        assert c["violated"] is None or c["violated"] in task_clauses


@pytest.mark.parametrize("media", [codec.JSON, codec.MSGPACK])
def test_http_verify_and_steer_name_the_violated_requirement(explaining, rng, make, media):
    def post(path: str, body: dict) -> dict:
        r = httpx.post(f"{explaining.url}{path}", content=codec.encode(body, media),
                       headers={"Content-Type": media, "Accept": media}, timeout=60)
        assert r.status_code == 200, r.text
        return codec.decode(r.content, r.headers["content-type"])

    _assert_verify_explains(post("/verify", {"task": TASK, "narrations": [LOW, HIGH, TINES]}))
    _assert_steer_explains(post("/steer", make.steer(rng, n=10, task=TASK, k=3)), CLAUSES)


def test_zenoh_verify_and_steer_name_the_violated_requirement(explaining, rng, make):
    client = Client.zenoh([explaining.zenoh_endpoint], timeout_s=30)
    try:
        assert client.wait_for_servers(1, 10) == ["explainer"]
        _assert_verify_explains(client.verify(TASK, narrations=[LOW, HIGH, TINES]))
        body = make.steer(rng, n=10, task=TASK, k=3)
        _assert_steer_explains(client.steer(TASK, body["observation"], body["plans"], k=3), CLAUSES)
    finally:
        client.close()


def test_the_dashboards_latest_decisions_carry_the_requirements(explaining, rng, make):
    task = "Pick up the fork by the handle and set it down gently in the bowl."
    body = make.steer(rng, n=8, task=task, k=2)
    r = httpx.post(f"{explaining.url}/steer", content=codec.encode_json(body),
                   headers={"Content-Type": codec.JSON}, timeout=60)
    assert r.status_code == 200, r.text
    answer = r.json()
    decision = next(d for d in httpx.get(f"{explaining.url}/stats", timeout=10).json()["decisions"]
                    if d["request_id"] == answer["request_id"])
    assert decision["requirements"] == ["Pick up the fork by the handle", "set it down gently in the bowl"]
    assert [c["violated"] for c in decision["candidates"]] == [c["violated"] for c in answer["candidates"]]
    page = httpx.get(f"{explaining.url}/dashboard", timeout=10).text
    assert "requirements checked" in page and "violates" in page


def test_the_robot_clients_abstain_reason_names_the_violated_requirement(explaining, rng, make):
    from forewarn_client.steered import abstain_reason

    body = make.steer(rng, n=8, task=TASK, k=2)
    reply = Client(explaining.url, timeout_s=60).steer(TASK, body["observation"], body["plans"], k=2)
    violated = reply["candidates"][reply["chosen"]]["violated"]
    reason = abstain_reason(reply)
    assert reason.startswith("service abstained")
    assert (repr(violated) in reason) if violated else reason.endswith("fits the task")
    assert abstain_reason({"abstain": True}) == "service abstained: no candidate fits the task"  # an older server
