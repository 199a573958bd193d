"""Load: C concurrent clients for D seconds over mixed endpoints and both encodings (JSON, msgpack)
against a real `forewarn serve` process on loopback.

Every request carries its own X-Request-Id. The run checks that each request got exactly one answer
(200, or 429/503 with Retry-After) that echoes its id, that no id came back twice, and that the server
counted exactly the requests that were sent; it reports p50/p99 per endpoint and the server's RSS at
start and end. Prints a table and writes JSON to bench/results/load.json.

    python -m bench.load                          # 16 clients, 60 s, a tiny random bundle
    python -m bench.load --bundle bundles/cup --clients 16 --duration 60
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np
from forewarn_client import codec

from bench.harness import REPO, ServerProcess

ANSWERS = (200, 429, 503)  # the only statuses a well-formed request may get under load
MIX = (("steer", 8), ("narrate", 3), ("verify_text", 3), ("verify_plans", 2), ("info", 2), ("healthz", 2))


# ---------------------------------------------------------------- requests


def request_bodies(info: dict, seed: int = 0) -> dict[str, dict]:
    """One well-formed body per model endpoint, shaped by the server's /info."""
    rng = np.random.default_rng(seed)
    obs, act = info["observation"], info["action"]
    low = np.asarray((act.get("normalization") or {}).get("low", [-1.0] * act["dim"]), np.float32)
    high = np.asarray((act.get("normalization") or {}).get("high", [1.0] * act["dim"]), np.float32)
    observation = {"images": {c: rng.integers(0, 256, obs["image_shape"], dtype=np.uint8) for c in obs["cameras"]},
                   "proprio": rng.uniform(-0.5, 0.5, obs["proprio_dim"]).astype(np.float32)}
    plans = (low + (high - low) * rng.uniform(0.3, 0.7, (12, act["horizon"], act["dim"]))).astype(np.float32)
    task = "pick up the cup by the handle"
    return {"steer": {"task": task, "observation": observation, "plans": plans, "k": 4},
            "narrate": {"observation": observation, "plans": plans[:2]},
            "verify_text": {"task": task, "narrations": ["grasps the handle and lifts the cup", "knocks it over"]},
            "verify_plans": {"task": task, "observation": observation, "plans": plans[:2]}}


@dataclass
class Outcome:
    kind: str
    encoding: str
    request_id: str
    status: int | None  # None: no answer (transport error or timeout)
    seconds: float
    echoed: str | None = None  # X-Request-Id of the answer
    body_id: str | None = None  # request_id inside a 200 model answer
    retry_after: str | None = None
    error: str = ""


@dataclass
class LoadReport:
    clients: int
    duration_s: float
    outcomes: list[Outcome] = field(default_factory=list)
    server_counted: int | None = None
    rss_mb_start: float | None = None
    rss_mb_end: float | None = None

    def problems(self) -> list[str]:
        """Every broken promise: no answer, a status outside 200/429/503, a 429/503 without
        Retry-After, an answer for another request, an id answered twice, a miscount on the server."""
        out, seen = [], {}
        for o in self.outcomes:
            where = f"{o.kind}/{o.encoding} {o.request_id}"
            if o.status is None:
                out.append(f"{where}: lost ({o.error})")
                continue
            if o.status not in ANSWERS:
                out.append(f"{where}: status {o.status} {o.error}")
            if o.status in (429, 503) and not o.retry_after:
                out.append(f"{where}: {o.status} without Retry-After")
            if o.echoed != o.request_id:
                out.append(f"{where}: X-Request-Id came back as {o.echoed!r}")
            if o.body_id is not None and o.body_id != o.request_id:
                out.append(f"{where}: the answer is for request {o.body_id!r}")
            seen[o.echoed] = seen.get(o.echoed, 0) + 1
        out += [f"{rid}: answered {n} times" for rid, n in seen.items() if n > 1]
        if self.server_counted is not None and self.server_counted != len(self.outcomes):
            out.append(f"the server counted {self.server_counted} requests, {len(self.outcomes)} were sent")
        return out

    def summary(self) -> dict:
        by_kind: dict[str, dict] = {}
        for kind in sorted({o.kind for o in self.outcomes}):
            ok = [o.seconds * 1000 for o in self.outcomes if o.kind == kind and o.status == 200]
            statuses: dict[str, int] = {}
            for o in self.outcomes:
                if o.kind == kind:
                    statuses[str(o.status)] = statuses.get(str(o.status), 0) + 1
            by_kind[kind] = {"statuses": statuses, **_percentiles(ok)}
        ok_all = [o.seconds * 1000 for o in self.outcomes if o.status == 200]
        return {"clients": self.clients, "duration_s": self.duration_s, "requests": len(self.outcomes),
                "answered_200": len(ok_all), "rate_per_s": len(self.outcomes) / self.duration_s,
                "lost": sum(o.status is None for o in self.outcomes), "problems": self.problems(),
                "server_counted": self.server_counted, "rss_mb_start": self.rss_mb_start,
                "rss_mb_end": self.rss_mb_end, "latency_ms_200": _percentiles(ok_all), "by_endpoint": by_kind}


def _percentiles(ms: list[float]) -> dict:
    if not ms:
        return {"n": 0, "p50": None, "p99": None}
    return {"n": len(ms), "p50": float(np.percentile(ms, 50)), "p99": float(np.percentile(ms, 99))}


def server_request_count(url: str, headers: dict) -> int:
    """Requests the server answered over HTTP, all endpoints but /metrics (the scrapes themselves)."""
    text = httpx.get(f"{url}/metrics", headers=headers, timeout=10).text
    pattern = r'^forewarn_requests_total\{endpoint="(\w+)",status="\d+",transport="http"\} (\S+)$'
    return int(sum(float(n) for ep, n in re.findall(pattern, text, re.M) if ep != "metrics"))


def _one(http: httpx.Client, kind: str, encoding: str, rid: str, payloads: dict) -> Outcome:
    media = codec.MSGPACK if encoding == "msgpack" else codec.JSON
    headers = {"X-Request-Id": rid, "Accept": media}
    t0 = time.perf_counter()
    try:
        if kind in ("info", "healthz"):
            r = http.get(f"/{kind}", headers=headers)
        else:
            r = http.post(f"/{kind.split('_')[0]}", content=payloads[encoding][kind],
                          headers={**headers, "Content-Type": media})
    except httpx.HTTPError as e:
        return Outcome(kind, encoding, rid, None, time.perf_counter() - t0, error=f"{type(e).__name__}: {e}")
    out = Outcome(kind, encoding, rid, r.status_code, time.perf_counter() - t0, r.headers.get("x-request-id"),
                  retry_after=r.headers.get("retry-after"))
    if r.status_code == 200 and kind not in ("info", "healthz"):
        out.body_id = codec.decode(r.content, r.headers.get("content-type")).get("request_id")
    elif r.status_code >= 400:
        out.error = r.text[:200]
    return out


def run_load(url: str, info: dict, *, clients: int = 16, duration_s: float = 60.0, api_key: str | None = None,
             timeout_s: float = 60.0, server: ServerProcess | None = None, seed: int = 0,
             progress: bool = False) -> LoadReport:
    """`clients` threads, each with its own keep-alive connection, send the MIX for `duration_s`,
    alternating JSON and msgpack; 429/503 are answers too, after which a client waits Retry-After
    (at most 1 s) as a robot would."""
    auth = {"Authorization": f"Bearer {api_key}"} if api_key else {}
    bodies = request_bodies(info, seed)
    payloads = {"json": {k: codec.encode_json(b) for k, b in bodies.items()},
                "msgpack": {k: codec.encode_msgpack(b) for k, b in bodies.items()}}
    kinds = [k for k, w in MIX for _ in range(w)]
    report = LoadReport(clients, duration_s)
    before = server_request_count(url, auth)
    report.rss_mb_start = server.rss_mb() if server else None
    lock, end = threading.Lock(), time.monotonic() + duration_s

    def client(index: int) -> None:
        rng = np.random.default_rng(seed + index)
        mine = []
        with httpx.Client(base_url=url, headers=auth, timeout=timeout_s) as http:
            seq = 0
            while time.monotonic() < end:
                out = _one(http, kinds[rng.integers(len(kinds))], ("json", "msgpack")[seq % 2],
                           f"load-{index}-{seq}", payloads)
                mine.append(out)
                seq += 1
                if out.status in (429, 503):
                    time.sleep(min(1.0, float(out.retry_after or 1)))
        with lock:
            report.outcomes += mine

    threads = [threading.Thread(target=client, args=(i,), name=f"load-{i}") for i in range(clients)]
    for t in threads:
        t.start()
    while progress and any(t.is_alive() for t in threads):
        left = max(0.0, end - time.monotonic())
        print(f"\r  load: {left:4.0f} s left", end="", file=sys.stderr, flush=True)
        time.sleep(1)
    for t in threads:
        t.join(duration_s + timeout_s + 10)
    if progress:
        print(file=sys.stderr)
    time.sleep(0.3)  # the server counts a request just after its last byte went out
    report.server_counted = server_request_count(url, auth) - before
    report.rss_mb_end = server.rss_mb() if server else None
    return report


def print_table(s: dict) -> None:
    print(f"\n{s['clients']} clients, {s['duration_s']:g} s: {s['requests']} requests "
          f"({s['rate_per_s']:.1f}/s), {s['answered_200']} answered 200, lost {s['lost']}, "
          f"server counted {s['server_counted']}, RSS {s['rss_mb_start']:.0f} -> {s['rss_mb_end']:.0f} MiB")
    print(f"{'endpoint':<14}{'statuses':<28}{'p50 ms':>9}{'p99 ms':>9}")
    rows = [*s["by_endpoint"].items(), ("all (200)", {"statuses": {}, **s["latency_ms_200"]})]
    for kind, r in rows:
        statuses = " ".join(f"{k}:{v}" for k, v in sorted(r["statuses"].items()))
        p50, p99 = (f"{r[p]:.0f}" if r[p] is not None else "-" for p in ("p50", "p99"))
        print(f"{kind:<14}{statuses:<28}{p50:>9}{p99:>9}")
    print("problems:", s["problems"][:10] or "none")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--bundle", type=Path, help="bundle directory (default: a tiny random bundle in a temp dir)")
    p.add_argument("--clients", type=int, default=16)
    p.add_argument("--duration", type=float, default=60.0, help="seconds")
    p.add_argument("--queue-size", type=int, default=8, help="server queue (small, so that 429s happen)")
    p.add_argument("--max-batch", type=int, default=4)
    p.add_argument("--out", type=Path, default=REPO / "bench" / "results" / "load.json")
    args = p.parse_args()

    with tempfile.TemporaryDirectory(prefix="forewarn-load-") as tmp:
        bundle = args.bundle
        if bundle is None:
            from models.bundle import make_tiny_bundle

            bundle = make_tiny_bundle(Path(tmp) / "tiny")
        server = ServerProcess(bundle, settings={"queue_size": args.queue_size, "max_batch": args.max_batch,
                                                 "narration_tokens": 8}, log_dir=Path(tmp)).start()
        try:
            server.wait_ready()
            info = httpx.get(f"{server.url}/info", timeout=10).json()
            report = run_load(server.url, info, clients=args.clients, duration_s=args.duration, server=server,
                              progress=True)
        finally:
            server.stop()
    summary = {"bundle": str(args.bundle or "tiny random"), "queue_size": args.queue_size,
               "max_batch": args.max_batch, "cpus": os.cpu_count(), **report.summary()}
    print_table(summary)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(summary, indent=2))
    print(f"wrote {args.out}")
    return 0 if not summary["problems"] else 1


if __name__ == "__main__":
    sys.exit(main())
