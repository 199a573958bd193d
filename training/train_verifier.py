"""Train the verifier LoRA (choose + judge) on the procedural task corpus.

    forewarn train-verifier --out runs/verifier --minutes 15

Writes OUT/verifier_adapter/ (the best adapter by validation choice accuracy, a standard peft
directory) and OUT/verifier_report.json (settings, losses, accuracies on seen / unseen / the paper's
descriptions). The adapter is independent of the world model: one trained verifier serves every
bundle built on the same backbone (`forewarn train-narrator --verifier OUT/verifier_adapter`)."""

from __future__ import annotations

import argparse
import itertools
import json
import random
import time
from pathlib import Path

import torch
from tqdm import tqdm

from models.backbone import DEFAULT_BACKBONE, load_backbone
from models.lm_runtime import LatentLM
from models.lora import LoraSettings
from models.verifiers import VerifierSpec
from models.verifiers.local import META_FILE, LocalVerifier
from training.corpus.items import choice_items, judge_items
from training.evaluate import choice_report, judge_report
from training.losses import choice_loss, judge_loss


def _batches(seed: int, choice_per_batch: int, judge_per_batch: int):
    choices = choice_items("train", 1 << 30, seed)
    judges = judge_items("train", 1 << 30, seed)
    while True:
        yield list(itertools.islice(choices, choice_per_batch)), list(itertools.islice(judges, judge_per_batch))


def _load_weights(lm: LatentLM, adapter_dir: Path) -> None:
    from peft import set_peft_model_state_dict
    from safetensors.torch import load_file

    set_peft_model_state_dict(lm.model, load_file(str(adapter_dir / "adapter_model.safetensors")),
                              adapter_name="verifier")


def train(out: Path, backbone: str = DEFAULT_BACKBONE, minutes: float = 15.0, max_steps: int | None = None,
          lr: float = 1e-3, choice_per_batch: int = 1, judge_per_batch: int = 8, val_every: int = 30,
          n_val: int = 32, n_prior: int = 60, first_layer: int | None = None, seed: int = 0,
          device: str | None = None, init: Path | None = None) -> dict:
    """Judge items dominate the mix: a judge item costs half a choice item and the judgement is what
    the default choose() method reads (SmolLM2-135M learns it within ~40 steps, while binding option
    letters to their contents takes far longer than a CPU session)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(seed)
    random.seed(seed)
    model, tokenizer = load_backbone(backbone, device)
    n_layers = model.config.num_hidden_layers
    # LoRA on the upper half only: the backward pass stops there, 1.5x faster steps on a CPU
    if init is not None:  # go on from an earlier adapter: its LoRA layout, then its weights
        from peft import LoraConfig

        lora = LoraSettings.from_peft(LoraConfig.from_pretrained(str(init)))
    else:
        lora = LoraSettings(first_layer=n_layers // 2 if first_layer is None else first_layer)
    lm = LatentLM.create(model, tokenizer, latent_dim=1, adapters=("verifier",), lora=lora)
    verifier = LocalVerifier(lm, VerifierSpec("verifier"))
    if init is not None:
        _load_weights(lm, Path(init))
    params = [p for p in lm.model.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=lr, weight_decay=0.0)
    val_choice = list(choice_items("seen", n_val, seed + 1000))
    val_judge = list(judge_items("seen", n_val, seed + 1000))
    best_dir = out / "verifier_adapter"
    history, best = [], (-1.0, 0)
    deadline = time.time() + minutes * 60
    total = max_steps or 10 ** 9
    bar = tqdm(total=max_steps, desc="verifier", unit="step", dynamic_ncols=True)
    step, t0 = 0, time.time()

    def validate():
        nonlocal best
        judge = judge_report(verifier, val_judge)["accuracy"]
        choice = choice_report(verifier, val_choice, method="judge")["accuracy"]
        history.append({"step": step, "val_judge_accuracy": judge, "val_choice_accuracy": choice,
                        "seconds": round(time.time() - t0, 1)})
        if (judge + choice) / 2 > best[0]:
            best = ((judge + choice) / 2, step)
            lm.save_adapter("verifier", best_dir)
        bar.write(f"step {step}: val judge accuracy {judge:.3f}, choice (judge method) {choice:.3f}; "
                  f"best mean {best[0]:.3f} @ {best[1]}")

    try:
        lm.train()
        for choices, judges in _batches(seed, choice_per_batch, judge_per_batch):
            if step >= total or time.time() > deadline:
                break
            frac = min(1.0, (time.time() - t0) / (minutes * 60)) if max_steps is None else step / total
            for g in optimizer.param_groups:  # linear warm-up over 10 steps, then linear decay to 10%
                g["lr"] = lr * min(1.0, (step + 1) / 10) * (1 - 0.9 * frac)
            loss_c = (choice_loss(verifier, [(c.task, c.narrations, c.good) for c in choices]) if choices
                      else torch.tensor(0.))
            loss_j = judge_loss(verifier, [(j.task, j.narration, j.ok) for j in judges])
            loss = loss_c + loss_j
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, 1.0)
            optimizer.step()
            step += 1
            bar.update(1)
            bar.set_postfix(choice=f"{loss_c.item():.3f}", judge=f"{loss_j.item():.3f}")
            if step % 10 == 0:
                history.append({"step": step, "choice_loss": loss_c.item(), "judge_loss": loss_j.item()})
            if step % val_every == 0:
                lm.eval()
                validate()
                lm.train()
    except KeyboardInterrupt:
        bar.write("interrupted: keeping the best adapter so far")
    bar.close()
    lm.eval()
    if not history or history[-1].get("step") != step or "val_judge_accuracy" not in history[-1]:
        validate()
    # the best adapter's weights back in, then what it prefers by position alone, for "prior" calibration
    _load_weights(lm, best_dir)
    prior = verifier.measure_position_prior([(c.task, c.narrations)
                                             for c in choice_items("seen", n_prior, seed + 3000)])
    (best_dir / META_FILE).write_text(json.dumps({"prompts": lm.prompts, "position_prior": prior}, indent=2))
    report = {"backbone": backbone, "steps": step, "train_seconds": round(time.time() - t0, 1), "lr": lr,
              "batch": {"choice": choice_per_batch, "judge": judge_per_batch}, "seed": seed,
              "lora": lm.lora.to_json(), "best": {"val_mean_accuracy": best[0], "step": best[1]},
              "position_prior": prior, "history": history}
    (out / "verifier_report.json").write_text(json.dumps(report, indent=2))
    return report


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.add_argument("--backbone", default=DEFAULT_BACKBONE, help="built-in name or local HF model directory")
    p.add_argument("--minutes", type=float, default=15.0, help="training time budget")
    p.add_argument("--steps", type=int, help="stop after this many steps (default: the time budget decides)")
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--first-layer", type=int, help="adapt layers from this one up (default: the upper half)")
    p.add_argument("--val-items", type=int, default=32, help="validation items of each kind (seen phrasings)")
    p.add_argument("--choice-items", type=int, default=1,
                   help="multiple-choice items per step (0: judge only, which the default choose() reads)")
    p.add_argument("--judge-items", type=int, default=8, help="judge items per step")
    p.add_argument("--init", type=Path, help="continue from this verifier adapter (an earlier run's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (the machine is shared)")
    p.add_argument("--device", help="cpu or cuda (default: cuda when available)")


def run(args: argparse.Namespace) -> int:
    torch.set_num_threads(args.threads)
    report = train(args.out, args.backbone, args.minutes, args.steps, args.lr, n_val=args.val_items,
                   first_layer=args.first_layer, seed=args.seed, device=args.device, init=args.init,
                   choice_per_batch=args.choice_items, judge_per_batch=args.judge_items)
    print(f"{report['steps']} steps; best mean validation accuracy {report['best']['val_mean_accuracy']:.3f}; "
          f"wrote {args.out}/verifier_adapter and verifier_report.json "
          f"(evaluate: forewarn eval choice --verifier-adapter {args.out}/verifier_adapter)")
    return 0


