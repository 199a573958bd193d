"""The simulator's scripted base policy as an openpi policy server (openpi-server's
WebsocketPolicyServer): each infer samples one chunk with fresh noise, as an openpi policy does. The
scripted policy plans from the simulator's state, so the simulated robot sends it along in the
observation (`sim/state`, `sim/memory`, `sim/phase`: what `robot_observation` adds); the answer is
{"actions": [64, 8], "sim/mode": the mode it was drawn from}.

    python -m sim.openpi_policy --task cup --port 8001"""

from __future__ import annotations

import argparse
import logging

import numpy as np
from openpi_client.base_policy import BasePolicy as OpenpiPolicy

from sim.env import Snapshot, TabletopEnv
from sim.plans import ACTION_DIM, HORIZON
from sim.policy import BasePolicy


def robot_observation(env: TabletopEnv, phase: str, prompt: str) -> dict:
    """The simulated robot's observation in openpi's LIBERO layout, plus the simulator's state."""
    obs = env.observe()
    snap = env.snapshot()
    return {"observation/image": obs["images"]["front"], "observation/wrist_image": obs["images"]["wrist"],
            "observation/state": obs["proprio"], "prompt": prompt,
            "sim/state": snap.physics, "sim/memory": snap.memory, "sim/phase": phase}


class SimPolicy(OpenpiPolicy):
    def __init__(self, task: str, seed: int = 0):
        self.env = TabletopEnv(task)
        self.policy = BasePolicy(self.env.task)
        self.rng = np.random.default_rng(seed)

    def infer(self, obs: dict) -> dict:
        phase = obs["sim/phase"]
        if phase not in self.env.task.phases:
            raise ValueError(f"sim/phase: {phase!r} is not a phase of {self.env.task.name} {self.env.task.phases}")
        self.env.restore(Snapshot(np.asarray(obs["sim/state"], np.float64), dict(obs.get("sim/memory") or {})))
        plans, modes = self.policy.sample(self.env, phase, 1, self.rng)
        return {"actions": plans[0], "sim/mode": modes[0]}


def server(task: str, host: str, port: int, seed: int = 0):
    from openpi_server import WebsocketPolicyServer

    metadata = {"policy": f"sim-{task}-base", "action_horizon": HORIZON, "action_dim": ACTION_DIM}
    return WebsocketPolicyServer(SimPolicy(task, seed), host, port, metadata)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim.openpi_policy", description=__doc__.splitlines()[0])
    p.add_argument("--task", default="cup")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8001)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO)
    server(args.task, args.host, args.port, args.seed).serve_forever()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
