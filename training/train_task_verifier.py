"""Train the cross-encoder verifier (models/cross_encoder.py) so that the task decides its answer.

    python -m training.train_cross_encoder --out runs/cross_encoder --steps 3000 --minutes 60

Each step mixes two kinds of corpus items. Contrast groups (training.verifier_corpus.contrast_groups):
two tasks about one object and two goal-reaching behaviours, each fulfilling one task and violating
the other, so only the task tells them apart; with `--objective pairwise` every group also adds four
ranking terms (under each task its behaviour above the other; each behaviour above itself under the
task it violates). Judge items (clumsy failures, constraint violations) keep p_success calibrated
for the failure monitor. A verifier trained on judge items alone learns that clumsy failures fail
and little else: the contrast groups are the signal that depends on the task.

Validation every --val-every steps: flip accuracy on contrast groups with seen and with unseen corpus
phrasings, judge accuracy, and the flip rate on the `dev` sensitivity pairs; the best by their mean is
kept in OUT/verifier. Checkpoints (safetensors) go to OUT/checkpoint every few minutes and on Ctrl-C;
rerunning the same command resumes."""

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

from models.verifiers.cross_encoder import CONFIG_FILE, CrossEncoder
from training.checkpoint import load_checkpoint, save_checkpoint
from training.sensitivity import evaluate as sensitivity
from training.sensitivity import load_pairs
from training.verifier_corpus import contrast_groups, judge_items

OBJECTIVES = ("bce", "pairwise")


def group_loss(model: CrossEncoder, groups, objective: str) -> torch.Tensor:
    """BCE over the four (task, behaviour) items of each group, plus the ranking terms."""
    tasks = [t for g in groups for t in (g.task_a, g.task_a, g.task_b, g.task_b)]
    narrs = [n for g in groups for n in (g.first, g.second, g.first, g.second)]
    s = model.logits(tasks, narrs).view(-1, 4)  # a·first, a·second, b·first, b·second
    target = torch.tensor([1.0, 0.0, 0.0, 1.0], device=s.device).expand_as(s)
    loss = F.binary_cross_entropy_with_logits(s, target)
    if objective == "pairwise":
        margins = torch.stack([s[:, 0] - s[:, 1], s[:, 3] - s[:, 2], s[:, 0] - s[:, 2], s[:, 3] - s[:, 1]], 1)
        loss = loss + F.softplus(-margins).mean()
    return loss


def judge_loss(model: CrossEncoder, items) -> torch.Tensor:
    s = model.logits([j.task for j in items], [j.narration for j in items])
    return F.binary_cross_entropy_with_logits(s, torch.tensor([float(j.ok) for j in items], device=s.device))


@torch.inference_mode()
def validate(model: CrossEncoder, val: dict) -> dict:
    model.eval()
    out = {}
    for split in ("seen", "unseen"):
        groups = val[f"contrast_{split}"]
        tasks = [t for g in groups for t in (g.task_a, g.task_a, g.task_b, g.task_b)]
        narrs = [n for g in groups for n in (g.first, g.second, g.first, g.second)]
        s = torch.cat([model.logits(tasks[i:i + 64], narrs[i:i + 64]) for i in range(0, len(tasks), 64)]).view(-1, 4)
        out[f"contrast_{split}"] = round(((s[:, 0] > s[:, 1]) & (s[:, 3] > s[:, 2])).float().mean().item(), 4)
        items = val[f"judge_{split}"]
        p = torch.cat([model.logits([j.task for j in items[i:i + 64]], [j.narration for j in items[i:i + 64]])
                       for i in range(0, len(items), 64)])
        ok = torch.tensor([j.ok for j in items])
        out[f"judge_{split}"] = round(((p > 0) == ok).float().mean().item(), 4)
    out["sensitivity_dev"] = sensitivity(model, val["dev_pairs"])["flip_rate"]
    out["score"] = round((out["contrast_unseen"] + out["judge_unseen"] + out["sensitivity_dev"]) / 3, 4)
    model.train()
    return out


@torch.inference_mode()
def calibrate(verifier_dir: Path, seed: int, device: str, n: int = 600) -> dict:
    """The failure monitor's threshold, chosen on training phrasings only (fresh judge items and
    contrast groups of the `seen` split): the log-odds cut with the best balanced accuracy. It is
    folded into the head's bias, so that p_success >= 0.5 (the service's default) is that cut."""
    cfg = json.loads((verifier_dir / CONFIG_FILE).read_text())
    if "calibration" in cfg:  # already folded in (a resumed run that had finished)
        return cfg["calibration"]
    model = CrossEncoder.load(verifier_dir, device)
    items = [(j.task, j.narration, j.ok) for j in judge_items("seen", n, f"calibrate-{seed}")]
    for g in contrast_groups("seen", n // 4, f"calibrate-{seed}"):
        items += [(g.task_a, g.first, True), (g.task_a, g.second, False), (g.task_b, g.first, False),
                  (g.task_b, g.second, True)]
    logits = torch.cat([model.logits([t for t, _, _ in items[i:i + 64]], [x for _, x, _ in items[i:i + 64]])
                        for i in range(0, len(items), 64)]).cpu()
    ok = torch.tensor([o for _, _, o in items])
    best = (-1.0, 0.0)
    for cut in torch.linspace(-6, 6, 241).tolist():
        accept = logits >= cut
        balanced = ((accept & ok).sum() / ok.sum() + (~accept & ~ok).sum() / (~ok).sum()).item() / 2
        best = max(best, (balanced, cut))
    model.head[-1].bias -= best[1]
    cfg["calibration"] = {"items": len(items), "split": "seen (training phrasings)", "logit_cut": round(best[1], 3),
                          "balanced_accuracy": round(best[0], 4)}
    model.save(verifier_dir, {k: v for k, v in cfg.items() if k not in ("kind", "encoder", "encoder_package",
                                                                          "encoder_sha256", "max_length")})
    return cfg["calibration"]


def train(out: Path, steps: int = 3000, minutes: float = 60.0, lr: float = 1e-4, groups_per_step: int = 4,
          judge_per_step: int = 4, judge_from: int = 0, objective: str = "pairwise", val_every: int = 100,
          n_val: int = 96, checkpoint_minutes: float = 5.0, seed: int = 0, device: str = "cpu") -> dict:
    if objective not in OBJECTIVES:
        raise ValueError(f"objective: {objective!r} is not one of {OBJECTIVES}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(seed)
    model = CrossEncoder.create(device=device)
    params = [p for p in model.parameters() if p.requires_grad]
    # the fresh head learns 10x faster than the pretrained layers
    optimizer = torch.optim.AdamW([{"params": list(model.encoder.parameters()), "scale": 1.0},
                                   {"params": list(model.head.parameters()), "scale": 10.0}], lr=lr, weight_decay=0.01)
    settings = {"steps": steps, "lr": lr, "groups_per_step": groups_per_step, "judge_per_step": judge_per_step,
                "judge_from": judge_from, "objective": objective, "seed": seed}
    state = {"step": 0, "best": {"score": -1.0, "step": 0}, "history": [], "train_seconds": 0.0,
             "settings": settings}
    ckpt = out / "checkpoint"
    if (ckpt / "state.json").is_file():
        state = load_checkpoint(ckpt, model, optimizer)
        if state["settings"] != settings:
            raise ValueError(f"{ckpt}: a checkpoint of other settings ({state['settings']}); use another --out")
        print(f"resuming from step {state['step']}")
    val = {"dev_pairs": load_pairs("dev")}
    for split in ("seen", "unseen"):
        val[f"contrast_{split}"] = list(contrast_groups(split, n_val, seed + 1000))
        val[f"judge_{split}"] = list(judge_items(split, n_val, seed + 1000))
    # the data stream continues where a resumed run stopped, without replaying its items
    rng_tag = f"{seed}-{state['step']}"
    groups = contrast_groups("train", 1 << 30, rng_tag)
    judges = judge_items("train", 1 << 30, rng_tag)

    def checkpoint():
        save_checkpoint(ckpt, model, optimizer, state)

    bar = tqdm(total=steps, initial=state["step"], desc="cross-encoder", unit="step", dynamic_ncols=True)
    budget_end = time.time() + minutes * 60 - state["train_seconds"]
    last_ckpt, t_start = time.time(), time.time() - state["train_seconds"]
    model.train()
    try:
        while state["step"] < steps and time.time() < budget_end:
            step = state["step"]
            for g in optimizer.param_groups:  # warm-up over 50 steps, then linear decay to 10%
                g["lr"] = g["scale"] * lr * min(1.0, (step + 1) / 50) * (1 - 0.9 * step / steps)
            lg = group_loss(model, list(itertools.islice(groups, groups_per_step)), objective) \
                if groups_per_step else torch.zeros(())
            with_judge = judge_per_step and step >= judge_from
            lj = judge_loss(model, list(itertools.islice(judges, judge_per_step))) if with_judge else torch.zeros(())
            loss = lg + lj
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, 1.0)
            optimizer.step()
            state["step"] = step = step + 1
            state["train_seconds"] = time.time() - t_start
            bar.update(1)
            bar.set_postfix(contrast=f"{lg.item():.3f}", judge=f"{lj.item():.3f}")
            if step % 20 == 0:
                state["history"].append({"step": step, "contrast_loss": round(lg.item(), 4),
                                         "judge_loss": round(lj.item(), 4)})
            if step % val_every == 0 or step == steps:
                v = validate(model, val)
                state["history"].append({"step": step, **v, "seconds": round(state["train_seconds"], 1)})
                if v["score"] > state["best"]["score"]:
                    state["best"] = {"score": v["score"], "step": step, **v}
                    model.save(out / "verifier", {"trained": {"step": step, **settings, "validation": v}})
                bar.write(f"step {step}: {v}; best {state['best']['score']:.3f} @ {state['best']['step']}")
            if time.time() - last_ckpt > checkpoint_minutes * 60:
                checkpoint()
                last_ckpt = time.time()
    except KeyboardInterrupt:
        bar.write("interrupted: saving a checkpoint")
    bar.close()
    checkpoint()
    if (out / "verifier").is_dir():
        state["calibration"] = calibrate(out / "verifier", seed, device)
    report = {**state, "train_seconds": round(state["train_seconds"], 1)}
    (out / "report.json").write_text(json.dumps(report, indent=2))
    return report


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, required=True, help="output directory (rerun to resume)")
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--minutes", type=float, default=60.0, help="training time budget (resumed runs count on)")
    p.add_argument("--lr", type=float, default=1e-4, help="the encoder's; the head's is 10x")
    p.add_argument("--groups", type=int, default=4, help="contrast groups (4 items each) per step")
    p.add_argument("--judge-items", type=int, default=4, help="judge items per step")
    p.add_argument("--judge-from", type=int, default=0,
                   help="step from which judge items join (before it: contrast groups only, the signal that "
                        "needs the task, which judge items' clumsy failures would otherwise drown)")
    p.add_argument("--objective", choices=OBJECTIVES, default="pairwise")
    p.add_argument("--val-every", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (the machine is shared)")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")


def run(args: argparse.Namespace) -> int:
    torch.set_num_threads(args.threads)
    report = train(args.out, args.steps, args.minutes, args.lr, args.groups, args.judge_items, args.judge_from,
                   args.objective, args.val_every, seed=args.seed, device=args.device)
    print(f"{report['step']} steps; best {report['best']}; wrote {args.out}/verifier")
    return 0


if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="python -m training.train_cross_encoder", description=__doc__.splitlines()[0])
    add_arguments(parser)
    sys.exit(run(parser.parse_args()))
