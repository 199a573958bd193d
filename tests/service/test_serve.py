"""`forewarn serve` as a real process (signals, graceful shutdown, logs), draining in process, and the
OpenAPI document (`forewarn openapi`) against the checked-in openapi.yaml."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import pytest
from forewarn_wire import codec

from bench.harness import wait_ready

REPO = Path(__file__).resolve().parents[2]


def _env() -> dict:
    paths = [str(REPO), str(REPO / "clients" / "python"), os.environ.get("PYTHONPATH", "")]
    return {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in paths if p), "HF_HUB_OFFLINE": "1"}


def thread_nice(pid: int) -> dict[int, int]:
    """Each thread's nice value (field 19 of /proc/PID/task/TID/stat)."""
    nice = {}
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            stat = Path(f"/proc/{pid}/task/{tid}/stat").read_text()
        except OSError:  # the thread ended
            continue
        nice[int(tid)] = int(stat.rsplit(")", 1)[1].split()[16])
    return nice


def test_openapi_yaml_matches_the_app():
    from cli.openapi import render

    assert (REPO / "openapi.yaml").read_text() == render(), "openapi.yaml drifted: run `make openapi`"


def test_openapi_documents_every_endpoint_both_encodings_and_problems():
    import yaml

    doc = yaml.safe_load((REPO / "openapi.yaml").read_text())
    assert {"/healthz", "/readyz", "/metrics", "/info", "/stats", "/dashboard", "/steer", "/narrate",
            "/verify"} <= set(doc["paths"])
    for path in ("/steer", "/narrate", "/verify"):
        op = doc["paths"][path]["post"]
        assert set(op["requestBody"]["content"]) == {codec.JSON, codec.MSGPACK}
        assert set(op["responses"]["200"]["content"]) == {codec.JSON, codec.MSGPACK}
        for code in ("401", "413", "422", "429", "503", "504"):
            assert codec.PROBLEM_JSON in op["responses"][code]["content"]
    plans = doc["components"]["schemas"]["SteerRequest"]["properties"]["plans"]
    assert plans["items"]["items"]["items"]["type"] == "number"


def test_draining_server_answers_503_and_finishes_in_flight_work(make_server, rng, make):
    srv = make_server(server_id="draining")
    body = codec.encode_msgpack(make.steer(rng, n=24, k=6))
    headers = {"Content-Type": codec.MSGPACK}
    in_flight: list[httpx.Response] = []
    t = threading.Thread(target=lambda: in_flight.append(httpx.post(f"{srv.url}/steer", content=body,
                                                                    headers=headers, timeout=60)))
    t.start()
    end = time.monotonic() + 10
    while srv.engine.queue_depth() == 0 and srv.engine.metrics.snapshot()["inflight"] == 0 \
            and time.monotonic() < end:
        time.sleep(0.002)
    srv.engine.begin_shutdown()
    refused = httpx.post(f"{srv.url}/steer", content=body, headers=headers, timeout=60)
    assert refused.status_code == 503 and refused.json()["type"].endswith("shutting-down")
    assert int(refused.headers["retry-after"]) >= 1
    ready = httpx.get(f"{srv.url}/readyz")
    assert ready.status_code == 503 and ready.json()["state"] == "draining"
    t.join(60)
    assert in_flight[0].status_code == 200


def test_serve_process_serves_then_shuts_down_gracefully_on_sigterm(bundle, free_port):
    port, zport = free_port(), free_port()
    nice = min(19, os.getpriority(os.PRIO_PROCESS, 0) + 3)  # raising one's nice value needs no privilege
    proc = subprocess.Popen(
        [sys.executable, "-m", "cli.main", "serve", "--bundle", str(bundle.path), "--host", "127.0.0.1",
         "--port", str(port), "--zenoh-listen", f"tcp/127.0.0.1:{zport}", "--no-multicast", "--torch-threads", "1",
         "--server-id", "proc-1", "--cpu-priority", str(nice)],
        cwd=REPO, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    url = f"http://127.0.0.1:{port}"
    try:
        wait_ready(url, 90, lambda: None if proc.poll() is None else proc.communicate()[1][-2000:])
        info = httpx.get(f"{url}/info").json()
        assert info["server_id"] == "proc-1" and info["zenoh"]["state"] == "open" and info["torch_threads"] == 1
        assert info["nice"] == nice
        assert set(thread_nice(proc.pid).values()) == {nice}, "a thread of the server kept another priority"
        synth = __import__("forewarn_client.cli", fromlist=["synth_requests"]).synth_requests(info, 1, 24, "t", 0)
        body = codec.encode_msgpack(synth[0])
        answers: list[httpx.Response] = []
        t = threading.Thread(target=lambda: answers.append(httpx.post(
            f"{url}/steer", content=body, headers={"Content-Type": codec.MSGPACK}, timeout=60)))
        t.start()
        end = time.monotonic() + 30
        while time.monotonic() < end:  # the signal comes while the engine holds the request
            stats = httpx.get(f"{url}/stats").json()
            if stats["inflight"] or stats["queue_depth"] or answers:
                break
        proc.send_signal(signal.SIGTERM)
        t.join(60)
        assert answers and answers[0].status_code == 200  # in-flight work finished
        # uvicorn re-raises the signal once it has shut down, so the exit status is "terminated by SIGTERM"
        assert proc.wait(60) in (0, -signal.SIGTERM)
    finally:
        if proc.poll() is None:
            proc.kill()
    _, stderr = proc.communicate()
    records = [json.loads(line) for line in stderr.splitlines() if line.startswith("{")]
    assert any(r.get("logger") == "forewarn.engine" and "warm-up" in r["msg"] for r in records)


@pytest.mark.parametrize("args, message", [(["--bundle", "/nonexistent/bundle"], "no bundle at"),
                                           (["--server-id", "a/b"], "server_id")])
def test_serve_refuses_a_missing_bundle_or_bad_settings(args, message, capsys):
    from cli.main import main

    assert main(["serve", "--no-zenoh", *args]) == 2
    assert message in capsys.readouterr().err


def test_a_bundle_that_fails_to_load_keeps_liveness_and_reports_why(serve_app, tmp_path, rng, make):
    from service.app import create_app
    from service.settings import Settings

    srv = serve_app(create_app(Settings(zenoh=False, bundle=tmp_path / "missing")), probe="/healthz")
    end = time.monotonic() + 10
    while srv.engine.state != "failed" and time.monotonic() < end:
        time.sleep(0.02)
    ready = httpx.get(f"{srv.url}/readyz")
    assert ready.status_code == 503 and ready.json()["state"] == "failed"
    assert "missing" in ready.json()["detail"] and ready.json()["type"].endswith("model-unavailable")
    r = httpx.post(f"{srv.url}/steer", content=codec.encode_msgpack(make.steer(rng, n=2)),
                   headers={"Content-Type": codec.MSGPACK})
    assert r.status_code == 503 and r.json()["type"].endswith("model-unavailable")
    assert httpx.get(f"{srv.url}/healthz").status_code == 200


def test_default_torch_threads_share_the_usable_cores_among_replicas(tmp_path):
    from service.settings import Settings, usable_cores

    affinity = len(os.sched_getaffinity(0))
    assert usable_cores(tmp_path) == affinity  # no cgroup quota file: the affinity
    (tmp_path / "cpu.max").write_text("max 100000\n")
    assert usable_cores(tmp_path) == affinity
    (tmp_path / "cpu.max").write_text("50000 100000\n")  # a container limited to half a core
    assert usable_cores(tmp_path) == 1
    cores = usable_cores()
    assert Settings().cpu_threads() == cores
    assert Settings(replicas_per_host=2).cpu_threads() == max(1, cores // 2)
    assert Settings(replicas_per_host=64).cpu_threads() == 1
    assert Settings(torch_threads=3, replicas_per_host=2).cpu_threads() == 3


def test_the_forewarn_command_keeps_openmp_spins_short_unless_told_otherwise():
    code = "import os, cli.main as c; c.short_openmp_spins(); print(os.environ['GOMP_SPINCOUNT'])"
    env = {k: v for k, v in os.environ.items() if k != "GOMP_SPINCOUNT"}
    for given, expected in ((None, "10000"), ("0", "0")):
        run_env = env if given is None else {**env, "GOMP_SPINCOUNT": given}
        out = subprocess.run([sys.executable, "-c", code], env=run_env, capture_output=True, text=True, check=True,
                             cwd=REPO)
        assert out.stdout.strip() == expected


@pytest.mark.parametrize("secret", ["--api-key", "--episode-key"])
def test_no_key_is_a_flag_since_a_command_line_is_visible_to_every_user(secret):
    import argparse

    from service.serve import add_arguments

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    assert secret not in parser.format_help()
    with pytest.raises(SystemExit):
        parser.parse_args([secret, "k"])
