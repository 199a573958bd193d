"""The closed loop steers through a real FOREWARN service (a tiny random bundle served by `forewarn
serve` on loopback), over HTTP and over zenoh."""

import json

import numpy as np
import pytest

from bench.harness import ServerProcess
from cli.main import main as forewarn
from sim.closed_loop import ServiceChooser, make_chooser
from sim.policy import BasePolicy
from sim.spec import load_spec
from sim.tasks.cup import NARRATIONS

CUP_CATEGORIES = set(NARRATIONS)


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    from models.bundle import make_tiny_bundle

    bundle = make_tiny_bundle(tmp_path_factory.mktemp("sim_bundle") / "tiny")
    server = ServerProcess(bundle, server_id="sim", zenoh=True).start()
    try:
        server.wait_ready(180)
        yield {"http": server.url, "zenoh": f"zenoh:{server.zenoh_endpoint}", "bundle": bundle}
    finally:
        server.stop()


@pytest.mark.parametrize("transport", ["http", "zenoh"])
def test_service_chooser_returns_an_executable_plan_with_its_narration(service, cup_env, transport):
    cup_env.reset(7)
    plans, _ = BasePolicy(cup_env.task).sample(cup_env, "grasp", 24, np.random.default_rng(0))
    chooser = ServiceChooser(service[transport], k=3)
    try:
        choice = chooser.choose(cup_env, "grasp", plans, load_spec("cup_serve"), np.random.default_rng(0))
    finally:
        chooser.close()
    assert choice.plan.shape == (64, 8) and choice.plan.dtype == np.float32 and np.isfinite(choice.plan).all()
    assert isinstance(choice.info["narration"], str) and choice.info["timings_ms"]["total"] > 0
    assert 1 <= choice.info["members"] <= 24 and isinstance(choice.info["abstain"], bool)
    assert cup_env.execute(choice.plan, "grasp").category in CUP_CATEGORIES


def test_bundle_chooser_steers_in_process(service, cup_env):
    cup_env.reset(7)
    plans, _ = BasePolicy(cup_env.task).sample(cup_env, "grasp", 24, np.random.default_rng(0))
    chooser = make_chooser(f"bundle:{service['bundle']}", k=3)
    choice = chooser.choose(cup_env, "grasp", plans, load_spec("cup_serve"), np.random.default_rng(0))
    assert choice.plan.shape == (64, 8) and choice.plan.dtype == np.float32 and np.isfinite(choice.plan).all()
    assert isinstance(choice.info["narration"], str) and choice.info["timings_ms"]["narrate"] > 0
    assert 1 <= choice.info["members"] <= 24 and isinstance(choice.info["abstain"], bool)
    assert any(np.array_equal(choice.plan, p) for p in plans.astype(np.float32))  # a medoid: a sampled plan
    assert cup_env.execute(choice.plan, "grasp").category in CUP_CATEGORIES


def test_cli_evaluates_with_a_steering_service(service, tmp_path, capsys):
    out = tmp_path / "service.json"
    assert forewarn(["sim", "evaluate", "--task", "cup", "--spec", "cup_serve", "--steer", service["http"],
                     "--trials", "2", "--samples", "24", "--k", "3", "--out", str(out), "--quiet"]) == 0
    result = json.loads(out.read_text())
    assert result["steer"] == service["http"] and len(result["records"]) == 2
    for record in result["records"]:
        (phase,) = record["phases"]
        assert phase["mode"] in {"handle", "rim", "knock"} and phase["category"] in CUP_CATEGORIES
        assert record["success"] == load_spec("cup_serve").succeeded(phase["outcome"])
    assert f"steer={service['http']}" in capsys.readouterr().out


def test_demo_prints_each_decision_and_draws_imagined_against_real(service, tmp_path, capsys):
    from sim.demo import main as demo

    out = tmp_path / "demo.png"
    assert demo(["--server", service["http"], "--bundle", str(service["bundle"]), "--trials", "1",
                 "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "trial 0 grasp: 100 plans ->" in text and "-> [" in text and "outcome: " in text
    assert "0/1 successes" in text or "1/1 successes" in text
    from PIL import Image

    w, h = Image.open(out).size
    assert w > 8 * 64 and h > 4 * 64  # 8 frames across; real and imagined rows for both cameras
