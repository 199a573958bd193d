"""What carrying an episode costs a decision: the same fixed /steer requests (msgpack) to one served
bundle, each sent without an episode, with one real 9-step episode (the SO-101 example's longest; a
repeated history is judged once and remembered) and with a 9-step episode of its own (steps drawn from
the bundle's narrations and signed with the server's key: a history never judged before, as each step
of a real robot's episode is), interleaved in one run so that all see the same machine; prints the
medians and their ratios. The server never abstains here (threshold 0), so that every step of the
episode is appended.

    python -m bench.episode_latency --bundle bundles/cup --requests 20
    python -m bench.episode_latency --bundle bundles/so101 --task "place the block on the goal" \
        --out episode_latency_so101
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import httpx
import numpy as np
from forewarn_client import Client
from tqdm import tqdm

from bench.harness import ServerProcess, multimodal_request
from bench.results import RESULTS, add_arguments, document, table, write
from service.episode import signature

TASK = "pick up the cup by its handle"
KEY = "bench"
LEGS = ("none", "repeated", "distinct")


def markdown(r: dict) -> str:
    n, p50, ratio = r["episode_steps"], r["p50_ms"], r["ratio"]
    rows = [{"episode": "none", "p50 ms": f"{p50['none']:.1f}", "ratio": ""},
            {"episode": f"{n} steps, the same each time", "p50 ms": f"{p50['repeated']:.1f}",
             "ratio": f"{ratio['repeated']:.3f}x"},
            {"episode": f"{n} steps, its own", "p50 ms": f"{p50['distinct']:.1f}",
             "ratio": f"**{ratio['distinct']:.3f}x**"}]
    return document("/steer with and without an episode",
                    f"`python -m bench.episode_latency --bundle {r['bundle']} --task \"{r['task']}\" --requests "
                    f"{r['requests']}`: {r['requests']} fixed requests (N={r['plans']}, msgpack), each sent without "
                    f"an episode, with one real {n}-step episode and with a {n}-step episode of its own, interleaved.",
                    table(rows))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_arguments(p, bundle=Path("bundles/cup"), requests=20, help={"requests": "fixed requests, each sent both ways"})
    p.add_argument("--steps", type=int, default=9, help="executed steps in the episode sent")
    p.add_argument("--plans", type=int, default=100)
    p.add_argument("--task", default=TASK)
    add_arguments(p, out="episode_latency", help={"out": "results file stem in bench/results"})
    args = p.parse_args()
    server = ServerProcess(args.bundle, server_id="episode-bench", settings={"episode_key": KEY,
                                                                                  "abstain_threshold": 0.0}).start()
    rng = np.random.default_rng(0)
    try:
        server.wait_ready()
        info = httpx.get(f"{server.url}/info", timeout=10).json()
        bodies = [multimodal_request(info, args.plans, seed, args.task) for seed in range(args.requests)]
        with Client(server.url, timeout_s=60) as client:
            episode: dict = {}
            said: set[str] = set()
            for body in tqdm(bodies[:1] * args.steps, desc="episode", leave=False):  # a real 9-step episode
                reply = client.steer(args.task, body["observation"], body["plans"], k=body["k"], episode=episode)
                episode = reply["episode"]
                said |= {c["narration"] for c in reply["candidates"]}

            def distinct() -> dict:
                steps = [{"narration": str(n)} for n in rng.choice(sorted(said), args.steps)]
                return {"steps": steps, "signature": signature(KEY.encode(), args.task, reply["bundle"], steps)}

            ms: dict[str, list[float]] = {leg: [] for leg in LEGS}
            for body in tqdm(bodies, desc="requests", leave=False):
                for leg, sent in zip(LEGS, (None, episode, distinct()), strict=True):
                    t0 = time.perf_counter()
                    client.steer(args.task, body["observation"], body["plans"], k=body["k"], episode=sent)
                    ms[leg].append((time.perf_counter() - t0) * 1000)
    finally:
        server.stop()
    p50 = {leg: statistics.median(v) for leg, v in ms.items()}
    ratio = {leg: p50[leg] / p50["none"] for leg in LEGS[1:]}
    result = {"bundle": str(args.bundle), "task": args.task, "requests": args.requests, "plans": args.plans,
              "episode_steps": len(episode["steps"]), "p50_ms": p50, "ratio": ratio, "ms": ms}
    write(RESULTS / f"{args.out}.json", result, markdown(result))
    print(json.dumps({k: v for k, v in result.items() if k != "ms"}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
