"""The served decision of one bundle against a baseline bundle, in the same run: both served by real
`forewarn serve` processes on loopback, the same fixed /steer requests (simulator observations with
the base policy's 100 plans, service_latency.fixed_requests) sent to each in turn, so that both see
the same machine load. Prints the median and p95 per stage and end to end, and the ratio of the
medians; writes JSON and a markdown table to bench/results/.

    python -m bench.bundle_latency --bundle bundles/cup --baseline runs/old/bundles/cup --requests 40
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

from cli.main import short_openmp_spins

short_openmp_spins()  # before torch loads, as `forewarn serve` does

from forewarn_client import Client  # noqa: E402

from bench.harness import ServerProcess, load_bundle  # noqa: E402
from bench.results import REQUIRED, RESULTS, add_arguments, document, table, write  # noqa: E402
from bench.service_latency import fixed_requests, stats  # noqa: E402
from service.metrics import STAGES  # noqa: E402


def measure(bundles: dict[str, Path], requests: list[dict], threads: int) -> dict:
    servers = {name: ServerProcess(path, server_id=f"bench-{name}", settings={"torch_threads": threads,
                                                                            "max_plans": 256}).start()
               for name, path in bundles.items()}
    times = {name: {"end_to_end": [], **{s: [] for s in STAGES}} for name in bundles}
    try:
        clients = {}
        for name, server in servers.items():
            server.wait_ready(600)
            clients[name] = Client(server.url, timeout_s=600)
            clients[name].request("steer", requests[0])  # warm the connection
        for body in requests:
            for name, client in clients.items():
                t0 = time.perf_counter()
                doc = client.request("steer", body)
                times[name]["end_to_end"].append((time.perf_counter() - t0) * 1000)
                for s in STAGES:
                    times[name][s].append(doc["timings_ms"][s])
        for client in clients.values():
            client.close()
    finally:
        for server in servers.values():
            server.stop()
    return {name: {k: stats(v) for k, v in t.items()} for name, t in times.items()}


def markdown(r: dict) -> str:
    cols = ["end_to_end", *STAGES]
    base, new = r["results"]["baseline"], r["results"]["bundle"]
    rows = [{"bundle": name, **{f"{c} p50 (p95) ms": f"{row[c]['median']:.0f} ({row[c]['p95']:.0f})" for c in cols}}
            for name, row in (("baseline", base), ("bundle", new))]
    rows.append({"bundle": "ratio of medians", **{f"{c} p50 (p95) ms": f"{new[c]['median'] / base[c]['median']:.2f}x"
                                                  if base[c]["median"] else "-" for c in cols}})
    return document(f"/steer of {r['bundle']} against {r['baseline']} ({r['requests']}; {r['machine']}, "
                    f"{r['threads']} torch thread(s) per server, requests in turn)", table(rows))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_arguments(p, bundle=REQUIRED)
    p.add_argument("--baseline", type=Path, required=True, help="the bundle to compare against")
    add_arguments(p, requests=40, threads=1, out=None,
                  help={"threads": "torch threads per server", "out": "JSON output (default "
                        "bench/results/bundle_latency_<name>.json)"})
    args = p.parse_args()

    requests, source = fixed_requests(load_bundle(args.bundle), args.requests)
    results = measure({"baseline": args.baseline, "bundle": args.bundle}, requests, args.threads)
    report = {"bundle": str(args.bundle), "baseline": str(args.baseline), "requests": f"{len(requests)} {source}",
              "machine": f"{os.cpu_count()} CPU cores", "threads": args.threads, "results": results}
    write(args.out or RESULTS / f"bundle_latency_{args.bundle.name}.json", report, markdown(report), indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
