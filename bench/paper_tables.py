"""The paper's steering and failure-monitor tables, measured in the simulator with a trained bundle.

Steering: per task and spec (training and novel descriptions), closed-loop success of the base policy,
FOREWARN (a real `forewarn serve` of the bundle, over HTTP), Classifier-Dyn-Latent and the oracle.
Failure monitor: on the bundle's held-out test episodes, narrate the imagined latents of each recorded
plan, judge it under each description, and compare with the spec's ground truth (accuracy, TPR, TNR).
Writes bench/results/paper_tables_<task>.{json,md}.

    python -m bench.paper_tables --task cup --bundle bundles/cup --classifier runs/cup/classifier --trials 20
"""

from __future__ import annotations

import argparse
import os
import statistics
from dataclasses import replace
from pathlib import Path

from bench.harness import ServerProcess, load_bundle
from bench.results import REQUIRED, RESULTS, add_arguments, document, table, write
from models.options import DEFAULT_K, DEFAULT_OPTIONS


def steering(task: str, specs, choosers: dict[str, str], trials: int, service_trials: int, seed: int,
             deadline_ms: float) -> list[dict]:
    from sim.closed_loop import ServiceChooser, evaluate, make_chooser

    rows = []
    for spec in specs:
        for label, steer in choosers.items():
            is_service = steer.startswith("http")
            chooser = (ServiceChooser(steer, deadline_ms=deadline_ms, timeout_s=deadline_ms / 1000 + 10) if is_service
                       else make_chooser(steer))
            try:
                r = evaluate(task, spec, chooser, trials=service_trials if is_service else trials, seed=seed)
            finally:
                chooser.close()
            rows.append({"spec": spec.name, "split": spec.split, "method": label, "trials": r["trials"],
                         "successes": r["successes"], "success_rate": r["success_rate"], "ci95": r["ci95"],
                         "seconds": r["seconds"]})
            timings = [p["timings_ms"] for rec in r["records"] for p in rec["phases"] if p.get("timings_ms")]
            if timings:  # the service's own stage times of every decision in the closed loop
                rows[-1]["decisions"] = len(timings)
                rows[-1]["timings_ms_median"] = {k: statistics.median(t[k] for t in timings) for k in timings[0]}
            print(f"{spec.name:18} {label:26} {r['successes']:3d}/{r['trials']} = {r['success_rate']:.2f} "
                  f"[{r['ci95'][0]:.2f}, {r['ci95'][1]:.2f}]", flush=True)
    return rows


def _monitor_scores(pred: list[int], labels: list[int]) -> dict:
    tp = sum(1 for a, b in zip(pred, labels, strict=True) if a == b == 1)
    tn = sum(1 for a, b in zip(pred, labels, strict=True) if a == b == 0)
    pos, neg = sum(labels), len(labels) - sum(labels)
    return {"accuracy": (tp + tn) / len(labels), "tpr": tp / pos if pos else None, "tnr": tn / neg if neg else None}


def so_far(p_success: list[float], episodes: list[str]):
    """A window's verdict on the behaviour so far, as its label is: the lowest p_success among its
    episode's windows up to it (every phase must fulfil the task; a place narration does not say how
    the fork was picked). Windows of one episode come in segment order."""
    import torch

    out, low = [], {}
    for p, name in zip(p_success, episodes, strict=True):
        low[name] = min(low.get(name, 1.0), p)
        out.append(low[name])
    return torch.tensor(out)


def failure_monitor(data: Path, bundle_dir: Path, specs, threshold: float) -> list[dict]:
    """Per spec: the monitor on the narrator's narrations of imagined latents (what the service sees),
    and the verifier alone on the windows' ground-truth narrations (what it would say with a perfect
    narrator), so that a miss can be put on the narrator or on the verifier."""
    import torch

    from models.steering import readout_p_success
    from sim.classifier_baseline import success_labels
    from training.data import load_episodes
    from training.vqa import held_out_narrated

    bundle = load_bundle(bundle_dir)  # as `forewarn serve` loads it
    test, narrations = held_out_narrated(bundle, data)
    options = replace(DEFAULT_OPTIONS, abstain_threshold=threshold)
    readout = bool(bundle.narrator.outcome_narrations(options.narration_tokens))
    episodes = {e.name: e for e in load_episodes(data, list(bundle.world_model.cfg.cameras))}
    rows = []
    for spec in specs:
        labels, seen = [], {}
        for name in test.episodes:  # windows of one episode come in segment order
            idx = seen.get(name, 0)
            labels.append(success_labels([episodes[name]], spec)[idx])
            seen[name] = idx + 1
        p_success = {source: torch.cat([bundle.verifier.judge(spec.description, texts[i:i + 8])
                                        for i in range(0, len(texts), 8)])
                     for source, texts in (("narrated", narrations), ("ground_truth", test.narrations))}
        if readout:
            p_success["readout"] = readout_p_success(bundle, spec.description, test.latents, options)
        scores = {source: _monitor_scores((so_far(p.tolist(), test.episodes) >= threshold).long().tolist(), labels)
                  for source, p in p_success.items()}
        rows.append({"spec": spec.name, "split": spec.split, "windows": len(labels), "positives": sum(labels),
                     **scores["narrated"], "ground_truth_narrations": scores["ground_truth"]})
        if readout:
            rows[-1]["readout"] = scores["readout"]
        print(f"monitor {spec.name:18} " + "; ".join(f"{source} acc {s['accuracy']:.2f} TPR {s['tpr']} TNR {s['tnr']}"
                                                     for source, s in scores.items()), flush=True)
    return rows


def markdown(task: str, steer_rows: list[dict], monitor_rows: list[dict], meta: dict) -> str:
    steering = {}  # method -> its row: a cell per spec
    for r in steer_rows:
        lo, hi = r["ci95"]
        steering.setdefault(r["method"], {"method": r["method"]})[f"{r['spec']} ({r['split']})"] = (
            f"{r['success_rate']:.2f} ({r['successes']}/{r['trials']}; {lo:.2f}-{hi:.2f})")
    timings = [f"{r['method']} on {r['spec']}: median of {r['decisions']} decisions, ms: "
               + ", ".join(f"{k} {v:.0f}" for k, v in r["timings_ms_median"].items())
               for r in steer_rows if "timings_ms_median" in r]
    f = lambda v: "n/a" if v is None else f"{v:.2f}"  # noqa: E731
    monitor = []
    for r in monitor_rows:
        g, o = r.get("ground_truth_narrations") or {}, r.get("readout")
        monitor.append({"spec": f"{r['spec']} ({r['split']})", "windows": r["windows"], "positives": r["positives"],
                        "accuracy": f(r["accuracy"]), "TPR": f(r["tpr"]), "TNR": f(r["tnr"]),
                        **({"readout: accuracy": f(o["accuracy"]), "readout: TPR": f(o["tpr"]),
                            "readout: TNR": f(o["tnr"])} if o else {}),
                        "verifier alone: accuracy": f(g.get("accuracy")), "verifier alone: TPR": f(g.get("tpr")),
                        "verifier alone: TNR": f(g.get("tnr"))})
    bundle = f" with {meta['bundle_id']}" if meta.get("bundle_id") else ""
    title = (f"{task}: steering success{bundle} (trials per cell as given, seed {meta['seed']}, "
             f"N={meta['samples']} plans -> K={DEFAULT_K}"
             f"{'' if meta.get('weigh_outcomes', True) else '; FOREWARN chooses by the narrations alone'})")
    return document(title, table(list(steering.values())) if steering else "", *timings,
                    "# failure monitor (held-out test episodes; the narrator's narrations of imagined latents; "
                    "where the narrator has a readout, the readout's class posterior over the classes' verdicts, "
                    "as a steer decision reads it; and the verifier alone on the windows' ground-truth narrations)",
                    table(monitor) if monitor else "")


def served_steering(args: argparse.Namespace, specs) -> list[dict]:
    """The steering table, FOREWARN answered by a real `forewarn serve` of the bundle."""
    service = ServerProcess(args.bundle, server_id="paper-tables",
                            settings={"max_plans": 256, "torch_threads": args.torch_threads,
                                      "weigh_outcomes": not args.no_weigh_outcomes}).start()
    try:
        service.wait_ready(300)
        choosers = {"base policy": "base", "FOREWARN": service.url}
        if args.classifier:
            choosers["Classifier-Dyn-Latent"] = f"classifier:{args.classifier}"
        choosers["oracle"] = "oracle"
        return steering(args.task, specs, choosers, args.trials, args.service_trials or args.trials, args.seed,
                        args.deadline_ms)
    finally:
        service.stop()


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="cup")
    add_arguments(p, bundle=REQUIRED)
    p.add_argument("--data", type=Path, help="dataset for the failure monitor (default data/<task>.hdf5)")
    p.add_argument("--classifier", type=Path, help="Classifier-Dyn-Latent directory (sim train-classifier)")
    add_arguments(p, trials=20)
    p.add_argument("--service-trials", type=int, help="trials for FOREWARN, whose steps are slow on a CPU "
                   "(default: --trials)")
    add_arguments(p, seed=0)
    p.add_argument("--threshold", type=float, default=0.5, help="judge p_success >= this is 'acceptable'")
    p.add_argument("--skip-monitor", action="store_true")
    p.add_argument("--skip-steering", action="store_true", help="the failure monitor only")
    # one by default: on a shared 2-core machine a second thread spins against other work (10x slower)
    p.add_argument("--torch-threads", type=int, default=1, help="the served bundle's torch threads")
    p.add_argument("--deadline-ms", type=float, default=60_000, help="per steer request (60 s at most)")
    p.add_argument("--no-weigh-outcomes", action="store_true",
                   help="choose by each mode's own narration only (the ablation of weigh_outcomes)")
    p.add_argument("--results", help="file stem under bench/results (default paper_tables_TASK)")
    args = p.parse_args()

    from models.bundle import Bundle
    from sim.spec import shipped_specs

    specs = sorted(shipped_specs(args.task), key=lambda s: s.split != "training")
    steer_rows = [] if args.skip_steering else served_steering(args, specs)
    monitor_rows = [] if args.skip_monitor else failure_monitor(args.data or Path(f"data/{args.task}.hdf5"),
                                                               args.bundle, specs, args.threshold)
    manifest = Bundle.read_manifest(args.bundle)
    meta = {"task": args.task, "bundle": str(args.bundle), "bundle_id": f"{manifest['name']}@{manifest['id']}",
            "trials": args.trials, "seed": args.seed, "samples": 100,
            "machine": f"{os.cpu_count()} CPU cores", "torch_threads": args.torch_threads,
            "weigh_outcomes": not args.no_weigh_outcomes}
    write(RESULTS / f"{args.results or f'paper_tables_{args.task}'}.json",
          {"meta": meta, "steering": steer_rows, "failure_monitor": monitor_rows},
          markdown(args.task, steer_rows, monitor_rows, meta), indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
