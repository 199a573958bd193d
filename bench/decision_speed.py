"""This tree's decision against another commit's, side by side on this CPU, in one run, on the same fixed
requests. Both serve the same bundle at `forewarn serve`'s defaults (only the deadlines are lifted, so
that a slow baseline under load is measured rather than cut off); each request goes to both in turn,
the first of the two alternating, so that the machine's load falls on both alike.

Per server: msgpack /steer end to end (p50, p95) and the server's stage medians; the p50 beside a
second process busy on two threads, against its own quiet p50 on the same requests; throughput with
16 concurrent clients against one. Between them, on each request: the same chosen plan, the same
abstention, the same narration of the chosen plan.

    python -m bench.decision_speed --baseline 5f448d6          # bundles/cup, 100 simulator requests
    python -m bench.decision_speed --baseline HEAD~3 --requests 20 --load-requests 10
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import tarfile
import tempfile
import time
from pathlib import Path

import numpy as np
from forewarn_client import Client

from bench.harness import REPO, ServerProcess, load_bundle
from bench.results import RESULTS, add_arguments, document, table, write
from bench.service_latency import competing_load, fixed_requests, measure_throughput, stats
from service.metrics import STAGES
from service.settings import usable_cores

CODE = ("cli", "clients", "models", "service", "sim", "training", "pyproject.toml")  # what a server runs from
# `forewarn serve`'s defaults (the harness would pin one torch thread), with the deadlines lifted
SETTINGS = {"torch_threads": usable_cores(), "default_deadline_ms": 3_600_000, "max_deadline_ms": 3_600_000}


def unpack(rev: str, into: Path) -> Path:
    """The code of commit `rev` (not its bundles), as files under `into`."""
    names = set(subprocess.run(["git", "ls-tree", "--name-only", rev], cwd=REPO, capture_output=True, text=True,
                               check=True).stdout.split())
    archive = into / "tree.tar"
    subprocess.run(["git", "archive", "-o", str(archive), rev, *sorted(names & set(CODE))], cwd=REPO, check=True)
    with tarfile.open(archive) as tar:
        tar.extractall(into / "tree", filter="data")
    return into / "tree"


def cpu_name() -> str:
    info = Path("/proc/cpuinfo").read_text() if Path("/proc/cpuinfo").exists() else ""
    name = next((line.split(":", 1)[1].strip() for line in info.splitlines() if line.startswith("model name")), "?")
    flags = next((line.split(":", 1)[1].split() for line in info.splitlines() if line.startswith("flags")), [])
    return f"{name}, {os.cpu_count()} cores, " + ("AMX" if "amx_tile" in flags else "no AMX") + \
        (", AVX-512 BF16" if "avx512_bf16" in flags else "")


def side_by_side(clients: dict[str, Client], requests: list[dict]) -> dict[str, list[tuple[float, dict]]]:
    """Every request to every server in turn, which goes first alternating: per server [(ms, answer)]."""
    names, out = list(clients), {name: [] for name in clients}
    for i, body in enumerate(requests):
        for name in names if i % 2 == 0 else names[::-1]:
            t0 = time.perf_counter()
            doc = clients[name].request("steer", body)
            out[name].append(((time.perf_counter() - t0) * 1000, doc))
    return out


def agreement(base: list[dict], new: list[dict]) -> dict:
    def chosen(doc: dict) -> dict:
        return doc["candidates"][doc["chosen"]]

    plan = sum(np.array_equal(np.asarray(a["plan"]), np.asarray(b["plan"])) for a, b in zip(base, new, strict=True))
    abstain = sum(a["abstain"] == b["abstain"] for a, b in zip(base, new, strict=True))
    narration = sum(chosen(a)["narration"] == chosen(b)["narration"] for a, b in zip(base, new, strict=True))
    return {"requests": len(base), "same_chosen_plan": int(plan), "same_abstention": int(abstain),
            "same_chosen_narration": int(narration), "abstained": {"baseline": sum(a["abstain"] for a in base),
                                                                   "new": sum(b["abstain"] for b in new)}}


def under_load_with_priority(bundle: Path, requests: list[dict], nice: int, load_threads: int) -> dict:
    """This tree served at nice `nice`: its p50 beside the competing job against its own quiet p50, on the
    same requests."""
    server = ServerProcess(bundle, server_id="new-priority", settings={**SETTINGS, "cpu_priority": nice}).start()
    try:
        server.wait_ready(900)
        with Client(server.url, encoding="msgpack", timeout_s=3600, retries=0) as client:
            client.request("steer", requests[0])
            quiet = side_by_side({"new": client}, requests)["new"]
            with competing_load(load_threads):
                loaded = side_by_side({"new": client}, requests)["new"]
    finally:
        server.stop()
    return {"cpu_priority": nice, "load_threads": load_threads, "p50_ms": statistics.median(ms for ms, _ in loaded),
            "quiet_p50_ms_same_requests": statistics.median(ms for ms, _ in quiet)}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", required=True, help="the commit to compare with (e.g. the last release)")
    add_arguments(parser, bundle=REPO / "bundles" / "cup", requests=100, name=None)
    parser.add_argument("--load-requests", type=int, default=30, help="requests measured beside the competing job")
    parser.add_argument("--decoded-requests", type=int, default=30,
                        help="requests this tree also answers with every narration decoded (return.narrations)")
    parser.add_argument("--load-threads", type=int, default=2, help="threads the competing job keeps busy")
    parser.add_argument("--concurrency", type=int, default=16, help="concurrent clients of the throughput run")
    parser.add_argument("--cpu-priority", type=int, help="also measure this tree beside the job served at this "
                        "nice value (`forewarn serve --cpu-priority`; below 0 needs root or CAP_SYS_NICE)")
    args = parser.parse_args()

    bundle = load_bundle(args.bundle)
    requests, origin = fixed_requests(bundle, args.requests)
    del bundle
    rev = subprocess.run(["git", "rev-parse", "--short", args.baseline], cwd=REPO, capture_output=True, text=True,
                         check=True).stdout.strip()
    cpu = cpu_name()
    print(f"{len(requests)} requests ({origin}); baseline {rev} against this tree; {cpu}", flush=True)
    result: dict = {"bundle": str(args.bundle.relative_to(REPO) if args.bundle.is_relative_to(REPO) else args.bundle),
                    "requests": origin, "baseline": rev, "cpu": cpu, "torch_threads": SETTINGS["torch_threads"],
                    "time": time.strftime("%Y-%m-%dT%H:%M:%S")}
    with tempfile.TemporaryDirectory(prefix="forewarn-baseline-") as tmp:
        servers = {"baseline": ServerProcess(args.bundle, server_id="baseline", settings=SETTINGS,
                                             source=unpack(rev, Path(tmp))),
                   "new": ServerProcess(args.bundle, server_id="new", settings=SETTINGS)}
        servers = {name: s.start() for name, s in servers.items()}
        try:
            for s in servers.values():
                s.wait_ready(900)
            clients = {name: Client(s.url, encoding="msgpack", timeout_s=3600, retries=0)
                       for name, s in servers.items()}
            for c in clients.values():
                c.request("steer", requests[0])  # the connection and the task's verdicts warm
            print("  quiet ...", flush=True)
            quiet = side_by_side(clients, requests)
            result["agreement"] = agreement([d for _, d in quiet["baseline"]], [d for _, d in quiet["new"]])
            result["quiet"] = {name: {"end_to_end_ms": stats([ms for ms, _ in runs]),
                                      "server_ms": {s: statistics.median(d["timings_ms"][s] for _, d in runs)
                                                    for s in STAGES}}
                               for name, runs in quiet.items()}
            print(f"  this tree with every narration decoded, x{args.decoded_requests} ...", flush=True)
            asked = [{**body, "return": {"narrations": True}} for body in requests[:args.decoded_requests]]
            decoded = side_by_side({"new": clients["new"]}, asked)["new"]
            result["decoded"] = {"end_to_end_ms": stats([ms for ms, _ in decoded]), **agreement(
                [d for _, d in quiet["new"][:len(decoded)]], [d for _, d in decoded])}
            print(f"  beside a job busy on {args.load_threads} threads ...", flush=True)
            with competing_load(args.load_threads):
                loaded = side_by_side(clients, requests[:args.load_requests])
            result["under_load"] = {name: {"p50_ms": statistics.median(ms for ms, _ in runs),
                                           "quiet_p50_ms_same_requests": statistics.median(
                                               ms for ms, _ in quiet[name][:args.load_requests]),
                                           "load_threads": args.load_threads,
                                           "server_ms": {s: statistics.median(d["timings_ms"][s] for _, d in runs)
                                                         for s in STAGES}}
                                    for name, runs in loaded.items()}
            if args.cpu_priority is not None:
                print(f"  this tree at nice {args.cpu_priority}, quiet and beside the job ...", flush=True)
                result["under_load_with_priority"] = under_load_with_priority(
                    args.bundle, requests[:args.load_requests], args.cpu_priority, args.load_threads)
            result["throughput"] = {}
            for name, s in servers.items():
                print(f"  {name}: throughput, 1 and {args.concurrency} clients ...", flush=True)
                result["throughput"][name] = {
                    "one": measure_throughput(s.url, requests[0], 1, 4),
                    "many": measure_throughput(s.url, requests[0], args.concurrency, 1)}
            for c in clients.values():
                c.close()
        finally:
            for s in servers.values():
                s.stop()
    out = RESULTS / f"decision_speed_{args.name or Path(args.bundle).name}.json"
    write(out, result, markdown(result))
    return 0


def markdown(r: dict) -> str:
    q, load, tp, agree = r["quiet"], r["under_load"], r["throughput"], r["agreement"]

    def ratio(stat: str) -> str:
        return f"{q['new']['end_to_end_ms'][stat] / q['baseline']['end_to_end_ms'][stat]:.2f}"

    rows = [
        {"": "msgpack /steer p50 (ms)", "baseline": f"{q['baseline']['end_to_end_ms']['median']:.0f}",
         "new": f"{q['new']['end_to_end_ms']['median']:.0f}",
         "new / baseline": ratio("median")},
        {"": "msgpack /steer p95 (ms)", "baseline": f"{q['baseline']['end_to_end_ms']['p95']:.0f}",
         "new": f"{q['new']['end_to_end_ms']['p95']:.0f}",
         "new / baseline": ratio("p95")},
        {"": f"new with every narration decoded (`return.narrations`), p50 / p95 (ms), {r['decoded']['requests']} "
             "requests", "new": f"{r['decoded']['end_to_end_ms']['median']:.0f} / "
                                f"{r['decoded']['end_to_end_ms']['p95']:.0f}"}]
    def load_ratio(u: dict) -> str:
        return f"{u['p50_ms']:.0f} / {u['quiet_p50_ms_same_requests']:.0f} = " \
               f"{u['p50_ms'] / u['quiet_p50_ms_same_requests']:.2f}x"

    for name in ("baseline", "new"):
        rows.append({"": f"{name}: p50 beside a {load[name]['load_threads']}-thread job (ms) / its quiet p50",
                     name: load_ratio(load[name])})
    if "under_load_with_priority" in r:
        u = r["under_load_with_priority"]
        rows.append({"": f"new at nice {u['cpu_priority']} (`--cpu-priority`): p50 beside the job (ms) / its quiet p50",
                     "new": load_ratio(u)})
    for name in ("baseline", "new"):
        one, many = tp[name]["one"], tp[name]["many"]
        rows.append({"": f"{name}: throughput, {many['concurrency']} clients / 1 client (req/s)",
                     name: f"{many['throughput_per_s']:.2f} / {one['throughput_per_s']:.2f} = "
                           f"{many['throughput_per_s'] / one['throughput_per_s']:.2f}x "
                           f"(mean batch {many['mean_batch_size']:.1f})"})
    stages = [{"stage": s, **{f"{name}{where}": f"{runs[name]['server_ms'][s]:.0f}"
                              for where, runs in (("", q), (", beside the job", load)) for name in ("baseline", "new")}}
              for s in STAGES]
    n = agree["requests"]
    return document(
        f"Decision speed: this tree against {r['baseline']} ({r['bundle']})",
        f"{r['cpu']}; {r['requests']}; N=100 plans -> K=6 at `forewarn serve`'s defaults ({r['torch_threads']} "
        f"torch threads); {r['time']}.",
        table(rows), "Server stage medians (ms), quiet and beside the job:", table(stages),
        f"On the same {n} requests: the same chosen plan {agree['same_chosen_plan']}/{n}, the same abstention "
        f"{agree['same_abstention']}/{n} (abstained: baseline {agree['abstained']['baseline']}, new "
        f"{agree['abstained']['new']}), the same narration of the chosen plan {agree['same_chosen_narration']}/{n}. "
        f"With every narration decoded, this tree chose the same plan as without on "
        f"{r['decoded']['same_chosen_plan']}/{r['decoded']['requests']} and abstained alike on "
        f"{r['decoded']['same_abstention']}/{r['decoded']['requests']}.")


if __name__ == "__main__":
    raise SystemExit(main())
