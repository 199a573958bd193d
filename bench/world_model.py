"""Serving rollout of the world model: encode one observation and imagine K plans of T steps in one
batch, per preset. Prints a table of median / p95 and writes JSON to bench/results/.

    python -m bench.world_model [--runs 20] [--presets small paper] [--ks 6 100]
"""

from __future__ import annotations

import argparse
import platform
import time

import numpy as np
import torch

from bench.results import RESULTS, add_arguments, write
from models.world_model import WorldModel, WorldModelConfig


def time_rollout(model: WorldModel, k: int, horizon: int, runs: int, warmup: int = 3) -> list[float]:
    images = {c: torch.randint(0, 256, (1, 64, 64, 3), dtype=torch.uint8) for c in model.cfg.cameras}
    proprio = torch.randn(1, model.cfg.proprio_dim)
    plans = torch.randn(k, horizon, model.cfg.action_dim)
    times = []
    for i in range(warmup + runs):
        t0 = time.perf_counter()
        model.imagine_plans(images, proprio, plans)
        if model.device.type == "cuda":
            torch.cuda.synchronize()
        if i >= warmup:
            times.append((time.perf_counter() - t0) * 1000)
    return times


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=20)
    p.add_argument("--presets", nargs="+", default=["small", "paper"])
    p.add_argument("--ks", nargs="+", type=int, default=[6, 100])
    p.add_argument("--horizon", type=int, default=64)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    add_arguments(p, out=RESULTS / "world_model.json", help={"out": "JSON output"})
    args = p.parse_args()
    rows = []
    for preset in args.presets:
        model = WorldModel(WorldModelConfig.preset(preset)).to(args.device).eval()
        params = sum(v.numel() for v in model.parameters())
        for k in args.ks:
            ms = time_rollout(model, k, args.horizon, args.runs)
            rows.append({"preset": preset, "params": params, "K": k, "T": args.horizon, "runs": args.runs,
                         "median_ms": float(np.median(ms)), "p95_ms": float(np.percentile(ms, 95))})
    print(f"world-model serving rollout (encode 1 obs + imagine K plans x T steps), {args.device}, "
          f"{torch.get_num_threads()} threads")
    print(f"{'preset':8} {'params':>8} {'K':>4} {'T':>4} {'median ms':>10} {'p95 ms':>8} {'ms/plan':>8}")
    for r in rows:
        print(f"{r['preset']:8} {r['params'] / 1e6:7.1f}M {r['K']:4d} {r['T']:4d} {r['median_ms']:10.1f} "
              f"{r['p95_ms']:8.1f} {r['median_ms'] / r['K']:8.2f}")
    out = write(args.out, {"device": args.device, "machine": platform.processor() or platform.machine(),
                           "threads": torch.get_num_threads(), "rows": rows})
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
