"""`forewarn openpi-proxy`: its own overhead, and N chunks over parallel upstream connections.

Overhead: openpi's WebsocketClientPolicy (the robot) -> the proxy (this process, steering with a bundle
in process) -> the simulator's base policy under openpi-server (a child process). Per infer, the robot's
round trip less the proxy's `upstream_ms` (the N upstream calls, their decoding included) and
`steer_ms`: what the proxy itself adds (decoding the observation, the key map and resizing, stacking the
chunks, encoding the answer, the robot's websocket hop). Baseline in the same run: the robot's round
trip straight to the upstream for one chunk.

Parallel upstream: wall time of N chunks for one observation over 1 connection to 1 server (baseline),
several connections to 1 server, and several servers, for two upstreams: the simulator's policy (CPU
work on this host) and a policy that sleeps its infer time (a GPU server elsewhere: the wait is not
this host's CPU). Prints medians and ratios; writes bench/results/openpi_proxy.{md,json}.

    python -m bench.openpi_proxy --bundle bundles/cup"""

from __future__ import annotations

import argparse
import asyncio
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
from openpi_client.base_policy import BasePolicy

from bench.openpi_harness import SimPolicyProcess, openpi_server, steering_proxy
from bench.results import RESULTS, add_arguments, document, table, write


class Sleeper(BasePolicy):
    """An upstream whose infer waits `ms` (a GPU policy on another host) and answers a [64, 8] chunk."""

    def __init__(self, ms: float):
        self.s = ms / 1000

    def infer(self, obs: dict) -> dict:
        time.sleep(self.s)
        return {"actions": np.zeros((64, 8), np.float32)}


def pct(values, q) -> float:
    return float(np.percentile(values, q))


def overhead(bundle: str, samples: int, k: int, repeats: int, image: int) -> dict:
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    from sim.env import TabletopEnv
    from sim.openpi_policy import robot_observation

    env = TabletopEnv("cup")
    env.reset(0)
    obs = robot_observation(env, "grasp", "pick up the cup by its handle")
    if image != 64:  # an openpi camera frame (LIBERO: 224x224); the proxy squares it to the bundle's 64
        for key in ("observation/image", "observation/wrist_image"):
            obs[key] = np.ascontiguousarray(np.repeat(np.repeat(obs[key], image // 64 + 1, 0), image // 64 + 1, 1)
                                            [:image, :image])
    upstream = SimPolicyProcess("cup").start()
    server, target = steering_proxy([upstream.url], bundle, samples, k, deadline_ms=600000)
    server.start()
    try:
        direct, robot = WebsocketClientPolicy(upstream.url), WebsocketClientPolicy(server.url)
        straight, hop, own, net, reported = [], [], [], [], []
        robot.infer(obs)  # warm-up
        for _ in range(repeats):
            t = time.perf_counter()
            plain = direct.infer(obs)
            straight.append((time.perf_counter() - t) * 1e3)
            hop.append(straight[-1] - plain["server_timing"]["infer_ms"])  # what the robot pays for any server
            t = time.perf_counter()
            answer = robot.infer(obs)
            total = (time.perf_counter() - t) * 1e3
            timing = answer["server_timing"]
            own.append(total - timing["upstream_ms"] - timing["steer_ms"])
            net.append(own[-1] - hop[-1])
            reported.append(timing["proxy_ms"])
        return {"image": image, "samples": samples, "k": k, "repeats": repeats,
                "direct_one_chunk_ms": {"p50": statistics.median(straight), "p95": pct(straight, 95)},
                "robot_hop_ms": {"p50": statistics.median(hop), "p95": pct(hop, 95)},
                "overhead_ms": {"p50": statistics.median(own), "p95": pct(own, 95)},
                "overhead_beyond_the_robots_own_hop_ms": {"p50": statistics.median(net), "p95": pct(net, 95)},
                "proxy_ms_reported": {"p50": statistics.median(reported), "p95": pct(reported, 95)}}
    finally:
        server.stop()
        target.close()
        upstream.kill()
        env.close()


def gather_times(urls: list[str], connections: int, frame: bytes, samples: int, repeats: int) -> list[float]:
    from service.openpi.upstream import Upstream

    async def run() -> list[float]:
        up = Upstream(urls, connections, timeout_s=60)
        await up.metadata()
        out = []
        for _ in range(repeats + 1):
            t = time.perf_counter()
            answers = await up.sample(frame, samples)
            out.append((time.perf_counter() - t) * 1e3)
            assert len(answers) == samples
        await up.close()
        return out[1:]

    return asyncio.run(run())


def parallel(samples: int, repeats: int, layouts: list[tuple[int, int]], sleep_ms: float) -> list[dict]:
    from forewarn_wire import codec

    from sim.env import TabletopEnv
    from sim.openpi_policy import robot_observation

    env = TabletopEnv("cup")
    env.reset(0)
    frame = codec.encode_msgpack(robot_observation(env, "grasp", "pick up the cup by its handle"))
    env.close()
    rows = []
    most = max(s for s, _ in layouts)
    for kind in ("sim policy (CPU here)", f"sleeping policy ({sleep_ms:g} ms, elsewhere)"):
        if kind.startswith("sim"):
            procs = [SimPolicyProcess("cup", seed=i).start() for i in range(most)]
            urls, stop = [p.url for p in procs], lambda ps=procs: [p.kill() for p in ps]
        else:
            threads = [openpi_server(Sleeper(sleep_ms)).start() for _ in range(most)]
            urls, stop = [t.url for t in threads], lambda ts=threads: [t.stop() for t in ts]
        try:
            base = None
            for servers, conns in layouts:
                times = gather_times(urls[:servers], conns, frame, samples, repeats)
                med = statistics.median(times)
                base = base or med
                rows.append({"upstream": kind, "servers": servers, "connections": conns, "samples": samples,
                             "p50_ms": med, "p95_ms": pct(times, 95), "speedup": base / med})
        finally:
            stop()
    return rows


def markdown(args, over: list[dict], par: list[dict]) -> str:
    overhead_rows = []
    for o in over:
        n = o["overhead_beyond_the_robots_own_hop_ms"]
        overhead_rows.append({
            "observation images": f"{o['image']}x{o['image']}",
            "left over p50 / p95 ms": f"{o['overhead_ms']['p50']:.2f} / {o['overhead_ms']['p95']:.2f}",
            "beyond the robot's own hop p50 / p95 ms": f"{n['p50']:.2f} / {n['p95']:.2f}",
            "proxy_ms p50": f"{o['proxy_ms_reported']['p50']:.2f}",
            "baseline: one chunk straight from the upstream p50 ms (its hop)":
                f"{o['direct_one_chunk_ms']['p50']:.2f} ({o['robot_hop_ms']['p50']:.2f})"})
    parallel_rows = [{"upstream": r["upstream"], "servers x connections": f"{r['servers']} x {r['connections']}",
                      "p50 ms": f"{r['p50_ms']:.0f}", "p95 ms": f"{r['p95_ms']:.0f}",
                      "speedup vs 1 x 1": f"{r['speedup']:.2f}x"} for r in par]
    return document("forewarn openpi-proxy",
                    f"`python -m bench.openpi_proxy --bundle {args.bundle}` (2-core CPU, N={args.samples} -> "
                    f"K={args.k}, {args.repeats} infers per row)",
                    "The robot's round trip through the proxy less `upstream_ms` and `steer_ms` (all that is left, "
                    "the robot's own websocket hop and msgpack included); the same less the robot's hop to a plain "
                    "openpi server measured beside it (straight round trip less the server's `infer_ms`), which the "
                    "robot pays with or without the proxy; and the proxy's `proxy_ms` (decode, key map, stack, "
                    "before encoding).", table(overhead_rows),
                    f"N={args.samples} chunks for one observation ({args.gather_repeats} rounds per row):",
                    table(parallel_rows))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.openpi_proxy", description=__doc__.splitlines()[0])
    add_arguments(p, bundle="bundles/cup", samples=100, k=6, help={
        "bundle": "a bundle directory, or tiny (random weights: the steering time is subtracted from the overhead "
                  "anyway)"})
    p.add_argument("--repeats", type=int, default=40)
    p.add_argument("--gather-repeats", type=int, default=5)
    p.add_argument("--sleep-ms", type=float, default=20.0)
    add_arguments(p, threads=1, out=RESULTS, help={"out": "results folder: openpi_proxy.{md,json}"})
    args = p.parse_args(argv)
    import torch

    torch.set_num_threads(args.threads)
    bundle = str(args.bundle)
    if bundle == "tiny":
        from models.bundle import make_tiny_bundle

        bundle = str(make_tiny_bundle(Path(tempfile.mkdtemp(prefix="forewarn-tiny-")) / "tiny"))
    over = [overhead(bundle, args.samples, args.k, args.repeats, image) for image in (64, 224)]
    layouts = [(1, 1), (1, 4), (2, 1), (4, 1)]
    par = parallel(args.samples, args.gather_repeats, layouts, args.sleep_ms)
    write(args.out / "openpi_proxy.json", {"overhead": over, "parallel": par}, markdown(args, over, par), indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
