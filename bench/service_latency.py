"""Benchmark of the steering service: /steer with N plans -> K modes, per stage and end to end (median,
p95) over HTTP-JSON, HTTP-msgpack and zenoh; throughput at 1, 4 and 16 concurrent clients; and, in the
same run on the same model, the paper-style pipeline (one narration at a time with plain greedy
decoding, then free-text reasoning to pick) as the baseline, reported as a ratio. Plan aggregation is also timed against
tslearn's TimeSeriesKMeans (the paper's implementation).

Also: the cold start (process start to /readyz 200); the msgpack p50 again while a second process keeps
every core busy (`--no-load` skips it); and the LM runtime's decoding candidates, one row each, on a
fixed set of requests (`--candidates N`, simulator observations with the base policy's plans when
the bundle is a simulator task's, else synthetic ones): latency by stage, and on how many requests
the narrations and the choice are those of the first row (the decoder before these changes).

The server runs as a real `forewarn serve` process on loopback; the baseline runs in this process on
its own copy of the same bundle, while the server is idle. Prints a table, writes JSON to
bench/results/.

    python -m bench.service_latency              # bundles/cup, or an untrained SmolLM2 timing bundle
    python -m bench.service_latency --bundle DIR --reps 10
    python -m bench.service_latency --quick      # tiny random bundle, few repetitions (smoke run)
    python -m bench.service_latency --only-candidates --candidates 50   # the decoding rows alone
"""

from __future__ import annotations

import argparse
import os
import platform
import re
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

# before torch loads: the short OpenMP spins `forewarn serve` uses (cli.main.short_openmp_spins);
# the LM runtime takes threads away from a decode while other processes are busy
# (models.cpu_load.CpuShare). The servers it starts inherit both.
from cli.main import short_openmp_spins  # noqa: E402

short_openmp_spins()

import numpy as np  # noqa: E402
import torch  # noqa: E402
from forewarn_client import Client  # noqa: E402

from bench.harness import REPO, ServerProcess, load_bundle, multimodal_request  # noqa: E402
from bench.results import RESULTS, add_arguments, document, table, write  # noqa: E402
from models.aggregate import aggregate_plans, standardize  # noqa: E402
from models.backbone import serving_dtype  # noqa: E402
from models.lm_runtime import RuntimeMemory  # noqa: E402
from models.options import DEFAULT_K  # noqa: E402
from models.steering import imagine, steer  # noqa: E402
from models.verifiers import CALIBRATIONS  # noqa: E402
from service.metrics import STAGES  # noqa: E402
from service.settings import usable_cores  # noqa: E402

REASONING = ("Think about each behaviour in turn: does it fulfil the task? Then end with a line "
             "'Answer: <letter>'.")


def stats(values) -> dict:
    arr = np.asarray(values, dtype=float)
    return {"median": float(np.median(arr)), "p95": float(np.percentile(arr, 95)), "n": int(arr.size)}


# ---------------------------------------------------------------- bundles


def timing_bundle(out: Path) -> Path:
    """An untrained bundle of the real sizes: the `small` world model and SmolLM2-135M with fresh
    LoRA adapters and projector. Its answers mean nothing; its timings are those of a trained one."""
    from models.backbone import DEFAULT_BACKBONE, load_backbone
    from models.bundle import Bundle
    from models.lm_runtime import LatentLM
    from models.world_model import WorldModel, WorldModelConfig

    if (out / "bundle.json").is_file():
        return out
    torch.manual_seed(0)
    wm = WorldModel(WorldModelConfig.preset("small")).eval()
    model, tokenizer = load_backbone(DEFAULT_BACKBONE, "cpu")
    lm = LatentLM.create(model, tokenizer, wm.latent_dim, random_init=True)
    return Bundle.write(out, wm, lm, name="timing-smollm2-untrained", backbone=DEFAULT_BACKBONE,
                        extra={"note": "untrained adapters and world model: for timings only"})


def pick_bundle(args) -> tuple[Path, str]:
    if args.bundle:
        return Path(args.bundle), "given"
    if args.quick:
        from models.bundle import make_tiny_bundle

        return make_tiny_bundle(REPO / "cache" / "bench-tiny-bundle"), "tiny random (--quick)"
    if (REPO / "bundles" / "cup" / "bundle.json").is_file():
        return REPO / "bundles" / "cup", "default bundle"
    return timing_bundle(REPO / "cache" / "bench-timing-bundle"), "untrained SmolLM2-135M (bundles/cup not found)"


# ---------------------------------------------------------------- the server


def serve(bundle: Path, threads: int, max_batch: int, calibration: str | None) -> ServerProcess:
    settings = {"torch_threads": threads, "max_batch": max_batch, "max_plans": 256,
                "max_batch_candidates": DEFAULT_K * max_batch, "queue_size": 256,
                # big batches of a real LM on 2 cores take minutes
                "max_deadline_ms": 3_600_000, "default_deadline_ms": 3_600_000}
    if calibration:
        settings["choice_calibration"] = calibration
    return ServerProcess(bundle, server_id="bench", zenoh=True, settings=settings).start()


def measure_transport(client: Client, body: dict, reps: int) -> dict:
    client.request("steer", body)  # warm the connection
    e2e, server = [], {s: [] for s in STAGES}
    for _ in range(reps):
        t0 = time.perf_counter()
        doc = client.request("steer", body)
        e2e.append((time.perf_counter() - t0) * 1000)
        for s in STAGES:
            server[s].append(doc["timings_ms"][s])
    return {"end_to_end_ms": stats(e2e), "server_ms": {s: stats(v) for s, v in server.items()}}


def measure_throughput(url: str, body: dict, concurrency: int, per_client: int) -> dict:
    clients = [Client(url, timeout_s=600, retries=0) for _ in range(concurrency)]
    latencies, batch_sizes, barrier = [], [], threading.Barrier(concurrency)
    lock = threading.Lock()

    def run(c: Client) -> None:
        barrier.wait()
        for _ in range(per_client):
            t0 = time.perf_counter()
            doc = c.request("steer", body)
            with lock:
                latencies.append((time.perf_counter() - t0) * 1000)
                batch_sizes.append(doc["batch"]["size"])

    threads = [threading.Thread(target=run, args=(c,)) for c in clients]
    t0 = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    for c in clients:
        c.close()
    return {"concurrency": concurrency, "requests": len(latencies), "wall_s": wall,
            "throughput_per_s": len(latencies) / wall, "latency_ms": stats(latencies),
            "mean_batch_size": float(np.mean(batch_sizes))}


# ---------------------------------------------------------------- the paper-style baseline


def reasoning_pick(bundle, task: str, narrations: list[str], max_new_tokens: int) -> tuple[int, str]:
    """Free-text reasoning over the options with plain `generate`, then the letter it names (by the
    bundle's local verifier adapter; the bare backbone for an external verifier)."""
    from models.verifiers import LABELS

    lm = bundle.lm

    options = "\n".join(f"{LABELS[i]}. {n}" for i, n in enumerate(narrations))
    user = lm.prompts["choose"].format(task=task, options=options).rsplit("\n", 1)[0] + "\n" + REASONING
    messages = [{"role": "system", "content": lm.prompts["system"]}, {"role": "user", "content": user}]
    ids = lm.tokenizer.apply_chat_template(messages, add_generation_prompt=True, return_tensors="pt",
                                           return_dict=True)
    with torch.inference_mode(), lm.adapter(getattr(bundle.verifier, "adapter", "base")):
        out = lm.model.generate(input_ids=ids["input_ids"].to(lm.device), attention_mask=ids["attention_mask"].to(
            lm.device), max_new_tokens=max_new_tokens, min_new_tokens=max_new_tokens, do_sample=False,
            pad_token_id=lm.tokenizer.pad_token_id)
    text = lm.tokenizer.decode(out[0, ids["input_ids"].shape[1]:], skip_special_tokens=True)
    found = re.findall(rf"Answer:\s*([{LABELS[:len(narrations)]}])", text)
    return (LABELS.index(found[-1]) if found else 0), text


# the LM runtime's switches, all off: plain greedy decoding, every prefix and pass computed
PLAIN = {"speculative": False, "cache_prefix": False, "cache_scores": False}
ALL_ON = {"speculative": True, "cache_prefix": True, "cache_scores": True}  # the runtime's defaults


@contextmanager
def lm_runtime(lm, switches: dict, memory: RuntimeMemory | None = None):
    """The LM runtime with these switches and this memory (a fresh one by default) for the duration."""
    saved = {k: getattr(lm, k) for k in (*switches, "memory")}
    for k, v in switches.items():
        setattr(lm, k, v)
    lm.memory = memory or RuntimeMemory()
    try:
        yield
    finally:
        for k, v in saved.items():
            setattr(lm, k, v)


def paper_style_steer(bundle, req, k: int, reasoning_tokens: int) -> dict:
    """The paper's pipeline shape: aggregate, imagine, narrate each candidate on its own with plain
    greedy decoding (the runtime's drafts and caches are this project's, not the paper's), then let
    the LM reason in free text and read the chosen letter from its answer."""
    with lm_runtime(bundle.lm, PLAIN):
        return _paper_style_steer(bundle, req, k, reasoning_tokens)


def _paper_style_steer(bundle, req, k: int, reasoning_tokens: int) -> dict:
    wm, lm = bundle.world_model, bundle.lm
    times = {}
    t0 = time.perf_counter()
    modes, _ = aggregate_plans(req["plans"], k, representative="mean")
    times["aggregate"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    (latents,) = imagine(wm, [req["observation"]], [modes], lm.n_latents)
    times["world_model"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    narrations = [bundle.narrator.narrate(latents[i:i + 1])[0] for i in range(len(modes))]
    times["narrate"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    chosen, _ = reasoning_pick(bundle, req["task"], narrations, reasoning_tokens)
    times["verify"] = time.perf_counter() - t0
    times["total"] = sum(times.values())
    return {"chosen": chosen, **{f"{s}_ms": v * 1000 for s, v in times.items()}}


def steer_inprocess(bundle, body: dict, options) -> dict:
    t0 = time.perf_counter()
    decision = steer(bundle, body["observation"], body["plans"], body["task"], body["k"], options)
    return {**{f"{s}_ms": v for s, v in decision.stage_ms.items()}, "total_ms": (time.perf_counter() - t0) * 1000}


# ---------------------------------------------------------------- competing load, cold start

LOAD_SCRIPT = ("import torch, sys; torch.set_num_threads(int(sys.argv[1])); a = torch.randn(384, 384)\n"
               "while True: a = torch.tanh(a @ a)")


@contextmanager
def competing_load(threads: int):
    """A second process keeping `threads` cores busy (matrix products, as a training job would, with
    OpenMP's default spinning waits)."""
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT")}
    proc = subprocess.Popen([sys.executable, "-c", LOAD_SCRIPT, str(threads)], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    try:
        time.sleep(2)  # running before the first request
        yield proc
    finally:
        proc.terminate()
        proc.wait(10)


# ---------------------------------------------------------------- LM runtime candidates on fixed requests

# name -> LatentLM switches; the first row is the reference the others are compared with
DECODING_CANDIDATES = {  # name -> (runtime switches, how the bundle is loaded: LM dtype, narrator merged)
    "plain greedy, prefix recomputed, every pass computed, fp32 (before)": (PLAIN, ("float32", False)),
    "prefix KV kept from load": ({**PLAIN, "cache_prefix": True}, ("float32", False)),
    "repeated label scoring answered from memory": ({**PLAIN, "cache_scores": True}, ("float32", False)),
    "speculative (own n-gram drafts)": ({**PLAIN, "speculative": True}, ("float32", False)),
    "all three, fp32": (ALL_ON, ("float32", False)),
    "all three, fp32, narrator merged (the default without native bf16)": (ALL_ON, ("float32", True)),
    "all three, bf16, narrator merged (the default with native bf16)": (ALL_ON, ("bfloat16", True)),
}


PAPER_SPECS = ("cup_serve", "cup_oily_handle", "fork_sanitation", "fork_contact")  # the paper's descriptions


def fixed_requests(bundle, n: int, seed: int = 123) -> tuple[list[dict], str]:
    """n steer requests: for a simulator task's bundle (same cameras), seeded resets of that task with
    100 base-policy plans each, the paper's task descriptions for it in turn; else synthetic ones."""
    task = bundle.manifest["name"].split("-")[0]
    try:
        from sim.env import TabletopEnv
        from sim.episode import episode_seeds
        from sim.policy import BasePolicy
        from sim.scene import CAMERAS
        from sim.spec import load_spec

        descriptions = [load_spec(name).description for name in PAPER_SPECS if name.startswith(f"{task}_")]
        if not descriptions or list(CAMERAS) != list(bundle.world_model.cfg.cameras):
            raise ValueError(f"{task}: not a simulator task of this bundle")
        env = TabletopEnv(task)
    except (ImportError, ValueError):
        info = {"observation": {"cameras": list(bundle.world_model.cfg.cameras),
                                "image_shape": [bundle.world_model.cfg.image_size] * 2 + [3],
                                "proprio_dim": bundle.world_model.cfg.proprio_dim},
                "action": bundle.manifest["action"]}
        return [multimodal_request(info, 100, seed + i, "pick up the cup by its handle and keep it upright")
                for i in range(n)], "synthetic"
    policy, phase, out = BasePolicy(env.task), env.task.phases[0], []
    for i in range(n):
        scene, rng, _ = episode_seeds(seed, i, "eval")
        env.reset(scene)
        plans, _ = policy.sample(env, phase, 100, rng)
        out.append({"task": descriptions[i % len(descriptions)], "observation": env.observe(),
                    "plans": plans.astype(np.float32), "k": DEFAULT_K})
    env.close()
    return out, f"simulator {task} (seeded resets, base-policy plans), {len(descriptions)} task descriptions"


def decoding_candidates(bundles: dict[tuple, object], requests: list[dict], options) -> dict:
    """Every candidate on every request, in turn per request (so all see the same machine load), on
    the bundle loaded as the candidate says (LM dtype, narrator merged). Each keeps its own runtime memory (draft table,
    prefix KV, remembered label scores), empty at the first request and filled by the requests
    before, as in a server since its start. Besides identical texts, a narration counts as the same
    outcome when it names the same category as the reference's (training.evaluate's matcher, which
    narration GT accuracy uses: accuracy cannot move by more than the share of changed categories)."""
    from training.narration_categories import narration_category

    memories = {name: RuntimeMemory() for name in DECODING_CANDIDATES}  # no row profits from another's work
    runs = {name: [] for name in DECODING_CANDIDATES}
    for body in requests:
        for name, (switches, loading) in DECODING_CANDIDATES.items():
            bundle = bundles[loading]
            with lm_runtime(bundle.lm, switches, memories[name]):
                t0 = time.perf_counter()
                d = steer(bundle, body["observation"], body["plans"], body["task"], body["k"], options)
            runs[name].append({"stage_ms": {**d.stage_ms, "total": (time.perf_counter() - t0) * 1000},
                               "narrations": [c.narration for c in d.candidates], "chosen": d.chosen})
    task = next(iter(bundles.values())).manifest["name"].split("-")[0]
    phase = {"cup": "grasp", "fork": "pick"}.get(task)

    def category(text: str):
        return narration_category(task, phase, text) if phase else text

    reference = runs[next(iter(DECODING_CANDIDATES))]
    out = {}
    for name, rs in runs.items():
        both = list(zip(rs, reference, strict=True))
        pairs = [(a, b) for r, ref in both for a, b in zip(r["narrations"], ref["narrations"], strict=True)]
        out[name] = {"stage_ms": {s: stats([r["stage_ms"][s] for r in rs]) for s in STAGES if s != "queue"},
                     "identical_narrations": sum(r["narrations"] == ref["narrations"] for r, ref in both),
                     "identical_choices": sum(r["chosen"] == ref["chosen"] for r, ref in both),
                     "narrations_compared": len(pairs), "identical_narration_count": sum(a == b for a, b in pairs),
                     "same_category_count": sum(category(a) == category(b) for a, b in pairs),
                     "changed": [[b, a] for a, b in pairs if a != b][:10], "requests": len(rs)}
    return out


# ---------------------------------------------------------------- main


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_arguments(parser, bundle=None, help={"bundle": "bundle directory (default: bundles/cup, else an untrained "
                                                       "timing bundle)"})
    parser.add_argument("--quick", action="store_true", help="tiny random bundle, 3 repetitions")
    parser.add_argument("--reps", type=int, default=5, help="sequential requests per transport")
    parser.add_argument("--n", type=int, default=100, help="plans per request")
    parser.add_argument("--concurrency", default="1,4,16")
    parser.add_argument("--per-client", type=int, default=2, help="requests per client in the throughput runs")
    parser.add_argument("--baseline-reps", type=int, default=3)
    parser.add_argument("--reasoning-tokens", type=int, default=64, help="free-text reasoning length (baseline)")
    add_arguments(parser, threads=usable_cores(), help={
        "threads": "torch threads, server and in process (default: the server's, one per usable core)"})
    parser.add_argument("--calibration", choices=CALIBRATIONS,
                        help="the service's choice calibration (default: the bundle's)")
    parser.add_argument("--no-tslearn", action="store_true", help="skip the tslearn aggregation reference")
    add_arguments(parser, out=None, help={"out": "JSON output (default bench/results/service-<bundle>.json)"})
    parser.add_argument("--candidates", type=int, default=50,
                        help="fixed requests for the decoding-candidate rows (0: skip them)")
    parser.add_argument("--only-candidates", action="store_true", help="the decoding-candidate rows alone")
    parser.add_argument("--no-load", action="store_true", help="skip the run beside a competing process")
    parser.add_argument("--load-threads", type=int, default=os.cpu_count(),
                        help="threads of the competing process (default: every core)")
    args = parser.parse_args()
    if args.quick:
        args.reps, args.baseline_reps, args.per_client, args.candidates = 3, 2, 1, min(args.candidates, 3)
    torch.set_num_threads(args.threads)
    concurrency = [int(c) for c in args.concurrency.split(",")]

    from service.settings import Settings

    bundle_path, origin = pick_bundle(args)
    print(f"bundle: {bundle_path} ({origin}); torch threads {args.threads}; N={args.n} -> K={DEFAULT_K}", flush=True)
    results: dict = {"bundle": str(bundle_path), "bundle_origin": origin, "n": args.n, "k": DEFAULT_K,
                     "torch_threads": args.threads, "cpu_count": os.cpu_count(), "python": platform.python_version(),
                     "torch": torch.__version__, "lm_dtype_default": str(serving_dtype("auto", "cpu")),
                     "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
                     "openmp_env": {k: os.environ[k] for k in ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT", "KMP_BLOCKTIME")
                                    if k in os.environ},
                     "load_average_at_start": os.getloadavg()[0]}
    if args.only_candidates:
        bundle = load_bundle(bundle_path)
        results["bundle_id"] = bundle.bundle_id
        return write_results(args, results, bundle)
    t0 = time.perf_counter()
    server = serve(bundle_path, args.threads, max(concurrency), args.calibration)
    try:
        server.wait_ready(600)
        results["cold_start_s"] = time.perf_counter() - t0
        with Client(server.url, timeout_s=600) as probe:
            info = probe.info()
        results["bundle_id"] = info["bundle"]["id"]
        results["choice_calibration"] = info["lm"]["choice_calibration"]
        body = multimodal_request(info, args.n, 0, "pick up the cup by its handle and keep it upright")
        transports = {}
        for name, make in (("http-json", lambda: Client(server.url, encoding="json", timeout_s=600)),
                           ("http-msgpack", lambda: Client(server.url, encoding="msgpack", timeout_s=600)),
                           ("zenoh", lambda: Client.zenoh([server.zenoh_endpoint], timeout_s=600,
                                                          server_id="bench"))):
            print(f"  {name} x{args.reps} ...", flush=True)
            with make() as client:
                transports[name] = measure_transport(client, body, args.reps)
        results["transports"] = transports
        if not args.no_load:
            print(f"  http-msgpack x{args.reps} beside a process busy on {args.load_threads} threads ...", flush=True)
            with competing_load(args.load_threads), Client(server.url, encoding="msgpack", timeout_s=600) as client:
                results["under_load"] = {"load_threads": args.load_threads,
                                         **measure_transport(client, body, args.reps)}
        results["throughput"] = []
        for c in concurrency:
            print(f"  throughput, {c} concurrent clients ...", flush=True)
            results["throughput"].append(measure_throughput(server.url, body, c, max(args.per_client,
                                                                                      3 if c == 1 else 1)))
    finally:
        server.stop()

    print(f"  baseline (paper-style) x{args.baseline_reps} and the service pipeline in process ...", flush=True)
    bundle = load_bundle(bundle_path)  # as the server loads it
    options = Settings(zenoh=False, choice_calibration=args.calibration).steer_options()  # as the server ran
    steer_inprocess(bundle, body, options)  # warm-up: lazy initialisation out of the timings
    paper, ours = [], []
    for _ in range(args.baseline_reps):  # alternated, so that both see the same machine load
        paper.append(paper_style_steer(bundle, body, DEFAULT_K, args.reasoning_tokens))
        ours.append(steer_inprocess(bundle, body, options))
    results["baseline_paper_style_ms"] = {s: stats([p[f"{s}_ms"] for p in paper]) for s in STAGES if s != "queue"}
    results["service_pipeline_inprocess_ms"] = {s: stats([p[f"{s}_ms"] for p in ours]) for s in STAGES
                                                if s != "queue"}
    base_total = results["baseline_paper_style_ms"]["total"]["median"]
    results["speedup_vs_baseline"] = {
        "service_pipeline_inprocess": base_total / results["service_pipeline_inprocess_ms"]["total"]["median"],
        **{name: base_total / t["end_to_end_ms"]["median"] for name, t in transports.items()}}

    results["aggregation"] = {"synthetic (6 modes)": aggregation_vs_tslearn([body["plans"]], args.no_tslearn)}
    return write_results(args, results, bundle, options)


def aggregation_vs_tslearn(plan_sets: list[np.ndarray], skip_tslearn: bool = False) -> dict:
    """Ours (median of 3 runs per plan set) against tslearn's TimeSeriesKMeans(metric="dtw") on the
    same standardised plans (the same clustering problem: ours standardises first), and the ARI
    between the two clusterings (both are k-means: different seedings may end in different optima)."""
    ours, ref_ms, ari = [], [], []
    for plans in plan_sets:
        runs = []
        for _ in range(3):
            t0 = time.perf_counter()
            labels = aggregate_plans(plans, DEFAULT_K)[1]
            runs.append((time.perf_counter() - t0) * 1000)
        ours.append(float(np.median(runs)))
        if skip_tslearn:
            continue
        from sklearn.metrics import adjusted_rand_score
        from tslearn.clustering import TimeSeriesKMeans

        z = standardize(plans).astype(np.float32)
        TimeSeriesKMeans(n_clusters=2, metric="dtw", max_iter=1).fit(z[:4, :8])  # JIT compile
        t0 = time.perf_counter()
        ref = TimeSeriesKMeans(n_clusters=DEFAULT_K, metric="dtw", random_state=0).fit(z).labels_
        ref_ms.append((time.perf_counter() - t0) * 1000)
        ari.append(float(adjusted_rand_score(ref, labels)))
    out = {"plan_sets": len(plan_sets), "n": int(plan_sets[0].shape[0]), "ours_ms": float(np.median(ours))}
    if ref_ms:
        out.update(tslearn_ms=float(np.median(ref_ms)), speedup=float(np.median(ref_ms) / np.median(ours)),
                   ari_mean=float(np.mean(ari)), ari_min=float(np.min(ari)))
    return out


def write_results(args, results: dict, bundle, options=None) -> int:
    from service.settings import Settings

    if args.candidates:
        options = options or Settings(zenoh=False, choice_calibration=args.calibration).steer_options()
        requests, source = fixed_requests(bundle, args.candidates)
        print(f"  decoding candidates on {len(requests)} fixed requests ({source}) ...", flush=True)
        bundles = {(str(bundle.lm.dtype).removeprefix("torch."), bundle.lm.merged): bundle}
        for dtype, merge in {d for _, d in DECODING_CANDIDATES.values()} - set(bundles):
            bundles[dtype, merge] = load_bundle(bundle.path, dtype, merge)
        results["decoding_candidates"] = {"requests": source, "rows": decoding_candidates(bundles, requests, options)}
        if "aggregation" in results:
            print(f"  aggregation of {min(10, len(requests))} fixed requests' plans ...", flush=True)
            results["aggregation"][source] = aggregation_vs_tslearn([r["plans"] for r in requests[:10]],
                                                                    args.no_tslearn)
    name = results["bundle_id"].split("@")[0] + (f"-{args.calibration}" if args.calibration else "")
    out = write(args.out or RESULTS / f"service-{name}.json", results, report_markdown(results))
    print(f"wrote {out} and {out.with_suffix('.md').name}")
    return 0


def report_markdown(r: dict) -> str:
    """The tables of a run as markdown: printed, and written next to the JSON (a section for each part
    the run measured)."""
    ms = lambda v: f"{v:.0f}"  # noqa: E731
    parts = [f"Bundle {r['bundle_id']} ({r['bundle_origin']}), {r['torch_threads']} torch threads "
             f"({', '.join(f'{k}={v}' for k, v in r.get('openmp_env', {}).items()) or 'OpenMP defaults'}), "
             f"{r['cpu_count']} CPU cores, choice calibration {r.get('choice_calibration', 'of the bundle')}, "
             f"{r['time']}, load average {r['load_average_at_start']:.2f} at the start."]
    if "cold_start_s" in r:
        parts.append(f"Cold start (`forewarn serve` to /readyz 200): {r['cold_start_s']:.1f} s.")
    if "baseline_paper_style_ms" in r:
        rows = [{"pipeline": label, **{s: ms(r[key][s]["median"]) for s in STAGES[1:]}}
                for label, key in (("paper-style sequential baseline (plain greedy)", "baseline_paper_style_ms"),
                                   ("FOREWARN service pipeline", "service_pipeline_inprocess_ms"))]
        parts += ["## Latency by stage, in process, same bundle, alternating runs (median ms)", table(rows),
                  "Speed-up vs the sequential baseline: "
                  + ", ".join(f"{k} {v:.2f}x" for k, v in r["speedup_vs_baseline"].items()) + "."]
    if "transports" in r:
        runs = list(r["transports"].items())
        if "under_load" in r:
            runs.append((f"http-msgpack, beside a process busy on {r['under_load']['load_threads']} threads",
                         r["under_load"]))
        rows = [{"transport": name, "e2e median": ms(t["end_to_end_ms"]["median"]),
                 "e2e p95": ms(t["end_to_end_ms"]["p95"]), **{s: ms(t["server_ms"][s]["median"]) for s in STAGES[:-1]}}
                for name, t in runs]
        parts += ["## End to end over each transport (ms; server stages are medians)", table(rows)]
        if "under_load" in r:
            quiet = r["transports"]["http-msgpack"]["end_to_end_ms"]["median"]
            parts.append(f"Under the competing load the msgpack p50 is "
                         f"{r['under_load']['end_to_end_ms']['median'] / quiet:.2f}x its value without it.")
    if "throughput" in r:
        rows = [{"clients": t["concurrency"], "req/s": f"{t['throughput_per_s']:.2f}",
                 "latency median": ms(t["latency_ms"]["median"]), "latency p95": ms(t["latency_ms"]["p95"]),
                 "mean batch": f"{t['mean_batch_size']:.2f}"} for t in r["throughput"]]
        parts += ["## Throughput", table(rows)]
    if "decoding_candidates" in r:
        dc = r["decoding_candidates"]
        n = next(iter(dc["rows"].values()))["requests"]
        rows = [{"decoding": name, **{s: ms(row["stage_ms"][s]["median"]) for s in STAGES[1:]},
                 "identical narrations": f"{row['identical_narrations']}/{n} ({row['identical_narration_count']}/"
                                         f"{row['narrations_compared']} texts)",
                 "same outcome": f"{row['same_category_count']}/{row['narrations_compared']}",
                 "identical choices": f"{row['identical_choices']}/{n}"} for name, row in dc["rows"].items()]
        parts += [f"## LM decoding candidates, in process, {n} fixed requests ({dc['requests']})",
                  "Median ms by stage; identical = the narrations (all K of a request) and the choice of the "
                  "first row, request by request; same outcome = narrations naming the first row's outcome "
                  "category (the matcher of narration GT accuracy).", table(rows)]
        changed = [c for row in dc["rows"].values() for c in row["changed"]]
        if changed:
            parts += ["Changed narrations (first row's, then the candidate's):",
                      "\n".join(f"- {a!r} -> {b!r}" for a, b in changed[:10])]
    if "aggregation" in r:
        rows = [{"plans": name, "sets": a["plan_sets"], "ours": f"{a['ours_ms']:.1f}",
                 **({"tslearn": f"{a['tslearn_ms']:.0f}", "speed-up": f"{a['speedup']:.0f}x",
                     "ARI mean (min)": f"{a['ari_mean']:.3f} ({a['ari_min']:.3f})"} if "tslearn_ms" in a else
                    {"tslearn": "-", "speed-up": "-", "ARI mean (min)": "-"})} for name, a in r["aggregation"].items()]
        parts += ["## Aggregation of N=100 into K=6 (median ms per plan set; tslearn on the same standardised plans)",
                  table(rows)]
    return document(f"/steer N={r['n']} -> K={r['k']}", *parts)

if __name__ == "__main__":
    raise SystemExit(main())
