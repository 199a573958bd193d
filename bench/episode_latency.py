"""What carrying an episode costs a decision: the same fixed /steer requests (msgpack) to one served
bundle, each sent without an episode and with a 9-step one (the SO-101 example's longest), interleaved
in one run so that both see the same machine; prints the medians and their ratio. The server never
abstains here (threshold 0), so that every step of the episode is appended.

    python -m bench.episode_latency --bundle bundles/cup --requests 20
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import httpx
from forewarn_client import Client
from tqdm import tqdm

from bench.harness import ServerProcess, multimodal_request

RESULTS = Path(__file__).parent / "results"
TASK = "pick up the cup by its handle"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--bundle", type=Path, default=Path("bundles/cup"))
    p.add_argument("--requests", type=int, default=20, help="fixed requests, each sent both ways")
    p.add_argument("--steps", type=int, default=9, help="executed steps in the episode sent")
    p.add_argument("--plans", type=int, default=100)
    p.add_argument("--out", default="episode_latency", help="results file stem in bench/results")
    args = p.parse_args()
    server = ServerProcess(args.bundle, server_id="episode-bench", settings={"episode_key": "bench",
                                                                                  "abstain_threshold": 0.0}).start()
    try:
        server.wait_ready()
        info = httpx.get(f"{server.url}/info", timeout=10).json()
        bodies = [multimodal_request(info, args.plans, seed, TASK) for seed in range(args.requests)]
        with Client(server.url, timeout_s=60) as client:
            episode: dict = {}
            for body in tqdm(bodies[:1] * args.steps, desc="episode", leave=False):  # a real 9-step episode
                reply = client.steer(TASK, body["observation"], body["plans"], k=body["k"], episode=episode)
                episode = reply["episode"]
            ms = {"without": [], "with": []}
            for body in tqdm(bodies, desc="requests", leave=False):
                for name, sent in (("without", None), ("with", episode)):
                    t0 = time.perf_counter()
                    client.steer(TASK, body["observation"], body["plans"], k=body["k"], episode=sent)
                    ms[name].append((time.perf_counter() - t0) * 1000)
    finally:
        server.stop()
    p50 = {name: statistics.median(v) for name, v in ms.items()}
    result = {"bundle": str(args.bundle), "requests": args.requests, "plans": args.plans,
              "episode_steps": len(episode["steps"]), "p50_ms": p50, "ratio": p50["with"] / p50["without"],
              "ms": ms}
    (RESULTS / f"{args.out}.json").write_text(json.dumps(result, indent=2))
    (RESULTS / f"{args.out}.md").write_text(
        f"# /steer with and without an episode\n\n`python -m bench.episode_latency --bundle {args.bundle} "
        f"--requests {args.requests}`: {args.requests} fixed requests (N={args.plans}, msgpack), each sent "
        f"without an episode and with a {result['episode_steps']}-step one, interleaved.\n\n"
        f"| episode | p50 ms |\n| --- | --- |\n| none | {p50['without']:.1f} |\n"
        f"| {result['episode_steps']} steps | {p50['with']:.1f} |\n\nratio **{result['ratio']:.3f}x**\n")
    print(json.dumps({k: v for k, v in result.items() if k != "ms"}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
