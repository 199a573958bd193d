"""The closed loop on the SO-101: at every decision the base policy samples N plans, SteeredPolicy asks
`forewarn serve` which one fits the description (or takes the policy's first when the service cannot
answer or abstains) and the arm executes it. `--base` runs the base policy alone (one sample, executed), the
baseline the steered loop is compared with; both score each trial from the simulator's state.

    forewarn serve --bundle bundles/so101                              # in another terminal
    python -m examples.so101.run --server http://127.0.0.1:8000 --trials 20 \\
        --description "keep the block low over the table and place it on the goal"

The robot side needs only numpy, the client (clients/python) and the simulator, no torch."""

from __future__ import annotations

import argparse
import json
import time

from forewarn_client import Client, SteeredPolicy

from examples.so101.env import MAX_STEPS, SimState, So101
from examples.so101.outcomes import NARRATIONS, SCORED, TRAINING_TASK, segment_category
from examples.so101.policy import HORIZON, ModePolicy


def episode(env: So101, policy: ModePolicy, choose, see: bool = True) -> tuple[list[SimState], list[str]]:
    """One trial: `choose(observation)` returns the plan [T, 4] to execute, one of the policy's samples.
    Returns the simulator's states (before the first step and after each) and the executed plans' modes.
    Without `see` no camera is rendered after the first observation (the base policy reads the simulator)."""
    observation = env.reset()
    policy.reset()
    states, chosen = [env.state()], []
    while not (env.ended or policy.done):
        plan = choose(observation)
        chosen.append(policy.executed(plan))
        _, trace = env.execute(plan, render=False)
        states += trace[1:]
        observation = env.observe() if see else None
    return states, chosen


def run(server: str | None, description: str = TRAINING_TASK, trials: int = 20, samples: int = 32, seed: int = 1000,
        image_size: int = 64, max_steps: int = MAX_STEPS, timeout_s: float = 30.0, episodes: bool = True,
        k: int | None = None) -> dict:
    """Success rate over `trials` episodes (seeds seed, seed + 1, ...: the same scenes for every
    description and for the base policy); `server` None runs the base policy alone. Without `episodes`
    each chunk is steered on its own (no episode travels with the requests). `k`: the modes each decision
    judges (None: the service's default)."""
    if description not in SCORED:
        raise ValueError(f"unknown description {description!r}; scored descriptions: {list(SCORED)}")
    succeeded = SCORED[description]
    env = So101(seed=seed, image_size=image_size, max_steps=max_steps)
    policy = ModePolicy(env, seed=seed)
    client = Client(server, timeout_s=timeout_s, retries=1) if server else None
    steered = (SteeredPolicy(lambda observation: policy.sample(samples), description, client, k=k,
                             episodes=episodes)
               if client else None)
    results, modes, traces, t0 = [], [], [], time.time()
    step_of = {text: step for step, text in NARRATIONS.items()}
    sources: list[str] = []  # per decision: "service", or "fallback" (left out of the episode)

    def steer(observation):
        plan = steered(observation)
        sources.append(steered.last.source)
        return plan

    try:
        for trial in range(trials):
            if steered:
                steered.reset()
            sources.clear()
            states, chosen = episode(env, policy, steer if steered else (lambda observation: policy.sample(1)[0]),
                                     see=bool(steered))
            results.append(bool(succeeded(states)))
            modes.append(chosen)
            # what was executed, beside what the episode the service signed says was (a trace for failures)
            signed = (steered.episode or {}).get("steps", []) if steered else []
            carried = [step_of.get(s["narration"], s["narration"]) for s in signed]
            traces.append({"executed": [segment_category(states[i * HORIZON:(i + 1) * HORIZON + 1])
                                        for i in range(len(chosen))], "sources": list(sources), "episode": carried})
            print(f"trial {trial}: {'success' if results[-1] else 'failure'} ({' '.join(chosen)})", flush=True)
    finally:
        env.close()
        if client:
            client.close()
    return {"description": description, "steered": bool(server), "episodes": bool(server) and episodes, "k": k,
            "trials": trials, "successes": sum(results),
            "success_rate": sum(results) / trials, "decisions": dict(steered.counts) if steered else None,
            "modes": modes, "traces": traces, "seconds": round(time.time() - t0, 1)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--server", help="the FOREWARN service's URL (leave out with --base)")
    p.add_argument("--base", action="store_true", help="the base policy alone")
    p.add_argument("--description", default=TRAINING_TASK, choices=list(SCORED))
    p.add_argument("--per-chunk", action="store_true",
                   help="steer each chunk on its own, without the episode (the chooser before episodes)")
    p.add_argument("--trials", type=int, default=20)
    p.add_argument("--samples", type=int, default=32, help="plans the base policy samples per decision (with 16, "
                   "the step a description needs is missing from some decisions: bench.so101_ceiling)")
    p.add_argument("--k", type=int, help="modes the service judges per decision (default: the service's)")
    p.add_argument("--seed", type=int, default=1000)
    p.add_argument("--out", help="write the result as JSON here")
    args = p.parse_args(argv)
    if args.base == bool(args.server):
        p.error("give --server URL or --base")
    result = run(None if args.base else args.server, args.description, args.trials, args.samples, args.seed,
                 episodes=not args.per_chunk, k=args.k)
    print(json.dumps({k: v for k, v in result.items() if k not in ("modes", "traces")}))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
