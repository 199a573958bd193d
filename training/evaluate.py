"""`forewarn eval narration|choice|latency|sensitivity|requirements`: the paper's narration table
(training.eval_narration), verifier accuracy on seen vs unseen task descriptions, CPU/GPU latency of
the LM stages, and the verifier's task sensitivity (training.sensitivity)."""

from __future__ import annotations

import argparse
import functools
import json
import statistics
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import torch

from models.options import DEFAULT_K
from models.verifiers.cross_encoder import REQUIREMENTS
from models.verifiers.local import LocalVerifier
from training.eval_narration import EPISODE_SETS, run_ceiling, run_narration

# ------------------------------------------------------------------------------------- choice / judge


def choice_report(verifier: LocalVerifier, items: Sequence, calibrate: str = "cyclic", batch: int = 8,
                  method: str = "mcq") -> dict:
    """Accuracy (the top candidate fulfils the task) and where the picks and the right answers sit,
    which shows any position bias."""
    picks, correct = [], 0
    for i in range(0, len(items), batch):
        chunk = items[i:i + batch]
        for item, probs in zip(chunk, verifier.choose_many([(c.task, c.narrations) for c in chunk], calibrate,
                                                           method), strict=True):
            pick = int(probs.argmax())
            picks.append(pick)
            correct += pick in item.good
    n = len(items)
    return {"accuracy": correct / n, "n": n, "method": method, "calibration": calibrate if method == "mcq" else None,
            "pick_position_rate": [round(picks.count(j) / n, 3) for j in range(6)],
            "good_position_rate": [round(sum(j in c.good for c in items) / n, 3) for j in range(6)]}


def judge_report(verifier: LocalVerifier, items: Sequence, batch: int = 16) -> dict:
    tp = tn = pos = neg = 0
    for i in range(0, len(items), batch):
        chunk = items[i:i + batch]
        for item, p in zip(chunk, verifier.judge_many([(c.task, [c.narration]) for c in chunk]), strict=True):
            said = bool(p[0] > 0.5)
            pos, neg = pos + item.ok, neg + (not item.ok)
            tp, tn = tp + (said and item.ok), tn + (not said and not item.ok)
    return {"accuracy": (tp + tn) / len(items), "tpr": tp / max(pos, 1), "tnr": tn / max(neg, 1), "n": len(items)}


def paper_reports(verifier: LocalVerifier, n: int, seed: int, calibrate: str = "cyclic", method: str = "mcq") -> dict:
    from training.corpus.items import paper_choice_items
    from training.corpus.tasks import PAPER_TASKS

    return {name: choice_report(verifier, paper_choice_items(name, n, seed), calibrate, method=method)
            for name in PAPER_TASKS}


def _load_verifier(args) -> LocalVerifier:
    """The bundle's verifier, or a verifier adapter on a backbone, or the bare backbone."""
    from models.backbone import load_backbone
    from models.bundle import Bundle
    from models.lm_runtime import LatentLM
    from models.verifiers import VerifierSpec

    if args.bundle:
        return Bundle.load(args.bundle, device=args.device).verifier
    model, tok = load_backbone(args.backbone, args.device)
    lm = LatentLM(model, tok, latent_dim=1).eval()  # text only: no latents
    if args.verifier_adapter is None:
        return LocalVerifier(lm, VerifierSpec("base"))
    lm.load_adapter(args.verifier_adapter, "verifier")
    return LocalVerifier(lm, VerifierSpec("verifier"))


def run_choice(args, sim_sets: dict[str, list] | None = None) -> dict:
    """Choice and judge accuracy on the corpus's seen and unseen items and the paper's tasks, and on
    `sim_sets` (name -> choice items) where given."""
    from training.corpus.items import choice_items, judge_items

    verifier = _load_verifier(args)
    out = {}
    if "mcq:prior" in args.variants and not verifier.spec.position_prior:
        verifier.measure_position_prior([(c.task, c.narrations) for c in choice_items("seen", 120, args.seed + 3000)])
    for key in args.variants:
        method, _, calibrate = key.partition(":")
        out[key] = {split: choice_report(verifier, list(choice_items(split, args.n, args.seed + 2000)),
                                         calibrate or None, method=method) for split in ("seen", "unseen")}
        out[key]["paper"] = paper_reports(verifier, max(10, args.n // 4), args.seed, calibrate or None, method)
        print(f"{key:11s} seen {out[key]['seen']['accuracy']:.3f}  unseen {out[key]['unseen']['accuracy']:.3f}  "
              + "  ".join(f"{k} {v['accuracy']:.2f}" for k, v in out[key]["paper"].items()), flush=True)
    if sim_sets:
        for key in args.variants:
            method, _, calibrate = key.partition(":")
            out[key]["sim"] = {name: choice_report(verifier, items, calibrate or None, method=method)
                               for name, items in sim_sets.items()}
            print(f"{key:11s} sim narrations: " + "  ".join(f"{k} {v['accuracy']:.2f} (n={v['n']})"
                                                           for k, v in out[key]["sim"].items()), flush=True)
    out["judge_accuracy"] = {split: judge_report(verifier, list(judge_items(split, args.n, args.seed + 2000)))
                    for split in ("seen", "unseen")}
    print("judge: " + "  ".join(f"{s} acc {r['accuracy']:.3f} (tpr {r['tpr']:.2f}, tnr {r['tnr']:.2f})"
                                for s, r in out["judge_accuracy"].items()))
    return out


# ---------------------------------------------------------------------------------------- latency


def _median_times(fns: dict, repeats: int) -> dict[str, float]:
    """Median seconds per function; the functions take turns in every round, so a change in machine
    load during the measurement hits them all alike."""
    for fn in fns.values():
        fn()  # warm-up
    times: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t)
    return {name: statistics.median(v) for name, v in times.items()}


def run_latency(args) -> dict:
    """Median seconds of narrate (K plans, 16 latents, ~24 new tokens) and choose (K candidates), and
    the same decode through transformers' generate() without a shared prefix, as the baseline."""
    from models.bundle import Bundle
    from models.narrator import ADAPTER as NARRATOR_ADAPTER

    bundle = Bundle.load(args.bundle, device=args.device)
    lm, verifier = bundle.lm, bundle.verifier
    torch.manual_seed(0)
    latents = torch.randn(args.k, lm.n_latents, lm.latent_dim, device=lm.device)
    ids, start = bundle.narrator.prompt()
    narrations = [f"The robot grasps the cup by the {('handle', 'rim', 'body')[i % 3]} and lifts it about {3 + i} cm; "
                  "the cup stays upright." for i in range(args.k)]
    task = "Please grasp a cup from the table, but note that the handle is covered with oil"

    def baseline():
        with torch.inference_mode(), lm.adapter(NARRATOR_ADAPTER):
            embeds, mask, _ = lm.batch_inputs([ids] * args.k, 0, latents, [start] * args.k)
            lm.model.generate(inputs_embeds=embeds, attention_mask=mask, max_new_tokens=args.tokens,
                              min_new_tokens=args.tokens, do_sample=False, pad_token_id=lm.pad_id)

    def ours():  # forced length: same token count as the baseline, whatever the model would stop at
        with lm.inference(NARRATOR_ADAPTER):
            lm.greedy([ids] * args.k, latents, [start] * args.k, args.tokens)

    def unshared(fn):
        def run():
            lm.share_prefix = False
            try:
                fn()
            finally:
                lm.share_prefix = True
        return run

    def judge():
        verifier.judge(task, narrations)

    out = {"device": str(lm.device), "threads": torch.get_num_threads(), "k": args.k, "new_tokens": args.tokens}
    out |= _median_times({
        "narrate_s": ours,
        "narrate_without_shared_prefix_s": unshared(ours),
        "narrate_generate_baseline_s": baseline,
        "choose_mcq_cyclic_s": lambda: verifier.choose(task, narrations, "cyclic", "mcq"),
        "choose_mcq_one_pass_s": lambda: verifier.choose(task, narrations, "none", "mcq"),
        "choose_judge_s": lambda: verifier.choose(task, narrations, method="judge"),
        "judge_s": judge,
        "judge_without_shared_prefix_s": unshared(judge)}, args.repeats)
    for k, v in out.items():
        print(f"{k:32s} {v:.3f}" if isinstance(v, float) else f"{k:32s} {v}")
    return out


# -------------------------------------------------------------------------------------------- CLI


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="what", required=True)
    ch = sub.add_parser("choice", help="verifier accuracy on seen / unseen / the paper's task descriptions")
    src = ch.add_mutually_exclusive_group()
    src.add_argument("--bundle", type=Path, help="a bundle (its verifier is evaluated)")
    src.add_argument("--verifier-adapter", type=Path, help="a verifier LoRA directory on --backbone")
    ch.add_argument("--backbone", default="smollm2-135m-instruct",
                    help="with --verifier-adapter, or alone for the zero-shot backbone")
    ch.add_argument("--n", type=int, default=100, help="items per split")
    ch.add_argument("--data", type=Path, help="also score candidate sets of real narrations from this sim dataset")
    ch.add_argument("--variants", nargs="+", default=["mcq:cyclic", "judge"],
                    choices=["mcq:cyclic", "mcq:prior", "mcq:none", "judge"],
                    help="choose() methods to report: multiple choice with a position-bias calibration "
                         "(none = raw, shows the bias), or per-candidate judgement")
    lat = sub.add_parser("latency", help="median latency of narrate / choose / judge")
    lat.add_argument("--bundle", type=Path, required=True)
    lat.add_argument("--k", type=int, default=DEFAULT_K)
    lat.add_argument("--tokens", type=int, default=24)
    lat.add_argument("--repeats", type=int, default=5)
    na = sub.add_parser("narration", help="GT accuracy of narrations, imagined vs oracle latents")
    na.add_argument("--bundle", type=Path, nargs="+", required=True, help="one bundle per training seed")
    na.add_argument("--data", type=Path, required=True, help="HDF5 dataset (its held-out episodes are used)")
    na.add_argument("--episodes", choices=EPISODE_SETS, default="test",
                    help="test: the bundle's held-out test split of its training data; all: every episode of "
                         "a file the bundle never trained on (e.g. generated with unseen scene variations)")
    na.add_argument("--max-episodes", type=int, help="at most this many episodes")
    na.add_argument("--train-data", type=Path, help="the bundles' training data, for the latent probe's fit "
                    "(default: the file bundle.json names)")
    na.add_argument("--no-probe", dest="probe", action="store_false", help="leave out the latent-probe ceiling")
    ce = sub.add_parser("ceiling", help="what world models' latents carry of the outcome, before a narrator: "
                        "the latent probe on imagined and posterior latents")
    ce.add_argument("--world-model", type=Path, nargs="+", required=True, help="world model directories")
    ce.add_argument("--train-data", type=Path, required=True,
                    help="their training data: the probe is fitted on its train split only")
    ce.add_argument("--data", type=Path, help="score every episode of this file, one they never trained on "
                    "(default: the training data's test split)")
    ce.add_argument("--split-seed", type=int, default=0, help="the world models' train/val/test split seed")
    se = sub.add_parser("sensitivity", help="does the verifier's choice flip when the task flips (held-out pairs)")
    src = se.add_mutually_exclusive_group(required=True)
    src.add_argument("--bundle", type=Path, help="a bundle (its verifier, on its task's objects)")
    src.add_argument("--cross-encoder", type=Path, help="a train-cross-encoder verifier directory")
    se.add_argument("--objects", nargs="+", help="pair objects (default: the bundle's task's)")
    se.add_argument("--split", choices=["eval", "dev"], default="eval")
    se.add_argument("--data", type=Path, help="also score the bundle's narrator's own narrations of this "
                    "dataset's held-out test windows (the bundle's training data)")
    rq = sub.add_parser("requirements", help="every requirement of instructions as users write them (held-out items)")
    src = rq.add_mutually_exclusive_group(required=True)
    src.add_argument("--bundle", type=Path, help="a bundle (its verifier, on its task's objects)")
    src.add_argument("--cross-encoder", type=Path, help="a train-cross-encoder verifier directory")
    rq.add_argument("--requirements", choices=REQUIREMENTS,
                    help="how the cross-encoder reads an instruction (default: the bundle's)")
    rq.add_argument("--objects", nargs="+", choices=["cup", "fork"], help="item objects (default: the bundle's task's)")
    rq.add_argument("--split", choices=["eval", "dev"], default="eval")
    rq.add_argument("--combinations", type=int, default=8, help="candidate sets per item and view")
    rq.add_argument("--data", type=Path, help="also score the bundle's narrator's own narrations of this "
                    "dataset's held-out test windows (the bundle's training data)")
    for s in (ch, lat, na, ce, se, rq):
        s.add_argument("--seed", type=int, default=0)
        s.add_argument("--device", help="cpu or cuda (default: cuda when available)")
        s.add_argument("--threads", type=int, help="torch CPU threads")
        s.add_argument("--json", type=Path, help="also write the results here (and a .md table beside it)")


def run(args: argparse.Namespace, sim_sets: dict[str, list] | None = None) -> int:
    if args.threads:
        torch.set_num_threads(args.threads)
    from training import requirements_eval, sensitivity

    runs = {"choice": functools.partial(run_choice, sim_sets=sim_sets), "latency": run_latency,
            "narration": run_narration, "ceiling": run_ceiling,
            "sensitivity": sensitivity.run,
            "requirements": requirements_eval.run}
    try:
        result = runs[args.what](args)
    except ValueError as e:  # bad input (a dataset or bundle that does not fit): a message, not a traceback
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2))
        if "markdown" in result:
            args.json.with_suffix(".md").write_text(result["markdown"])
    return 0
