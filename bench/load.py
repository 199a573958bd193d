"""Load: C concurrent clients for D seconds against real `forewarn serve` processes on loopback.

Without --fault: mixed endpoints and both encodings (JSON, msgpack) over HTTP to one server. Every
request carries its own X-Request-Id; the run checks that each got exactly one answer (200, 429/503
with Retry-After, or 504 at its deadline) that echoes its id, that no id came back twice, and that the
server counted exactly the requests that were sent.

With --fault kill|stall: two zenoh replicas (the second connected to the first); half the clients
steer through zenoh queries (following the liveliness tokens, failing over), half are robots on pub/sub
(P/robots/<id>/steer/request -> result). A third into the run the first replica is killed (SIGKILL),
or stopped (SIGSTOP) for a third of the run and then continued. Every request must be answered (a
result or a problem) before its deadline + 1 s, and no request answered twice.

With --capacity C,C,...: steer alone (N plans -> K) on one replica with the service's default
settings, C robots in a closed loop at each level: decisions/s, latency, batch size (the capacity
table of docs/deployment.md).

The load and fault runs report p50/p95/p99, the (surviving) server's own RSS (less the zenoh
shared-memory segments of its loopback peers, see ServerProcess.memory_mb) at start and end and the
load average, print a table and write JSON (bench/results/load[_<bundle>][_<fault>].json); --table
writes load.md from them.

    python -m bench.load                              # 16 clients, 60 s, a tiny random bundle
    python -m bench.load --bundle bundles/cup --fault stall
    python -m bench.load --bundle bundles/cup --capacity 1,4,16 --duration 60
    python -m bench.load --table
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np
from forewarn_client import Client, ServerError, TransportError
from forewarn_wire import codec

from bench.harness import ServerProcess, multimodal_request
from bench.results import RESULTS, add_arguments, document, table, write

ANSWERS = (200, 429, 503, 504)  # the only statuses a well-formed request may get under load (504: its deadline)
ANSWER_GRACE_S = 1.0  # a request's answer must come before its deadline + this
WARM_UP = 1 / 6  # RSS growth is measured from this far into a run (the first requests allocate buffers)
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
    batch: int | None = None  # requests in the engine batch that answered a 200 /steer
    retry_after: str | None = None
    error: str = ""


@dataclass
class LoadReport:
    clients: int
    duration_s: float
    outcomes: list[Outcome] = field(default_factory=list)
    server_counted: int | None = None
    rss_mb_ready: float | None = None  # before the first request
    rss_mb_start: float | None = None  # after the warm-up
    rss_mb_end: float | None = None
    wall_s: float | None = None  # from the first request sent to the last answer received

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
                "server_counted": self.server_counted, "rss_mb_ready": self.rss_mb_ready,
                "rss_mb_start": self.rss_mb_start,
                "rss_mb_end": self.rss_mb_end, "latency_ms_200": _percentiles(ok_all), "by_endpoint": by_kind}


def _percentiles(ms: list[float]) -> dict:
    if not ms:
        return {"n": 0, "p50": None, "p95": None, "p99": None}
    return {"n": len(ms), **{f"p{q}": float(np.percentile(ms, q)) for q in (50, 95, 99)}}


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
        doc = codec.decode(r.content, r.headers.get("content-type"))
        out.body_id, out.batch = doc.get("request_id"), (doc.get("batch") or {}).get("size")
    elif r.status_code >= 400:
        out.error = r.text[:200]
    return out


def run_load(url: str, info: dict, *, clients: int = 16, duration_s: float = 60.0, api_key: str | None = None,
             timeout_s: float = 60.0, server: ServerProcess | None = None, seed: int = 0, mix=MIX,
             bodies: dict[str, dict] | None = None, progress: bool = False) -> LoadReport:
    """`clients` threads, each with its own keep-alive connection, send the `mix` (endpoint, weight)
    for `duration_s`, alternating JSON and msgpack; 429/503 are answers too, after which a client
    waits Retry-After (at most 1 s) as a robot would. `bodies` replaces request_bodies' bodies."""
    auth = {"Authorization": f"Bearer {api_key}"} if api_key else {}
    bodies = {**request_bodies(info, seed), **(bodies or {})}
    payloads = {"json": {k: codec.encode_json(b) for k, b in bodies.items()},
                "msgpack": {k: codec.encode_msgpack(b) for k, b in bodies.items()}}
    kinds = [k for k, w in mix for _ in range(w)]
    report = LoadReport(clients, duration_s)
    before = server_request_count(url, auth)
    report.rss_mb_ready = server.rss_mb() if server else None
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
    t0 = time.monotonic()
    for t in threads:
        t.start()
    _sleep_until(end - duration_s * (1 - WARM_UP), progress, end)
    report.rss_mb_start = server.rss_mb() if server else None
    _sleep_until(end, progress, end)
    for t in threads:
        t.join(duration_s + timeout_s + 10)
    report.wall_s = time.monotonic() - t0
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
    print(f"{'endpoint':<14}{'statuses':<28}{'p50 ms':>9}{'p95 ms':>9}{'p99 ms':>9}")
    rows = [*s["by_endpoint"].items(), ("all (200)", {"statuses": {}, **s["latency_ms_200"]})]
    for kind, r in rows:
        statuses = " ".join(f"{k}:{v}" for k, v in sorted(r["statuses"].items()))
        p50, p95, p99 = (f"{r[p]:.0f}" if r[p] is not None else "-" for p in ("p50", "p95", "p99"))
        print(f"{kind:<14}{statuses:<28}{p50:>9}{p95:>9}{p99:>9}")
    print("problems:", s["problems"][:10] or "none")


# ---------------------------------------------------------------- a replica killed or stalled


@dataclass
class Answer:
    kind: str  # "query" or "pubsub"
    request_id: str
    status: int | None  # None: no answer before its deadline + ANSWER_GRACE_S
    seconds: float


class _Robot:
    """A robot on pub/sub: one request at a time, each awaited until its deadline + ANSWER_GRACE_S."""

    def __init__(self, client: Client, robot_id: str):
        self.client, self.robot_id = client, robot_id
        self.answers: dict[str, int | None] = {}  # request id -> status (the client drops a second answer)
        self.late = 0  # answers for a request given up on (counted lost)
        self.cond = threading.Condition()
        client.on_steer_result(robot_id, self._on_result)

    def _on_result(self, result: dict | None, error: ServerError | None) -> None:
        rid = result["request_id"] if error is None else error.problem.get("request_id")
        with self.cond:
            if rid in self.answers:
                self.late += 1
            self.answers[rid] = 200 if error is None else error.status
            self.cond.notify_all()

    def steer(self, body: dict, rid: str, deadline_ms: float) -> int | None:
        self.client.publish_steer(self.robot_id, body["task"], body["observation"], body["plans"], k=body["k"],
                                  request_id=rid, deadline_ms=deadline_ms)
        with self.cond:
            self.cond.wait_for(lambda: rid in self.answers, deadline_ms / 1000 + ANSWER_GRACE_S)
            status = self.answers.get(rid)
            if status is None:
                self.answers[rid] = None  # an answer after this counts as late
            return status


def run_fault(bundle: Path, fault: str, *, clients: int, duration_s: float, settings: dict, log_dir: Path,
              deadline_ms: float, attempt_s: float, progress: bool = False) -> dict:
    """Two replicas; `fault` ("kill" or "stall") hits the first a third into the run."""
    first = ServerProcess(bundle, server_id="load-a", zenoh=True, settings=settings, log_dir=log_dir)
    second = ServerProcess(bundle, server_id="load-b", zenoh=True, zenoh_connect=(first.zenoh_endpoint,),
                           settings=settings, log_dir=log_dir)
    answers: list[Answer] = []
    lock = threading.Lock()
    robots: list[_Robot] = []
    zclients: list[Client] = []
    try:
        for srv in (first, second):
            srv.start()
        for srv in (first, second):
            srv.wait_ready(600)
        body = {**request_bodies(httpx.get(f"{first.url}/info", timeout=30).json())["steer"], "k": 4}
        endpoints = [first.zenoh_endpoint, second.zenoh_endpoint]
        for _ in range(clients):
            zclients.append(Client.zenoh(endpoints, timeout_s=attempt_s, retries=3, backoff_s=0.1,
                                         multicast_scouting=False))
        for c in zclients:
            c.wait_for_servers(2, 30)
        robots = [_Robot(c, f"bench-robot-{i}") for i, c in enumerate(zclients[clients // 2:])]
        time.sleep(1.0)  # the result subscribers reach both replicas
        rss_ready = second.rss_mb()
        end = time.monotonic() + duration_s

        def record(kind: str, rid: str, status: int | None, t0: float) -> None:
            with lock:
                answers.append(Answer(kind, rid, status, time.monotonic() - t0))
            if status in (429, 503):
                time.sleep(1.0)  # Retry-After, as a robot would

        def query_loop(index: int, client: Client) -> None:
            seq = 0
            while time.monotonic() < end:
                rid, t0 = f"q{index}-{seq}", time.monotonic()
                seq += 1
                try:
                    client.steer(body["task"], body["observation"], body["plans"], k=body["k"],
                                 deadline_ms=deadline_ms, request_id=rid)
                    status = 200
                except ServerError as e:
                    status = e.status
                except TransportError:
                    status = None
                record("query", rid, status, t0)

        def robot_loop(index: int, robot: _Robot) -> None:
            seq = 0
            while time.monotonic() < end:
                rid, t0 = f"r{index}-{seq}", time.monotonic()
                seq += 1
                record("pubsub", rid, robot.steer(body, rid, deadline_ms), t0)

        threads = [threading.Thread(target=query_loop, args=(i, c)) for i, c in enumerate(zclients[:clients // 2])]
        threads += [threading.Thread(target=robot_loop, args=(i, r)) for i, r in enumerate(robots)]
        for t in threads:
            t.start()
        series = _rss_series(second, end)
        _sleep_until(end - duration_s * (1 - WARM_UP), progress, end)
        rss_start = second.rss_mb()
        _sleep_until(end - duration_s * 2 / 3, progress, end)
        if fault == "kill":
            first.kill()
        else:
            os.kill(first.proc.pid, signal.SIGSTOP)
            try:
                _sleep_until(end - duration_s / 3, progress, end)
            finally:
                os.kill(first.proc.pid, signal.SIGCONT)
        for t in threads:
            t.join(duration_s + deadline_ms / 1000 * 4 + 30)
        rss_end, shm_end = second.memory_mb()
    finally:
        for c in zclients:
            c.close()
        for srv in (first, second):
            srv.stop()
    ok = [a.seconds * 1000 for a in answers if a.status == 200]
    statuses: dict[str, int] = {}
    for a in answers:
        statuses[str(a.status)] = statuses.get(str(a.status), 0) + 1
    ids = [a.request_id for a in answers]
    return {"fault": fault, "clients": clients, "duration_s": duration_s, "deadline_ms": deadline_ms,
            "attempt_timeout_s": attempt_s, "requests": len(answers), "answered_200": len(ok), "statuses": statuses,
            "lost": sum(a.status is None for a in answers),
            "lost_ids": [f"{a.kind} {a.request_id}" for a in answers if a.status is None][:10],
            # a second answer to one request on the wire (the client drops it), or an id logged twice
            "duplicated": sum(c.counters["duplicates"] for c in zclients) + len(ids) - len(set(ids)),
            "late": sum(r.late for r in robots),
            "failovers": sum(c.counters["failovers"] for c in zclients),
            "latency_ms_200": _percentiles(ok),
            "by_kind": {kind: _percentiles([a.seconds * 1000 for a in answers if a.kind == kind and a.status == 200])
                        for kind in ("query", "pubsub")},
            "rss_mb_ready": rss_ready, "rss_mb_start": rss_start, "rss_mb_end": rss_end,
            "rss_mb_every_5s": [round(x) for x in series], "zenoh_shm_mb_end": shm_end}


def _rss_series(server: ServerProcess, end: float, every_s: float = 5.0) -> list[float]:
    """The server's own RSS every `every_s` until `end`, sampled by a thread into the list returned."""
    series: list[float] = []

    def sample() -> None:
        while time.monotonic() < end and server.proc.poll() is None:
            series.append(server.rss_mb())
            time.sleep(every_s)

    threading.Thread(target=sample, name="rss", daemon=True).start()
    return series


def _sleep_until(when: float, progress: bool, end: float) -> None:
    while (left := when - time.monotonic()) > 0:
        if progress:
            print(f"\r  load: {max(0.0, end - time.monotonic()):4.0f} s left", end="", file=sys.stderr, flush=True)
        time.sleep(min(1.0, left))


def print_fault_table(s: dict) -> None:
    lat = s["latency_ms_200"]
    print(f"\n{s['fault']}: {s['clients']} clients, {s['duration_s']:g} s: {s['requests']} requests, "
          f"{s['answered_200']} answered 200, statuses {s['statuses']}, lost {s['lost']} (late {s['late']}), "
          f"duplicated {s['duplicated']}, failovers "
          f"{s['failovers']}, p50/p95/p99 {lat['p50'] or 0:.0f}/{lat['p95'] or 0:.0f}/{lat['p99'] or 0:.0f} ms, "
          f"RSS {s['rss_mb_start']:.0f} -> {s['rss_mb_end']:.0f} MiB")


# ---------------------------------------------------------------- capacity: steer alone, at rising concurrency


CAPACITY_TASK = "pick up the cup by its handle and keep it upright"


def run_capacity(bundle: Path, levels: list[int], *, duration_s: float, threads: int, n_plans: int, log_dir: Path,
                 settings: dict | None = None, progress: bool = False) -> dict:
    """One replica as deployed (the service's default queue and batching, `threads` torch threads,
    `settings` on top); at each level, that many robots steer in a closed loop (each asks again as
    soon as it has its answer) for `duration_s`, with N plans -> the default K."""
    server = ServerProcess(bundle, settings={"torch_threads": threads, **(settings or {})}, log_dir=log_dir)
    t0 = time.monotonic()
    server.start()
    try:
        server.wait_ready(600)
        cold_start_s = time.monotonic() - t0
        info = httpx.get(f"{server.url}/info", timeout=30).json()
        body = multimodal_request(info, n_plans, 0, CAPACITY_TASK)
        rows = []
        for clients in levels:
            if progress:
                print(f"  {clients} robots at once", file=sys.stderr)
            report = run_load(server.url, info, clients=clients, duration_s=duration_s, server=server,
                              mix=(("steer", 1),), bodies={"steer": body}, timeout_s=120, progress=progress)
            s = report.summary()
            ok = [o for o in report.outcomes if o.status == 200]
            rows.append({"clients": clients, "decisions": len(ok), "wall_s": report.wall_s,
                         "decisions_per_s": len(ok) / report.wall_s, "statuses": s["by_endpoint"]["steer"]["statuses"],
                         "latency_ms": s["latency_ms_200"], "mean_batch": float(np.mean([o.batch for o in ok])),
                         "problems": s["problems"], "rss_mb_end": report.rss_mb_end})
    finally:
        server.stop()
    return {"bundle": str(bundle), "n_plans": n_plans, "k": body["k"], "torch_threads": threads,
            "duration_s": duration_s, "cold_start_s": cold_start_s, "levels": rows}


def print_capacity_table(s: dict) -> None:
    print(f"\ncapacity of one replica, {s['bundle']}, N={s['n_plans']} -> K={s['k']}, {s['torch_threads']} threads, "
          f"{s['duration_s']:g} s per row, started in {s['cold_start_s']:.1f} s")
    print(f"{'robots':>7}{'decisions/s':>13}{'p50 s':>8}{'p95 s':>8}{'mean batch':>12}  statuses")
    for r in s["levels"]:
        lat = r["latency_ms"]
        print(f"{r['clients']:>7}{r['decisions_per_s']:>13.2f}{lat['p50'] / 1000:>8.2f}{lat['p95'] / 1000:>8.2f}"
              f"{r['mean_batch']:>12.1f}  {r['statuses']}")


# ---------------------------------------------------------------- the table of all runs


def _last_half(s: dict) -> str:
    """RSS growth over the second half of a fault run (after the survivor took the other's load)."""
    series = s.get("rss_mb_every_5s") or []
    if len(series) < 4:
        return "-"
    mid, end = series[len(series) // 2], series[-1]
    return f"{mid} -> {end} ({(end / mid - 1) * 100:+.1f}%)"


def write_table(folder: Path = RESULTS) -> Path:
    """bench/results/load.md from every load*.json there."""
    rows = []
    for path in sorted(folder.glob("load*.json")):
        s = json.loads(path.read_text())
        statuses = s.get("statuses") or {k: sum(e["statuses"].get(k, 0) for e in s["by_endpoint"].values())
                                         for k in ("429", "504")}
        lat = s["latency_ms_200"]
        p95 = f"{lat['p95']:.0f}" if lat.get("p95") is not None else "-"
        dup = s.get("duplicated", sum("answered" in p and "times" in p for p in s.get("problems", [])))
        rows.append({"bundle": s["bundle"], "run": s.get("fault", "HTTP load"),
                     "clients x s": f"{s['clients']} x {s['duration_s']:g}", "requests": s["requests"],
                     "200": s["answered_200"], "429": statuses.get("429", 0), "504": statuses.get("504", 0),
                     "lost": s["lost"],
                     "duplicated": dup,
                     "p50 / p95 / p99 ms": f"{lat['p50']:.0f} / {p95} / {lat['p99']:.0f}",
                     "own RSS MiB after warm-up -> end": f"{s['rss_mb_start']:.0f} -> {s['rss_mb_end']:.0f} "
                                                         f"({(s['rss_mb_end'] / s['rss_mb_start'] - 1) * 100:+.0f}%)",
                     "own RSS, last half of the run": _last_half(s), "load average": s.get("load_average", "-")})
    out = folder / "load.md"
    out.write_text(document(None, "Load and fault runs (`python -m bench.load`; 2 shared CPU cores, see the load "
                                  "average)", table(rows)))
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_arguments(p, bundle=None, help={"bundle": "bundle directory (default: a tiny random bundle in a temp dir)"})
    p.add_argument("--fault", choices=("kill", "stall"), help="two zenoh replicas; kill or stall the first")
    p.add_argument("--capacity", metavar="C,C,...", help="steer alone on one replica with default settings, "
                   "at each of these concurrencies for --duration s (writes bench/results/capacity[_<bundle>].json)")
    p.add_argument("--plans", type=int, default=100, help="--capacity: plans per decision")
    add_arguments(p, threads=os.cpu_count(), help={"threads": "--capacity: the replica's torch threads"})
    p.add_argument("--clients", type=int, default=16)
    p.add_argument("--duration", type=float, default=60.0, help="seconds")
    p.add_argument("--queue-size", type=int, default=8, help="server queue (small, so that 429s happen)")
    p.add_argument("--max-batch", type=int, default=4)
    p.add_argument("--deadline-ms", type=float, default=30_000, help="fault runs: each request's deadline")
    p.add_argument("--attempt-s", type=float, default=10.0, help="fault runs: a zenoh query attempt's timeout")
    add_arguments(p, out=None, help={"out": "JSON output (default: bench/results/load[_<bundle>][_<fault>].json)"})
    p.add_argument("--table", action="store_true", help="only write bench/results/load.md from the JSON files")
    p.add_argument("--log-dir", type=Path, help="keep the servers' logs here (default: a temp dir)")
    args = p.parse_args()
    if args.table:
        print(f"wrote {write_table()}")
        return 0

    name = args.bundle.name if args.bundle else None
    if args.capacity:
        if args.bundle is None:
            p.error("--capacity measures a real bundle: give --bundle")
        with tempfile.TemporaryDirectory(prefix="forewarn-capacity-") as tmp:
            summary = run_capacity(args.bundle, [int(c) for c in args.capacity.split(",")], duration_s=args.duration,
                                   threads=args.threads, n_plans=args.plans, log_dir=args.log_dir or Path(tmp),
                                   progress=True)
        summary = {**summary, "cpus": os.cpu_count(), "load_average": " ".join(f"{x:.1f}" for x in os.getloadavg())}
        print_capacity_table(summary)
        print(f"wrote {write(args.out or RESULTS / f'capacity_{name}.json', summary)}")
        return 0 if not any(r["problems"] for r in summary["levels"]) else 1
    out = args.out or RESULTS / ("load" + "".join(f"_{x}" for x in (name, args.fault) if x) + ".json")
    settings = {"queue_size": args.queue_size, "max_batch": args.max_batch}
    if args.bundle is None:
        settings["narration_tokens"] = 8  # the tiny bundle's LM is random: short narrations
    with tempfile.TemporaryDirectory(prefix="forewarn-load-") as tmp:
        bundle = args.bundle
        if bundle is None:
            from models.bundle import make_tiny_bundle

            bundle = make_tiny_bundle(Path(tmp) / "tiny")
        if args.fault:
            summary = run_fault(bundle, args.fault, clients=args.clients, duration_s=args.duration,
                                settings=settings, log_dir=args.log_dir or Path(tmp), deadline_ms=args.deadline_ms,
                                attempt_s=args.attempt_s, progress=True)
            ok = summary["lost"] == summary["duplicated"] == 0
        else:
            server = ServerProcess(bundle, settings=settings, log_dir=Path(tmp)).start()
            try:
                server.wait_ready(600)
                info = httpx.get(f"{server.url}/info", timeout=10).json()
                report = run_load(server.url, info, clients=args.clients, duration_s=args.duration, server=server,
                                  progress=True)
            finally:
                server.stop()
            summary = report.summary()
            ok = not summary["problems"]
    summary = {"bundle": str(args.bundle or "tiny random"), "queue_size": args.queue_size,
               "max_batch": args.max_batch, "cpus": os.cpu_count(),
               "load_average": " ".join(f"{x:.1f}" for x in os.getloadavg()), **summary}
    (print_fault_table if args.fault else print_table)(summary)
    print(f"wrote {write(out, summary)}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
