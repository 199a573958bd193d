"""cup_serve (or any spec) closed loop through openpi's own robot side: the simulated robot's
WebsocketClientPolicy + ActionChunkBroker against the simulator's base policy served by openpi-server,
first straight (the base policy), then through `forewarn openpi-proxy` steering with the bundle in
process (N chunks -> K modes). Same seeded scenes as `forewarn sim evaluate`; prints the table and
writes bench/results/openpi_<spec>.{md,json}.

    python -m bench.openpi_closed_loop --bundle bundles/cup --spec cup_serve --trials 20"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

from bench.harness import REPO
from bench.openpi_harness import SimPolicyProcess, proxy_thread
from sim.closed_loop import wilson_interval
from sim.openpi_robot import run_trials
from sim.spec import load_spec


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.openpi_closed_loop", description=__doc__.splitlines()[0])
    p.add_argument("--bundle", default="bundles/cup")
    p.add_argument("--spec", default="cup_serve")
    p.add_argument("--trials", type=int, default=20)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--samples", type=int, default=100)
    p.add_argument("--k", type=int, default=6)
    p.add_argument("--connections", type=int, default=2)
    p.add_argument("--deadline-ms", type=float, default=120000.0)
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument("--out", type=Path, default=REPO / "bench" / "results")
    args = p.parse_args(argv)

    import torch

    from service.openpi.keymap import KeyMap
    from service.openpi.proxy import OpenpiProxy
    from service.openpi.steering import open_target
    from service.openpi.upstream import Upstream

    torch.set_num_threads(args.threads)
    spec = load_spec(args.spec)
    upstream = SimPolicyProcess(spec.task, seed=args.seed).start()
    rows = []
    try:
        base = run_trials(upstream.url, args.spec, args.trials, args.seed)
        rows.append(("base policy, straight from the upstream", base))
        target = open_target(f"bundle:{args.bundle}")
        proxy = OpenpiProxy(Upstream([upstream.url], args.connections), target,
                            KeyMap.load("libero", target.expects.cameras), samples=args.samples, k=args.k,
                            deadline_ms=args.deadline_ms)
        server = proxy_thread(proxy).start()
        try:
            steered = run_trials(server.url, args.spec, args.trials, args.seed)
        finally:
            server.stop()
            target.close()
        rows.append((f"FOREWARN through openpi-proxy (N={args.samples} -> K={args.k}, in process)", steered))
    finally:
        upstream.kill()
    lines = [f"# {args.spec} through openpi's WebsocketClientPolicy + ActionChunkBroker, {args.trials} trials, "
             f"seed {args.seed}", "", f"`python -m bench.openpi_closed_loop --bundle {args.bundle} --spec {args.spec} "
             f"--trials {args.trials}`", "", "| robot's policy | success | 95% interval | fallbacks | "
             "median upstream / steer / proxy ms |", "| --- | --- | --- | --- | --- |"]
    for name, r in rows:
        lo, hi = wilson_interval(r["successes"], r["trials"])
        firsts = [ph for rec in r["records"] for ph in rec["phases"]]
        fallbacks = sum(bool(ph["forewarn"] and ph["forewarn"]["fallback"]) for ph in firsts)
        timing = [ph["server_timing"] or {} for ph in firsts]
        med = " / ".join(f"{statistics.median(t[k] for t in timing):.1f}" if all(k in t for t in timing) else "-"
                         for k in ("upstream_ms", "steer_ms", "proxy_ms"))
        lines.append(f"| {name} | {r['success_rate']:.2f} ({r['successes']}/{r['trials']}) | {lo:.2f}-{hi:.2f} | "
                     f"{fallbacks if firsts and firsts[0]['forewarn'] else '-'} | {med} |")
    text = "\n".join(lines) + "\n"
    print(text)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"openpi_{args.spec}.md").write_text(text)
    (args.out / f"openpi_{args.spec}.json").write_text(json.dumps({name: r for name, r in rows}, indent=1, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
