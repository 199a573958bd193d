"""`forewarn train-narrator`: train the projector + narrator LoRA on (latents -> narration) pairs of a
dataset, with a frozen world model, and write a complete bundle.

    forewarn train-narrator --data data/cup.hdf5 --world-model runs/wm --verifier runs/verifier/verifier_adapter \
        --out bundles/cup

The projector is trained fully, the LoRA adapter on top of the frozen backbone. By default the
projector carries a readout token (models.projector): an outcome probe over all 16 states, fitted on
the train split first and frozen, whose class posterior enters the LM through learnt class embeddings,
while the per-state tokens of half the training windows are zeroed (--state-dropout) so that the LM
learns to read it; --no-readout trains the per-state projector alone. Windows are drawn
class-balanced (--balance); every --val-every steps the held-out validation episodes are narrated and
the state whose narrations name the right outcome most often (then the lowest validation loss) is the
one the bundle gets. The run is time-boxed (--minutes), stops when validation stops improving
(--patience), checkpoints and resumes. The verifier adapter (`forewarn train-verifier`) is copied into
the bundle; without one the bundle's verifier is the zero-shot backbone."""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file
from tqdm import tqdm

from models.backbone import DEFAULT_BACKBONE, PRECISIONS, bf16_steps, load_backbone, sha256_file
from models.bundle import Bundle
from models.lm_runtime import LatentLM
from models.lora import LoraSettings
from models.narrator import Narrator
from models.projector import LatentProjector
from models.verifiers import CHOICE_METHODS, VerifierSpec
from models.verifiers.local import TRAINED_CHOICE_METHOD, read_verifier_meta, trained_spec
from models.world_model import WorldModel
from training.checkpoint import Trainable, load_checkpoint, save_checkpoint, stop_on_sigterm
from training.data import DataFileError
from training.latent_probe import LatentProbe, fit_probe
from training.losses import narration_loss
from training.narration_categories import categoriser
from training.vqa import VQASet, build_vqa

BEST_FILE = "best.safetensors"  # in the checkpoint: the best validated trainable tensors


@torch.no_grad()
def validation_loss(lm: LatentLM, vqa: VQASet, batch: int) -> float:
    lm.eval()
    total, n = 0.0, 0
    for i in range(0, len(vqa), batch):
        lat, text = vqa.latents[i:i + batch], vqa.narrations[i:i + batch]
        total += narration_loss(lm, lat, text).item() * len(text)
        n += len(text)
    lm.train()
    return total / max(n, 1)


class StandardizedProjector(LatentProjector):
    """The projector during training: the per-state linear layer sees latents standardised per
    dimension with training-set statistics (deter and stoch differ in scale by orders of magnitude, and
    a few large dimensions would otherwise dominate the first steps). folded() turns it back into the
    plain LatentProjector that the bundle stores and serving applies to raw latents."""

    def __init__(self, latent_dim: int, hidden: int, latents: torch.Tensor, n_classes: int = 0,
                 state_dropout: float = 0.0):
        super().__init__(latent_dim, hidden, latents.shape[1], n_classes, state_dropout)
        flat = latents.reshape(-1, latents.shape[-1]).float()
        self.register_buffer("mean", flat.mean(0))
        self.register_buffer("std", flat.std(0) + 1e-3)

    def per_state(self, latents: torch.Tensor) -> torch.Tensor:
        return self.linear((latents - self.mean.to(latents.dtype)) / self.std.to(latents.dtype))

    @torch.no_grad()
    def folded(self) -> LatentProjector:
        out = LatentProjector(self.linear.in_features, self.linear.out_features, self.n_latents, self.n_classes)
        out = out.to(self.linear.weight)
        out.linear.weight.copy_(self.linear.weight / self.std)
        out.linear.bias.copy_(self.linear.bias - out.linear.weight @ self.mean)
        if self.readout is not None:
            out.readout.float().load_state_dict(self.readout.state_dict())
            out.classes.copy_(self.classes)
        return out.eval()


def training_projector(lm: LatentLM, train_set: VQASet, probe: LatentProbe | None,
                       state_dropout: float) -> StandardizedProjector:
    """A fresh projector for `lm`: per-state tokens at the scale of the backbone's token embeddings (so
    the first steps do not feed the LM soft tokens far larger or smaller than anything it has seen)
    and, with a probe, the readout token: the probe frozen, one embedding per outcome class."""
    proj = StandardizedProjector(lm.latent_dim, lm.hidden, train_set.latents, len(probe.classes) if probe else 0,
                                 state_dropout).to(device=lm.device, dtype=lm.dtype)
    if proj.readout is not None:
        proj.readout.float()  # the frozen probe stays float32 on a bf16 LM (LatentProjector.class_posterior)
    with torch.no_grad():
        emb_std = lm.model.get_input_embeddings().weight.float().std()
        proj.linear.weight.mul_(emb_std / proj.per_state(train_set.latents[:256].to(lm.device)).float().std())
        proj.linear.bias.zero_()
        if probe is not None:
            proj.readout.weight.copy_(probe.weight)
            proj.readout.bias.copy_(probe.bias)
            proj.classes.normal_(0.0, float(emb_std))
    return proj


def check_world_model_held_out(world_model: Path, test_episodes: list[str]) -> None:
    """The narrator's test episodes must be unseen by the world model too (its training report names the
    episodes it trained on), or the held-out accuracy would measure memorised imagination."""
    report = world_model / "training_report.json"
    if not report.is_file():
        return  # a world model from elsewhere: nothing recorded to check against
    seen = set((json.loads(report.read_text()).get("split") or {}).get("train") or [])
    leaked = sorted(seen & set(test_episodes))
    if leaked:
        raise DataFileError(f"{world_model} trained on {len(leaked)} of the narrator's test episodes (e.g. "
                            f"{leaked[0]}): train both with the same --split-seed")


def balanced_weights(categories: list[str], power: float) -> torch.Tensor:
    """Sampling weight of each window: count(category) ** -power. 0 samples windows uniformly, 1 every
    category equally often; in between a minority outcome (Cup's handle grasps: 73 of 263 training
    windows against 131 rim grasps) is seen more often without repeating a class of two windows
    a hundred times."""
    counts = Counter(categories)
    return torch.tensor([counts[c] ** -power for c in categories], dtype=torch.double)


@torch.no_grad()
def validation_accuracy(lm: LatentLM, vqa: VQASet, batch: int, categorise: Callable[[str, str], str | None]) -> float:
    """Share of windows whose greedy narration names their true outcome category."""
    lm.eval()
    narrator = Narrator(lm)
    texts = [t for i in range(0, len(vqa), batch) for t in narrator.narrate(vqa.latents[i:i + batch])]
    lm.train()
    hits = [categorise(ph, t) == c for ph, t, c in zip(vqa.phases, texts, vqa.categories, strict=True)]
    return sum(hits) / max(len(hits), 1)


def train(data: Path, world_model: Path, out: Path, verifier: Path | None = None, backbone: str = DEFAULT_BACKBONE,
          minutes: float = 15.0, epochs: int = 10, batch: int = 8, lr: float = 1e-3, projector_lr: float = 1e-3,
          oracle: bool = False, seed: int = 0, device: str | None = None, name: str | None = None,
          choice_method: str = TRAINED_CHOICE_METHOD, val_every: int | None = None, precision: str = "auto",
          split_seed: int = 0, balance: float = 0.5, patience: int | None = None, checkpoint: Path | None = None,
          resume: bool = True, readout: bool = True, state_dropout: float = 0.5) -> dict:
    """Train on the split's train windows (drawn class-balanced), validate every `val_every` steps on its
    val windows (greedy narration accuracy, then loss) and write the best validated state as a bundle.
    Stops after `epochs`, at the `minutes` budget (total over resumed runs) or after `patience`
    validations without a better one. Checkpoints (trainable tensors only) go to `checkpoint` at every
    validation and on Ctrl-C / SIGTERM; rerunning the same command resumes."""
    t0 = time.time()
    torch.manual_seed(seed)
    wm = WorldModel.load(world_model, device)
    wm.requires_grad_(False)
    sets = build_vqa(data, wm, oracle=oracle, split_seed=split_seed)
    check_world_model_held_out(world_model, sets["test"].extra["episodes"])
    train_set, val_set = sets["train"], sets["val"]
    if len(train_set) == 0 or len(val_set) == 0:
        raise DataFileError(f"{data}: too few episodes for a train/validation split")
    prompts = None
    if verifier is not None:
        meta = read_verifier_meta(verifier)
        prompts = meta["prompts"]  # the verifier only answers well with the prompts it was trained on
    model, tokenizer = load_backbone(backbone, device)
    # bf16 autocast for the training steps only (validation and the written bundle stay in the model's dtype)
    bf16 = bf16_steps(precision, model.device)
    lm = LatentLM.create(model, tokenizer, wm.latent_dim, adapters=("narrator",), lora=LoraSettings(), prompts=prompts)
    probe = None
    if readout:  # the outcome probe the readout token carries, fitted on the train split (val picks its decay)
        try:
            probe = fit_probe(train_set.latents, train_set.categories, val_set.latents, val_set.categories)
            print(f"readout probe: {len(probe.classes)} classes, weight decay {probe.decay:g}", flush=True)
        except ValueError as e:  # one outcome in the train split: nothing to read out
            print(f"no readout token: {e}", file=sys.stderr)
    lm.projector = training_projector(lm, train_set, probe, state_dropout)
    lora_params = [p for n, p in lm.model.named_parameters() if p.requires_grad]
    projector_params = [p for p in lm.projector.parameters() if p.requires_grad]  # not the frozen probe
    optimizer = torch.optim.AdamW([{"params": lora_params, "lr": lr},
                                   {"params": projector_params, "lr": projector_lr}], weight_decay=0.0)
    base_lrs = [g["lr"] for g in optimizer.param_groups]
    trainable = Trainable(lm)
    steps_per_epoch = (len(train_set) + batch - 1) // batch
    total_steps = epochs * steps_per_epoch
    val_every = val_every or steps_per_epoch
    settings = {"data": str(data), "world_model": str(world_model), "oracle": oracle, "seed": seed,
                "split_seed": split_seed, "batch": batch, "lr": lr, "projector_lr": projector_lr, "epochs": epochs,
                "balance": balance, "backbone": backbone, "readout": readout,
                "state_dropout": state_dropout if readout else 0.0}
    ckpt = checkpoint or out.with_name(out.name + ".checkpoint")
    state = {"step": 0, "history": [], "best": None, "train_seconds": 0.0, "stopped": "epochs",
             "settings": settings}
    if resume and (ckpt / "state.json").is_file():
        state = load_checkpoint(ckpt, trainable, optimizer)
        if state["settings"] != settings:
            raise ValueError(f"{ckpt}: a checkpoint of other settings; use another --checkpoint or --no-resume")
        print(f"resuming from step {state['step']}", flush=True)
    best_state = (load_file(str(ckpt / BEST_FILE)) if state["best"] and (ckpt / BEST_FILE).is_file()
                  else trainable.state_dict())
    print(f"{len(train_set)} train / {len(val_set)} val / {len(sets['test'])} test windows", flush=True)
    weights = balanced_weights(train_set.categories, balance)
    categorise = categoriser(train_set.task, train_set.narrations, train_set.categories)
    gen = torch.Generator().manual_seed(seed * 1_000_003 + state["step"])  # a resumed run draws new batches
    losses: list[float] = []
    t_run = time.time() - state["train_seconds"]
    budget = minutes * 60

    def save() -> None:
        save_checkpoint(ckpt, trainable, optimizer, state)
        save_file({k: v.contiguous() for k, v in best_state.items()}, str(ckpt / BEST_FILE))

    def validate() -> bool:
        """Validate, keep the best; True when `patience` validations in a row brought nothing better."""
        nonlocal best_state
        record = {"step": state["step"], "epoch": state["step"] / steps_per_epoch,
                  "train_loss": sum(losses) / max(len(losses), 1), "val_loss": validation_loss(lm, val_set, batch),
                  "val_accuracy": validation_accuracy(lm, val_set, 2 * batch, categorise),
                  "seconds": round(time.time() - t0, 1)}
        state["history"].append(record)
        losses.clear()
        best = state["best"]
        better = best is None or (record["val_accuracy"], -record["val_loss"]) > (best["val_accuracy"],
                                                                                 -best["val_loss"])
        if better:
            state["best"] = {k: record[k] for k in ("step", "epoch", "val_loss", "val_accuracy")}
            best_state = {k: v.detach().clone() for k, v in trainable.state_dict().items()}
        tqdm.write(f"step {record['step']}: train loss {record['train_loss']:.3f}, val loss {record['val_loss']:.3f}, "
                   f"val accuracy {record['val_accuracy']:.3f}" + (" (best)" if better else ""))
        save()
        since = len(state["history"]) - 1 - max(i for i, h in enumerate(state["history"])
                                                if h["step"] == state["best"]["step"])
        return bool(patience) and since >= patience

    stop_on_sigterm()
    lm.train()
    bar = tqdm(total=total_steps, initial=state["step"], desc="narrator", unit="step", dynamic_ncols=True)
    try:
        if state["best"] is None:
            validate()  # the untrained state: a later state must beat it
        while state["step"] < total_steps:
            if time.time() - t_run > budget:
                state["stopped"] = "time budget"
                break
            step = state["step"]
            # warm-up over 10 steps, then linear decay to 10% by the last step or the time budget
            frac = max(step / total_steps, (time.time() - t_run) / budget)
            for g, base in zip(optimizer.param_groups, base_lrs, strict=True):
                g["lr"] = base * min(1.0, (step + 1) / 10) * max(0.1, 1 - 0.9 * frac)
            idx = torch.multinomial(weights, batch, replacement=True, generator=gen).tolist()
            with torch.autocast(model.device.type, dtype=torch.bfloat16, enabled=bf16):
                loss = narration_loss(lm, train_set.latents[idx], [train_set.narrations[j] for j in idx])
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_([*lora_params, *projector_params], 1.0)
            optimizer.step()
            state["step"] += 1
            state["train_seconds"] = time.time() - t_run
            losses.append(loss.item())
            bar.update(1)
            bar.set_postfix(loss=f"{loss.item():.3f}")
            if state["step"] % val_every == 0 and validate():
                state["stopped"] = "converged"
                break
        if losses:  # steps since the last validation
            validate()
    except KeyboardInterrupt:
        state["stopped"] = "interrupted"
        save()
        print(f"interrupted: checkpoint in {ckpt}; writing the bundle with the best state so far", file=sys.stderr)
    bar.close()
    trainable.load_state_dict(best_state)
    lm.projector = lm.projector.folded()
    lm.eval()
    verifier_spec = VerifierSpec("base")  # zero-shot: multiple choice, the backbone has no judge skill
    if verifier is not None:
        lm.load_adapter(verifier, "verifier")
        verifier_spec = trained_spec(meta, choice_method)
    info = {**settings, "data_sha256": sha256_file(data), "steps": state["step"], "stopped": state["stopped"],
            "epochs_run": round(state["step"] / steps_per_epoch, 2), "bf16_steps": bf16, "best": state["best"],
            "history": state["history"], "task": train_set.task,
            **({"readout_probe": {"classes": probe.classes, "weight_decay": probe.decay}} if probe else {}),
            "split": {k: v.extra["episodes"] for k, v in sets.items()}, "seconds": round(time.time() - t0, 1)}
    Bundle.write(out, wm, lm, name or f"{train_set.task or 'bundle'}-narrator", backbone,
                 action_horizon=int(train_set.extra.get("horizon", 64)), verifier=verifier_spec, extra=info)
    return info


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", type=Path, required=True, help="robomimic-style HDF5 dataset with narrations")
    p.add_argument("--world-model", type=Path, required=True, help="directory with world_model.safetensors/.json")
    p.add_argument("--out", type=Path, required=True, help="bundle directory to write")
    p.add_argument("--verifier", type=Path, help="verifier adapter directory (forewarn train-verifier)")
    p.add_argument("--backbone", default=DEFAULT_BACKBONE, help="built-in name or a local HF causal-LM directory")
    p.add_argument("--epochs", type=int, default=10)
    p.add_argument("--minutes", type=float, default=15.0,
                   help="training time budget (after building the VQA set); the LR decays over it")
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--lr", type=float, default=1e-3, help="LoRA learning rate")
    p.add_argument("--val-every", type=int, help="validate every N steps (default: once per epoch)")
    p.add_argument("--projector-lr", type=float, default=1e-3)
    p.add_argument("--choice-method", choices=CHOICE_METHODS, default=TRAINED_CHOICE_METHOD,
                   help="how the bundle's trained verifier chooses: per-candidate judgement or multiple choice")
    p.add_argument("--oracle", action="store_true", help="train on posterior latents of the real frames (ablation)")
    p.add_argument("--name", help="bundle name (default: <task>-narrator)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--split-seed", type=int, default=0,
                   help="seed of the dataset's train/val/test episode split (the world model's)")
    p.add_argument("--balance", type=float, default=0.5,
                   help="class-balanced sampling: window weight count(category)**-BALANCE (0 uniform, 1 equal)")
    p.add_argument("--patience", type=int, help="stop after this many validations without a better one")
    p.add_argument("--no-readout", dest="readout", action="store_false",
                   help="per-state soft tokens only: no outcome-probe readout token (the earlier recipe)")
    p.add_argument("--state-dropout", type=float, default=0.5,
                   help="with the readout: share of training windows whose per-state tokens are zeroed")
    p.add_argument("--checkpoint", type=Path, help="checkpoint directory (default: OUT.checkpoint beside the bundle)")
    p.add_argument("--no-resume", dest="resume", action="store_false", help="ignore an existing checkpoint")
    p.add_argument("--threads", type=int, help="torch CPU threads")
    p.add_argument("--device", help="cpu or cuda (default: cuda when available)")
    p.add_argument("--precision", choices=PRECISIONS, default="auto",
                   help="training steps in bf16 autocast (auto: where bf16 matrix products are native)")


def run(args: argparse.Namespace) -> int:
    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        info = train(args.data, args.world_model, args.out, args.verifier, args.backbone, args.minutes, args.epochs,
                     args.batch, args.lr, args.projector_lr, args.oracle, args.seed, args.device, args.name,
                     args.choice_method, args.val_every, args.precision, args.split_seed, args.balance,
                     args.patience, args.checkpoint, args.resume, args.readout, args.state_dropout)
    except (DataFileError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    b = info["best"]
    print(f"{info['stopped']} after {info['steps']} steps; best at step {b['step']}: val accuracy "
          f"{b['val_accuracy']:.3f}, val loss {b['val_loss']:.3f}; wrote bundle {args.out}")
    return 0
