"""Train a verifier whose answer the task decides: the cross-encoder (models/verifiers/cross_encoder.py).

    forewarn train-task-verifier --out runs/cross_encoder --steps 1500 --minutes 75 --judge-from 700

Each step mixes two kinds of corpus items. Contrast groups (training.corpus.items.contrast_groups):
two tasks about one object and two goal-reaching behaviours, each fulfilling one task and violating
the other, so only the task tells them apart; with `--objective pairwise` every group also adds four
ranking terms (under each task its behaviour above the other; each behaviour above itself under the
task it violates). Judge items (clumsy failures, constraint violations) keep p_success calibrated
for the failure monitor; `--judge-from` holds them back until the contrast is learnt. A verifier
trained on judge items alone learns that clumsy failures fail and little else: the contrast groups
are the signal that depends on the task.

`--requirement-items` adds, per step, items of tasks with two requirements (training.corpus.items.
requirement_items: a behaviour that breaks either one fails, and one that fulfils A and breaks B is
right under A alone). `--init DIR` fine-tunes a trained cross-encoder (a bundle's verifier_cross_encoder)
instead of a fresh head. `--context-items` adds, per step, steps of things moved in short plans judged
after the episode's earlier steps (training.context_corpus), and validation then scores them too:

    forewarn train-task-verifier --out runs/req/ce_ft --init bundles/fork/verifier_cross_encoder \
        --steps 500 --minutes 30 --lr 2e-5 --requirement-items 12 --val-requirements --focus cup fork --focus-rate 0.5

Validation every --val-every steps: flip accuracy on contrast groups with seen and with unseen corpus
phrasings, judge accuracy, and the flip rate on the `dev` sensitivity pairs; the best by their mean is
kept in OUT/verifier (with `--val-requirements`, the best by the mean of the dev requirement items'
accuracy, their violations below the threshold and the dev sensitivity flip rate) and, at the end,
calibrated on training phrasings. A run with `--focus` is also scored on contrast groups and judge
items about its focus things in unseen phrasings, so that what it spends itself on decides too.
Checkpoints (safetensors, the trainable tensors only) go to OUT/checkpoint every few minutes and on
Ctrl-C or SIGTERM (which then end the run as its budget would); rerunning the same command resumes."""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from pathlib import Path

import torch
import torch.nn.functional as F
from tqdm import tqdm

from models.backbone import PRECISIONS, bf16_steps
from models.verifiers.cross_encoder import CONTEXT_MAX_LENGTH, with_history
from training.checkpoint import Trainable, load_checkpoint, save_checkpoint, stop_on_sigterm
from training.context_corpus import context_items
from training.corpus.items import JudgeItem, contrast_groups, judge_items, requirement_items
from training.requirements_eval import evaluate as requirements_eval
from training.requirements_eval import load_items, sim_candidates
from training.sensitivity import evaluate as sensitivity
from training.sensitivity import load_pairs

OBJECTIVES = ("bce", "pairwise")


class CrossEncoderRecipe:
    def __init__(self, device: str, bf16: bool = False, init: Path | None = None, head_scale: float | None = None):
        """`init`: a trained cross-encoder directory to fine-tune (its head too), else a fresh head;
        `head_scale`: the head's learning rate over the encoder's (default: 10 for a fresh head, 1 with init)."""
        from models.verifiers.cross_encoder import CrossEncoder

        if init is None:
            self.model = CrossEncoder.create(device=device)
        else:
            self.model = CrossEncoder.load(init, device)
            self.model.encoder.embeddings.requires_grad_(False)  # frozen and unsaved, as create() has them
        self.verifier = self.model
        self.device_type, self.bf16 = torch.device(device).type, bf16
        # a fresh head learns 10x faster than the pretrained layers; a trained one as fast
        head_scale = head_scale if head_scale is not None else 10.0 if init is None else 1.0
        self.param_groups = [{"params": [p for p in self.model.encoder.parameters() if p.requires_grad], "scale": 1.0},
                             {"params": [p for m in (self.model.head, self.model.match_task,
                                                     self.model.match_narration, self.model.match_weight)
                                         for p in m.parameters()], "scale": head_scale}]

    def forward(self, tasks, narrations, ok) -> tuple[torch.Tensor, torch.Tensor]:
        # mixed precision for training steps only: validation and serving score in the model's dtype
        with torch.autocast(self.device_type, dtype=torch.bfloat16, enabled=self.bf16):
            return self.model.logits(tasks, narrations).float(), torch.zeros(())

    def save(self, directory: Path, extra: dict) -> None:
        self.model.save(directory, extra)

    @staticmethod
    def fold_cut(directory: Path, cut: float, calibration: dict, device: str) -> None:
        from models.verifiers.cross_encoder import CONFIG_FILE, CrossEncoder

        model = CrossEncoder.load(directory, device)
        with torch.no_grad():
            model.head[-1].bias -= cut
        extra = {k: v for k, v in json.loads((directory / CONFIG_FILE).read_text()).items() if k == "trained"}
        model.save(directory, {**extra, "calibration": calibration})

    @staticmethod
    def load(directory: Path, device: str):
        from models.verifiers.cross_encoder import CrossEncoder

        return CrossEncoder.load(directory, device)


RECIPES = {"cross_encoder": CrossEncoderRecipe}  # verifier kind -> how to train it


def _group_rows(groups):
    tasks = [t for g in groups for t in (g.task_a, g.task_a, g.task_b, g.task_b)]
    narrs = [n for g in groups for n in (g.first, g.second, g.first, g.second)]
    return tasks, narrs, [True, False, False, True] * len(groups)


def step_loss(recipe, groups, judges, objective: str, in_context=()) -> tuple[torch.Tensor, torch.Tensor]:
    """(contrast loss, judge loss): BCE over every row, the ranking terms of each contrast group, and
    the recipe's own term, if any. Steps read with their history (`in_context`, judge items as well) go
    through a forward pass of their own: padded with the short rows, they would triple its cost."""
    tasks, narrs, ok = _group_rows(groups)
    tasks, narrs, ok = (tasks + [j.task for j in judges], narrs + [j.narration for j in judges],
                        ok + [j.ok for j in judges])
    logits, extra = recipe.forward(tasks, narrs, ok)
    bce = F.binary_cross_entropy_with_logits(logits, torch.tensor(ok, dtype=torch.float, device=logits.device),
                                             reduction="none")
    n = 4 * len(groups)
    contrast = bce[:n].mean() + extra if groups else extra
    if groups and objective == "pairwise":
        s = logits[:n].view(-1, 4)  # a·first, a·second, b·first, b·second
        margins = torch.stack([s[:, 0] - s[:, 1], s[:, 3] - s[:, 2], s[:, 0] - s[:, 2], s[:, 3] - s[:, 1]], 1)
        contrast = contrast + F.softplus(-margins).mean()
    judge = bce[n:].mean() if judges else torch.zeros((), device=logits.device)
    if in_context:
        long, _ = recipe.forward([j.task for j in in_context], [j.narration for j in in_context], None)
        ok = torch.tensor([j.ok for j in in_context], dtype=torch.float, device=long.device)
        part = len(in_context) / (len(in_context) + len(judges))  # each judged row counts the same
        judge = (1 - part) * judge + part * F.binary_cross_entropy_with_logits(long, ok)
    return contrast, judge


@torch.inference_mode()
def validate(verifier, val: dict) -> dict:
    out = {}
    focused = "contrast_focus" in val  # a run that spends itself on some things is also selected on them
    for split in ("seen", "unseen", "focus") if focused else ("seen", "unseen"):
        groups = val[f"contrast_{split}"]
        p = verifier.judge_many([(t, [g.first, g.second]) for g in groups for t in (g.task_a, g.task_b)])
        flips = [float(a[0] > a[1] and b[1] > b[0]) for a, b in zip(p[::2], p[1::2], strict=True)]
        out[f"contrast_{split}"] = round(sum(flips) / len(flips), 4)
        items = val[f"judge_{split}"]
        p = verifier.judge_many([(j.task, [j.narration]) for j in items])
        out[f"judge_{split}"] = round(sum((float(x[0]) >= 0.5) == j.ok for x, j in zip(p, items, strict=True))
                                      / len(items), 4)
    out["sensitivity_dev"] = sensitivity(verifier, val["dev_pairs"])["flip_rate"]
    parts = [out["contrast_unseen"], out["judge_unseen"], out["sensitivity_dev"]]
    if val.get("requirements_dev"):  # the dev requirement items (training/requirements_eval.py) decide, with the
        # dev sensitivity pairs: what the verifier is fine-tuned for, on the simulator's words
        r = requirements_eval(verifier, val["requirements_dev"], val["requirement_texts"], combinations=4)
        out["requirements_dev"], out["violations_dev"] = r["accuracy"], r["violations_rejected"]
        parts = [out["requirements_dev"], out["violations_dev"], out["sensitivity_dev"]]
    if focused:
        parts += [out["contrast_focus"], out["judge_focus"]]
    if val.get("context_unseen"):  # steps in their episode, in unseen phrasings
        items = val["context_unseen"]
        p = verifier.judge_many([(c.task, [c.narration]) for c in items], [c.history for c in items])
        out["context_unseen"] = round(sum((float(x[0]) >= 0.5) == c.ok for x, c in zip(p, items, strict=True))
                                      / len(items), 4)
        parts.append(out["context_unseen"])
    out["score"] = round(sum(parts) / len(parts), 4)
    return out


@torch.inference_mode()
def calibrate(recipe, directory: Path, seed: int, device: str, n: int = 600, requirements: bool = False,
              context: bool = False) -> dict:
    """The failure monitor's threshold, chosen on training phrasings only (fresh judge items and
    contrast groups of the `seen` split, with `requirements` items of two requirements, with `context`
    steps after their episode's earlier ones): the log-odds cut with the best balanced accuracy, folded
    into the verifier, so that p_success >= 0.5 (the service's default threshold) is that cut."""
    verifier = recipe.load(directory, device)
    items = [(j.task, j.narration, j.ok, ()) for j in judge_items("seen", n, f"calibrate-{seed}")]
    if requirements:
        items += [(j.task, j.narration, j.ok, ()) for j in requirement_items("seen", n // 2, f"calibrate-{seed}")]
    items += [(t, x, o, ()) for g in contrast_groups("seen", n // 4, f"calibrate-{seed}")
              for t, x, o in zip(*_group_rows([g]), strict=True)]
    if context:
        items += [(c.task, c.narration, c.ok, c.history) for c in context_items("seen", n // 2, f"calibrate-{seed}")]
    p = torch.cat(verifier.judge_many([(t, [x]) for t, x, _, _ in items], [h for *_, h in items]))
    p = p.clamp(1e-6, 1 - 1e-6)
    logits, ok = p.logit(), torch.tensor([o for _, _, o, _ in items])
    best = (-1.0, 0.0)
    for cut in torch.linspace(-6, 6, 241).tolist():
        accept = logits >= cut
        balanced = ((accept & ok).sum() / ok.sum() + (~accept & ~ok).sum() / (~ok).sum()).item() / 2
        best = max(best, (balanced, cut))
    calibration = {"items": len(items), "split": "seen (training phrasings)", "logit_cut": round(best[1], 3),
                   "balanced_accuracy": round(best[0], 4)}
    recipe.fold_cut(directory, best[1], calibration, device)
    return calibration


def train(out: Path, kind: str = "cross_encoder", steps: int = 3000, minutes: float = 60.0, lr: float = 1e-4,
          groups_per_step: int = 4, judge_per_step: int = 4, judge_from: int = 0, objective: str = "pairwise",
          val_every: int = 100, n_val: int = 96, checkpoint_minutes: float = 5.0, seed: int = 0,
          device: str = "cpu", focus: tuple[str, ...] = (), focus_rate: float = 0.0,
          precision: str = "auto", init: Path | None = None, requirement_per_step: int = 0,
          val_requirements: bool = False, head_scale: float | None = None, context_per_step: int = 0) -> dict:
    if objective not in OBJECTIVES:
        raise ValueError(f"objective: {objective!r} is not one of {OBJECTIVES}")
    precision = "bf16" if bf16_steps(precision, device) else "fp32"  # bf16: a step 1.9x faster on one AMX core
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(seed)
    recipe = RECIPES[kind](device, bf16=precision == "bf16", init=init, head_scale=head_scale)
    if context_per_step:  # a step read with its history is longer than one read alone
        recipe.model.max_length = max(recipe.model.max_length, CONTEXT_MAX_LENGTH)
        recipe.model.reads_history = True
    trainable = Trainable(recipe.model)
    optimizer = torch.optim.AdamW(recipe.param_groups, lr=lr, weight_decay=0.01)
    settings = {"kind": kind, "steps": steps, "lr": lr, "groups_per_step": groups_per_step,
                "judge_per_step": judge_per_step, "judge_from": judge_from, "objective": objective, "seed": seed,
                "focus": list(focus), "focus_rate": focus_rate, "precision": precision}
    if init is not None or requirement_per_step or val_requirements:  # (older runs' settings stay as they were)
        settings |= {"init": str(init) if init else None, "requirement_per_step": requirement_per_step,
                     "val_requirements": val_requirements, "head_scale": head_scale}
    if context_per_step:
        settings["context_per_step"] = context_per_step
    state = {"step": 0, "best": {"score": -1.0, "step": 0}, "history": [], "train_seconds": 0.0,
             "settings": settings}
    ckpt = out / "checkpoint"
    if (ckpt / "state.json").is_file():
        state = load_checkpoint(ckpt, trainable, optimizer)
        if state["settings"] != settings:
            raise ValueError(f"{ckpt}: a checkpoint of other settings ({state['settings']}); use another --out")
        print(f"resuming from step {state['step']}")
    val = {"dev_pairs": load_pairs("dev")}
    if val_requirements:
        val["requirements_dev"] = load_items("dev")
        val["requirement_texts"] = {obj: sim_candidates(obj) for obj in {i.object for i in val["requirements_dev"]}}
    for split in ("seen", "unseen"):
        val[f"contrast_{split}"] = list(contrast_groups(split, n_val, seed + 1000))
        val[f"judge_{split}"] = list(judge_items(split, n_val, seed + 1000))
    if focus and focus_rate:  # unseen phrasings about the focus things only
        val["contrast_focus"] = list(contrast_groups("unseen", n_val, seed + 1000, focus, 1.0))
        val["judge_focus"] = list(judge_items("unseen", n_val, seed + 1000, focus, 1.0))
    if context_per_step:
        val["context_unseen"] = list(context_items("unseen", 2 * n_val, seed + 1000))
    # the data stream continues where a resumed run stopped, without replaying its items
    rng_tag = f"{seed}-{state['step']}"
    groups = contrast_groups("train", 1 << 30, rng_tag, focus, focus_rate)
    judges = judge_items("train", 1 << 30, rng_tag, focus, focus_rate)
    requirements = requirement_items("train", 1 << 30, rng_tag, focus, focus_rate)
    in_context = (JudgeItem(with_history(c.task, c.history), c.narration, c.ok, c.split, "context")
                  for c in context_items("train", 1 << 30, rng_tag))

    stop_on_sigterm()
    bar = tqdm(total=steps, initial=state["step"], desc=kind, unit="step", dynamic_ncols=True)
    if init is not None and state["step"] == 0 and not state["history"]:  # where fine-tuning starts from
        recipe.model.eval()
        v = validate(recipe.verifier, val)
        state["history"].append({"step": 0, **v, "seconds": 0.0})
        state["best"] = {"score": v["score"], "step": 0, **v}
        recipe.save(out / "verifier", {"trained": {"step": 0, **settings, "validation": v}})
        bar.write(f"step 0 (--init): {v}")
    budget_end = time.time() + minutes * 60 - state["train_seconds"]
    last_ckpt, t_start = time.time(), time.time() - state["train_seconds"]
    recipe.model.train()
    try:
        while state["step"] < steps and time.time() < budget_end:
            step = state["step"]
            for g in optimizer.param_groups:  # warm-up over 50 steps, then linear decay to 10%
                g["lr"] = g["scale"] * lr * min(1.0, (step + 1) / 50) * (1 - 0.9 * step / steps)
            with_judge = judge_per_step and step >= judge_from
            judged = list(itertools.islice(judges, judge_per_step)) if with_judge else []
            judged += list(itertools.islice(requirements, requirement_per_step))
            lg, lj = step_loss(recipe, list(itertools.islice(groups, groups_per_step)), judged, objective,
                               list(itertools.islice(in_context, context_per_step)))
            optimizer.zero_grad(set_to_none=True)
            (lg + lj).backward()
            torch.nn.utils.clip_grad_norm_([p for g in recipe.param_groups for p in g["params"]], 1.0)
            optimizer.step()
            state["step"] = step = step + 1
            state["train_seconds"] = time.time() - t_start
            bar.update(1)
            bar.set_postfix(contrast=f"{lg.item():.3f}", judge=f"{lj.item():.3f}")
            if step % 20 == 0:
                state["history"].append({"step": step, "contrast_loss": round(lg.item(), 4),
                                         "judge_loss": round(lj.item(), 4)})
            if step % val_every == 0 or step == steps:
                recipe.model.eval()
                v = validate(recipe.verifier, val)
                recipe.model.train()
                state["history"].append({"step": step, **v, "seconds": round(state["train_seconds"], 1)})
                if v["score"] > state["best"]["score"]:
                    state["best"] = {"score": v["score"], "step": step, **v}
                    recipe.save(out / "verifier", {"trained": {"step": step, **settings, "validation": v}})
                bar.write(f"step {step}: {v}; best {state['best']['score']:.3f} @ {state['best']['step']}")
            if time.time() - last_ckpt > checkpoint_minutes * 60:
                save_checkpoint(ckpt, trainable, optimizer, state)
                last_ckpt = time.time()
    except KeyboardInterrupt:
        bar.write("interrupted: saving a checkpoint")
    bar.close()
    save_checkpoint(ckpt, trainable, optimizer, state)
    if (out / "verifier").is_dir() and "calibration" not in state:
        recipe.model.eval()
        state["calibration"] = calibrate(recipe, out / "verifier", seed, device, requirements=requirement_per_step > 0,
                                         context=context_per_step > 0)
    report = {**state, "train_seconds": round(state["train_seconds"], 1)}
    (out / "report.json").write_text(json.dumps(report, indent=2))
    return report


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--kind", choices=sorted(RECIPES), default="cross_encoder")
    p.add_argument("--out", type=Path, required=True, help="output directory (rerun to resume)")
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--minutes", type=float, default=60.0, help="training time budget (resumed runs count on)")
    p.add_argument("--lr", type=float, default=1e-4, help="the pretrained weights'; the fresh head's is 10x")
    p.add_argument("--groups", type=int, default=4, help="contrast groups (4 items each) per step")
    p.add_argument("--judge-items", type=int, default=4, help="judge items per step")
    p.add_argument("--judge-from", type=int, default=0,
                   help="step from which judge items join (before it: contrast groups only, the signal that "
                        "needs the task, which judge items' clumsy failures would otherwise drown)")
    p.add_argument("--requirement-items", type=int, default=0,
                   help="items per step from tasks of two requirements (training.corpus.items.requirement_items)")
    p.add_argument("--context-items", type=int, default=0,
                   help="items per step of a step judged after the episode's earlier steps (training.context_corpus)")
    p.add_argument("--init", type=Path, help="fine-tune this trained cross-encoder directory (e.g. a bundle's "
                   "verifier_cross_encoder) instead of a fresh head")
    p.add_argument("--head-lr-scale", type=float, help="the head's learning rate over --lr (default: 10 for a "
                   "fresh head, 1 with --init)")
    p.add_argument("--val-requirements", action="store_true",
                   help="validation also scores the dev requirement items (forewarn eval requirements --split dev)")
    p.add_argument("--objective", choices=OBJECTIVES, default="pairwise")
    p.add_argument("--focus", nargs="*", default=[], help="corpus things to draw more often (e.g. cup fork)")
    p.add_argument("--focus-rate", type=float, default=0.0,
                   help="how often a contrast group or judge item is about --focus")
    p.add_argument("--val-every", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (the machine is shared)")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--precision", choices=PRECISIONS, default="auto",
                   help="training steps in bf16 autocast (auto: where bf16 matrix products are fast)")


def run(args: argparse.Namespace) -> int:
    torch.set_num_threads(args.threads)
    report = train(args.out, args.kind, args.steps, args.minutes, args.lr, args.groups, args.judge_items,
                   args.judge_from, args.objective, args.val_every, seed=args.seed, device=args.device,
                   focus=tuple(args.focus), focus_rate=args.focus_rate, precision=args.precision, init=args.init,
                   requirement_per_step=args.requirement_items, val_requirements=args.val_requirements,
                   head_scale=args.head_lr_scale, context_per_step=args.context_items)
    print(f"{report['step']} steps; best {report['best']}; calibration {report.get('calibration')}; "
          f"wrote {args.out}/verifier (bundle it: forewarn bundle set-verifier --verifier {args.out}/verifier)")
    return 0


if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="python -m training.train_task_verifier",
                                     description=__doc__.splitlines()[0])
    add_arguments(parser)
    sys.exit(run(parser.parse_args()))
