"""The simulated robot as an unmodified openpi robot: openpi-client's WebsocketClientPolicy behind its
ActionChunkBroker, one action per control step, pointed at an openpi policy server (the base policy
straight, `python -m sim.openpi_policy`) or at `forewarn openpi-proxy` in front of it.

    python -m sim.openpi_robot --server ws://127.0.0.1:8000 --spec cup_serve --trials 20"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from sim.env import TabletopEnv
from sim.episode import episode_seeds
from sim.openpi_policy import robot_observation
from sim.plans import HORIZON
from sim.spec import load_spec


def run_trials(server: str, spec_name: str, trials: int = 20, seed: int = 0, api_key: str | None = None,
               on_answer=None) -> dict:
    """Closed-loop trials, the scenes of `forewarn sim evaluate` (seed, eval stream). `on_answer(answer)`
    sees every answer of the policy (the broker's per-step slices)."""
    from openpi_client.action_chunk_broker import ActionChunkBroker
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    spec = load_spec(spec_name)
    env = TabletopEnv(spec.task)
    client = WebsocketClientPolicy(server, api_key=api_key)
    broker = ActionChunkBroker(client, action_horizon=HORIZON)
    records = []
    try:
        for trial in range(trials):
            scene, _, _ = episode_seeds(seed, trial, "eval")
            env.reset(scene)
            broker.reset()
            phases = []
            for phase in env.task.phases:
                tracker = env.task.tracker(env, phase)
                first = None
                for _ in range(HORIZON):
                    answer = broker.infer(robot_observation(env, phase, spec.description))
                    first = first or answer
                    if on_answer is not None:
                        on_answer(answer)
                    env.step(answer["actions"])
                    tracker.update(env)
                outcome = env.task.outcome(env, phase, tracker)
                phases.append({"phase": phase, "mode": first.get("sim/mode"), "outcome": outcome,
                               "category": env.task.category(phase, outcome), "forewarn": first.get("forewarn"),
                               "server_timing": first.get("server_timing")})
            records.append({"trial": trial, "success": bool(spec.succeeded(phases[-1]["outcome"])), "phases": phases})
    finally:
        client._ws.close()  # openpi's client has no close of its own
        env.close()
    successes = sum(r["success"] for r in records)
    return {"spec": spec.name, "server": server, "metadata": client.get_server_metadata(), "trials": trials,
            "seed": seed, "successes": successes, "success_rate": successes / trials if trials else 0.0,
            "records": records}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim.openpi_robot", description=__doc__.splitlines()[0])
    p.add_argument("--server", default="ws://127.0.0.1:8000", help="an openpi policy server or forewarn openpi-proxy")
    p.add_argument("--spec", default="cup_serve")
    p.add_argument("--trials", type=int, default=20)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, help="write the trials as JSON")
    args = p.parse_args(argv)
    result = run_trials(args.server, args.spec, args.trials, args.seed)
    for r in result["records"]:
        ph = r["phases"][-1]
        print(f"trial {r['trial']}: {'success' if r['success'] else 'failure'} ({ph['mode']}, {ph['category']})")
    print(f"{result['spec']}: {result['successes']}/{result['trials']} successes via {args.server}")
    if args.out:
        args.out.write_text(json.dumps(result, indent=1, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
