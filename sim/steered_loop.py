"""The control loop of docs/your-robot.md on the simulated robot: at every phase the base policy samples
plans at the current state, SteeredPolicy has the FOREWARN service choose one (or takes the policy's
own when the service is unreachable or abstains), and the robot executes it.

    python -m sim.steered_loop --server http://127.0.0.1:8000 --spec cup_serve --trials 5
    python -m sim.steered_loop --server zenoh:tcp/127.0.0.1:7447 --spec fork_contact"""

from __future__ import annotations

import argparse
import logging

import numpy as np
from forewarn_client import Client, SteeredPolicy

from sim.env import TabletopEnv
from sim.episode import episode_seeds
from sim.policy import BasePolicy
from sim.spec import load_spec


def client_for(server: str, timeout_s: float) -> Client:
    """An http(s) URL, or zenoh:ENDPOINT."""
    if server.startswith("zenoh:"):
        return Client.zenoh(connect=[server.partition(":")[2]], timeout_s=timeout_s)
    return Client(server, timeout_s=timeout_s, retries=1)


def run(server: str, spec_name: str, trials: int = 5, samples: int = 100, k: int | None = None, seed: int = 0,
        timeout_s: float = 10.0) -> dict:
    spec = load_spec(spec_name)
    env = TabletopEnv(spec.task)
    policy = BasePolicy(env.task)
    now: dict = {}  # the phase and random stream the policy samples in

    def sample(observation: dict) -> np.ndarray:
        """The robot's policy: N plans [N, T, A] from the current state (the simulator's policy reads
        the state from the environment rather than from the observation)."""
        return policy.sample(env, now["phase"], samples, now["rng"])[0]

    client = client_for(server, timeout_s)
    steered = SteeredPolicy(sample, spec.description, client, k=k)
    results = []
    try:
        for trial in range(trials):
            scene, now["rng"], _ = episode_seeds(seed, trial, "eval")
            env.reset(scene)
            steered.reset()  # a new robot episode: a new steering episode
            for phase in env.task.phases:
                now["phase"] = phase
                plan = steered(env.observe())  # the two lines a robot's loop needs: steer, then execute
                outcome = env.execute(plan, phase).outcome
            results.append(spec.succeeded(outcome))
            print(f"trial {trial}: {'success' if results[-1] else 'failure'} (last plan from {steered.last.source})")
    finally:
        client.close()
        env.close()
    return {"spec": spec.name, "trials": trials, "successes": sum(results), "decisions": dict(steered.counts)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim.steered_loop", description=__doc__.splitlines()[0])
    p.add_argument("--server", default="http://127.0.0.1:8000", help="an http(s) URL or zenoh:ENDPOINT")
    p.add_argument("--spec", default="cup_serve", help="a shipped spec name or a spec JSON file")
    p.add_argument("--trials", type=int, default=5)
    p.add_argument("--samples", type=int, default=100, help="plans the policy samples per decision")
    p.add_argument("--k", type=int, help="modes to narrate (default: the server's)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    summary = run(args.server, args.spec, args.trials, args.samples, args.k, args.seed)
    print(f"{summary['spec']}: {summary['successes']}/{summary['trials']} successes; decisions {summary['decisions']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
