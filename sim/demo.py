"""`make demo`: the simulated robot as a client of a running steering service. A few closed-loop
trials; each decision is printed with its candidates' narrations, scores and latency, and a labelled
picture compares the world model's imagined (decoded) rollout of the chosen plan with what really
happened, each candidate's narration and score beside it, the chosen one marked.

    python -m sim.demo --server http://127.0.0.1:8000 --bundle bundles/cup --trials 3
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--server", default="http://127.0.0.1:8000")
    p.add_argument("--bundle", type=Path, default=Path("bundles/cup"), help="to decode the imagined rollout")
    p.add_argument("--task", default="cup")
    p.add_argument("--spec", default=None, help="spec name or file (default: the task's training spec)")
    p.add_argument("--trials", type=int, default=3)
    p.add_argument("--seed", type=int, default=100)
    p.add_argument("--timeout", type=float, default=120.0, help="seconds per steer request (CPU servers are slow)")
    p.add_argument("--out", type=Path, default=Path("bench/results/demo.png"))
    args = p.parse_args(argv)

    import torch
    from forewarn_client import Client

    from models.options import DEFAULT_K
    from models.world_model import WorldModel
    from sim.env import TabletopEnv
    from sim.episode import episode_seeds
    from sim.policy import BasePolicy
    from sim.render import decisions_figure
    from sim.spec import load_spec, shipped_specs

    spec = load_spec(args.spec) if args.spec else next(s for s in shipped_specs(args.task) if s.split == "training")
    wm = WorldModel.load(args.bundle)
    env, client = TabletopEnv(args.task), Client(args.server, timeout_s=args.timeout)
    policy = BasePolicy(env.task)
    decisions, successes = [], 0
    print(f"task: {spec.description!r} ({spec.name}, {spec.split}); server {args.server}")
    try:
        for trial in range(args.trials):
            scene, rng, _ = episode_seeds(args.seed, trial, "eval")  # seeds apart from the evaluation runs
            env.reset(scene)
            for phase in env.task.phases:
                plans, _ = policy.sample(env, phase, 100, rng)
                obs = env.observe()
                reply = client.steer(task=spec.description, observation=obs, plans=plans.astype(np.float32),
                                     k=DEFAULT_K)
                print(f"\ntrial {trial} {phase}: {len(plans)} plans -> {len(reply['candidates'])} candidates, "
                      f"total {reply['timings_ms']['total']:.0f} ms "
                      f"({', '.join(f'{k} {v:.0f}' for k, v in reply['timings_ms'].items() if k != 'total')})")
                for i, c in enumerate(reply["candidates"]):
                    mark = "->" if i == reply["chosen"] else "  "
                    print(f"  {mark} [{i}] score {c['score']:.2f} x{len(c['members']):3d}  {c['narration']}")
                if reply.get("abstain"):
                    print("  (abstain: no candidate judged acceptable; executing the best anyway)")
                plan = np.array(reply["plan"], np.float32)  # a writable copy: torch refuses read-only buffers
                seg = env.execute(plan, phase, record=True)
                images = {c: torch.from_numpy(v)[None] for c, v in obs["images"].items()}
                with torch.inference_mode():
                    imagined = wm.decode(wm.imagine_plans(images, torch.from_numpy(obs["proprio"])[None],
                                                          torch.from_numpy(plan)[None]))
                print(f"  outcome: {seg.category}")
                decisions.append({
                    "title": f"trial {trial}, {phase}: chose [{reply['chosen']}] of {len(reply['candidates'])}; "
                             f"what happened: {seg.category}",
                    "rows": {f"real {c}": seg.images[c] for c in seg.images}
                    | {f"imagined {c}": imagined[c][0].numpy() for c in imagined},
                    "candidates": [{"narration": c["narration"], "score": c["score"], "chosen": i == reply["chosen"]}
                                   for i, c in enumerate(reply["candidates"])]})
            ok = spec.succeeded(seg.outcome)
            successes += ok
            print(f"trial {trial}: {'success' if ok else 'failure'} under {spec.name}")
    finally:
        client.close()
    decisions_figure(decisions, args.out)
    print(f"\n{successes}/{args.trials} successes under {spec.name}; wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
