"""`forewarn-client`: talk to a FOREWARN server from a shell.

  forewarn-client steer  --server URL --episode FILE [--repeat N] [--concurrency C]
                         replay recorded requests, print latency percentiles and server stage times
  forewarn-client synth  --server URL --out FILE [--count N] [--plans N]
                         write a request file of random requests shaped as the server's /info says
  forewarn-client info   --server URL          print /info
  forewarn-client health --server URL          print liveness and readiness (exit 1 when not ready)

URL: http://host:port (repeat --server for failover), or zenoh:ENDPOINT[,ENDPOINT...] (e.g.
zenoh:tcp/10.0.0.5:7447), or plain `zenoh:` to find servers by multicast scouting. A request file is
{"format": "forewarn-requests/1", "endpoint": "steer", "requests": [...]} as msgpack (.msgpack) or
JSON, each request the body of one POST /steer (or the endpoint named)."""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from forewarn_wire import codec

from .client import Client, ServerError, TransportError


def make_client(args: argparse.Namespace) -> Client:
    servers = args.server or ["http://127.0.0.1:8000"]
    api_key = args.api_key or os.environ.get("FOREWARN_API_KEY")
    common = dict(api_key=api_key, timeout_s=args.timeout, retries=args.retries)
    if servers[0].startswith("zenoh:"):
        endpoints = [e for e in servers[0][len("zenoh:"):].split(",") if e]
        return Client.zenoh(endpoints, prefix=args.prefix, config=args.zenoh_config, **common)
    return Client(servers, encoding=args.encoding, **common)


def percentiles(values_ms: list[float]) -> dict:
    if not values_ms:
        return {}
    arr = np.asarray(values_ms)
    return {"p50": float(np.percentile(arr, 50)), "p90": float(np.percentile(arr, 90)),
            "p95": float(np.percentile(arr, 95)), "p99": float(np.percentile(arr, 99)), "max": float(arr.max()),
            "mean": float(arr.mean())}


def replay(client: Client, endpoint: str, requests: list[dict], repeat: int, concurrency: int) -> dict:
    """Send every request `repeat` times from `concurrency` threads; latencies as the client saw them."""
    jobs = [r for _ in range(repeat) for r in requests]
    latencies, stages, errors = [], {}, {}
    lock = threading.Lock()

    def one(body: dict) -> None:
        t0 = time.perf_counter()
        try:
            doc = client.request(endpoint, body)
        except (ServerError, TransportError) as e:
            kind = str(e.status) if isinstance(e, ServerError) else "transport"
            with lock:
                errors[kind] = errors.get(kind, 0) + 1
            return
        with lock:
            latencies.append((time.perf_counter() - t0) * 1000)
            for stage, ms in doc.get("timings_ms", {}).items():
                stages.setdefault(stage, []).append(ms)

    t0 = time.perf_counter()
    with ThreadPoolExecutor(max_workers=concurrency) as pool:
        list(pool.map(one, jobs))
    wall = time.perf_counter() - t0
    return {"endpoint": endpoint, "sent": len(jobs), "ok": len(latencies), "errors": errors,
            "concurrency": concurrency, "wall_s": wall, "throughput_per_s": len(latencies) / wall if wall else 0.0,
            "latency_ms": percentiles(latencies),
            "server_stages_ms": {k: float(np.median(v)) for k, v in stages.items()}, "client": dict(client.counters)}


def print_report(report: dict) -> None:
    lat = report["latency_ms"]
    print(f"{report['endpoint']}: {report['ok']}/{report['sent']} ok, concurrency {report['concurrency']}, "
          f"{report['throughput_per_s']:.2f} req/s, errors {report['errors'] or 'none'}")
    if lat:
        print("latency ms   " + "  ".join(f"{k} {lat[k]:8.1f}" for k in ("p50", "p90", "p95", "p99", "max")))
    if report["server_stages_ms"]:
        print("server median ms  " + "  ".join(f"{k} {v:.1f}" for k, v in report["server_stages_ms"].items()))
    print(f"client: {report['client']['retries']} retries, {report['client']['failovers']} failovers")


def synth_requests(info: dict, count: int, n_plans: int, task: str, seed: int) -> list[dict]:
    """Random requests with the shapes /info describes: random images, proprio and plans spread over the
    action normalisation range. For load tests and smoke checks, not for judging the model."""
    rng = np.random.default_rng(seed)
    obs, act = info["observation"], info["action"]
    norm = act.get("normalization") or {"low": [-1.0] * act["dim"], "high": [1.0] * act["dim"]}
    low, high = np.asarray(norm["low"], np.float32), np.asarray(norm["high"], np.float32)
    out = []
    for _ in range(count):
        plans = low + (high - low) * rng.uniform(0.1, 0.9, (n_plans, act["horizon"], act["dim"]))
        out.append({"task": task, "plans": plans.astype(np.float32),
                    "observation": {"images": {c: rng.integers(0, 256, obs["image_shape"], dtype=np.uint8)
                                               for c in obs["cameras"]},
                                    "proprio": rng.uniform(-0.5, 0.5, obs["proprio_dim"]).astype(np.float32)}})
    return out


def _jsonable(doc):
    return json.loads(codec.encode_json(doc))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="forewarn-client", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    commands = {name: sub.add_parser(name, help=text) for name, text in (
        ("steer", "replay recorded requests and print latency percentiles"),
        ("synth", "write a request file of random requests for a server"),
        ("info", "print the server's /info"), ("health", "print liveness and readiness"))}
    for p in commands.values():
        p.add_argument("--server", action="append", help="http://host:port (repeatable) or zenoh:ENDPOINTS")
        p.add_argument("--api-key", help="bearer key (default: $FOREWARN_API_KEY)")
        p.add_argument("--timeout", type=float, default=30.0, help="seconds per attempt")
        p.add_argument("--retries", type=int, default=3)
        p.add_argument("--encoding", choices=("msgpack", "json"), default="msgpack", help="HTTP body encoding")
        p.add_argument("--prefix", default="forewarn", help="zenoh key prefix")
        p.add_argument("--zenoh-config", default=os.environ.get("FOREWARN_ZENOH_CONFIG"),
                       help="zenoh JSON5 configuration file: TLS, mutual TLS, ... (default: $FOREWARN_ZENOH_CONFIG)")
    steer = commands["steer"]
    steer.add_argument("--episode", required=True, help="request file (.msgpack or .json)")
    steer.add_argument("--repeat", type=int, default=1)
    steer.add_argument("--concurrency", type=int, default=1)
    steer.add_argument("--json-out", help="also write the report as JSON here")
    synth = commands["synth"]
    synth.add_argument("--out", required=True)
    synth.add_argument("--count", type=int, default=10)
    synth.add_argument("--plans", type=int, default=100)
    synth.add_argument("--task", default="pick up the cup by its handle and keep it upright")
    synth.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    try:
        with make_client(args) as client:
            if args.command == "info":
                print(json.dumps(_jsonable(client.info()), indent=2))
                return 0
            if args.command == "health":
                status = client.health()
                print(json.dumps(_jsonable(status), indent=2))
                return 0 if status["ready"] else 1
            if args.command == "synth":
                path = codec.write_request_file(args.out, synth_requests(client.info(), args.count, args.plans,
                                                                         args.task, args.seed))
                print(f"wrote {args.count} requests to {path}")
                return 0
            endpoint, requests = codec.read_request_file(args.episode)
            report = replay(client, endpoint, requests, args.repeat, args.concurrency)
    except (ServerError, TransportError, codec.CodecError, OSError) as e:
        print(f"forewarn-client: {e}", file=sys.stderr)
        return 1
    print_report(report)
    if args.json_out:
        with open(args.json_out, "w") as f:
            json.dump(report, f, indent=2)
    return 0 if report["ok"] == report["sent"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
