"""The SteeredPolicy example closes the simulator's loop through a served bundle, and through a dead
port on the policy's own plans."""

from bench.harness import ServerProcess, free_port
from sim import steered_loop


def test_the_example_loop_steers_through_a_served_bundle(tmp_path):
    from models.bundle import make_tiny_bundle

    bundle = make_tiny_bundle(tmp_path / "tiny")
    server = ServerProcess(bundle, server_id="loop", settings={"abstain_threshold": 0.0}).start()
    try:
        server.wait_ready(180)
        summary = steered_loop.run(server.url, "cup_serve", trials=1, samples=12, k=2)
    finally:
        server.stop()
    assert summary["decisions"] == {"service": 1, "fallback": 0}  # Cup: one phase, one decision per trial
    assert 0 <= summary["successes"] <= 1


def test_the_example_loop_runs_on_the_policy_alone_when_the_service_is_down(capsys):
    summary = steered_loop.run(f"http://127.0.0.1:{free_port()}", "fork_contact", trials=1, samples=4,
                               timeout_s=1.0)
    assert summary["decisions"] == {"service": 0, "fallback": 2}  # Fork: pick, then place
    assert "last plan from fallback" in capsys.readouterr().out
