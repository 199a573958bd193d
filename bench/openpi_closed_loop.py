"""cup_serve (or any spec) closed loop through openpi's own robot side: the simulated robot's
WebsocketClientPolicy + ActionChunkBroker against the simulator's base policy served by openpi-server,
first straight (the base policy), then through `forewarn openpi-proxy` steering with the bundle in
process (N chunks -> K modes). Same seeded scenes as `forewarn sim evaluate`; prints the table and
writes bench/results/openpi_<spec>.{md,json}.

    python -m bench.openpi_closed_loop --bundle bundles/cup --spec cup_serve --trials 20"""

from __future__ import annotations

import argparse
import statistics

from bench.openpi_harness import SimPolicyProcess, steering_proxy
from bench.results import RESULTS, add_arguments, document, table, write
from sim.closed_loop import wilson_interval
from sim.openpi_robot import run_trials
from sim.spec import load_spec


def markdown(args, rows: list[tuple[str, dict]]) -> str:
    cells = []
    for name, r in rows:
        lo, hi = wilson_interval(r["successes"], r["trials"])
        firsts = [ph for rec in r["records"] for ph in rec["phases"]]
        fallbacks = sum(bool(ph["forewarn"] and ph["forewarn"]["fallback"]) for ph in firsts)
        timing = [ph["server_timing"] or {} for ph in firsts]
        med = " / ".join(f"{statistics.median(t[k] for t in timing):.1f}" if all(k in t for t in timing) else "-"
                         for k in ("upstream_ms", "steer_ms", "proxy_ms"))
        cells.append({"robot's policy": name, "success": f"{r['success_rate']:.2f} ({r['successes']}/{r['trials']})",
                      "95% interval": f"{lo:.2f}-{hi:.2f}",
                      "fallbacks": fallbacks if firsts and firsts[0]["forewarn"] else "-",
                      "median upstream / steer / proxy ms": med})
    return document(f"{args.spec} through openpi's WebsocketClientPolicy + ActionChunkBroker, {args.trials} trials, "
                    f"seed {args.seed}", f"`python -m bench.openpi_closed_loop --bundle {args.bundle} --spec "
                    f"{args.spec} --trials {args.trials}`", table(cells))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.openpi_closed_loop", description=__doc__.splitlines()[0])
    add_arguments(p, bundle="bundles/cup")
    p.add_argument("--spec", default="cup_serve")
    add_arguments(p, trials=20, seed=0, samples=100, k=6)
    p.add_argument("--connections", type=int, default=2)
    p.add_argument("--deadline-ms", type=float, default=120000.0)
    add_arguments(p, threads=1, out=RESULTS, help={"out": "results folder: openpi_<spec>.{md,json}"})
    args = p.parse_args(argv)

    import torch

    torch.set_num_threads(args.threads)
    spec = load_spec(args.spec)
    upstream = SimPolicyProcess(spec.task, seed=args.seed).start()
    rows = []
    try:
        base = run_trials(upstream.url, args.spec, args.trials, args.seed)
        rows.append(("base policy, straight from the upstream", base))
        server, target = steering_proxy([upstream.url], args.bundle, args.samples, args.k, args.deadline_ms,
                                        args.connections)
        server.start()
        try:
            steered = run_trials(server.url, args.spec, args.trials, args.seed)
        finally:
            server.stop()
            target.close()
        rows.append((f"FOREWARN through openpi-proxy (N={args.samples} -> K={args.k}, in process)", steered))
    finally:
        upstream.kill()
    write(args.out / f"openpi_{args.spec}.json", dict(rows), markdown(args, rows), indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
