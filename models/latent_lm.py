"""The latent-aligned language model: world-model latents become soft tokens of a causal LM.

A linear projector maps each latent state (stoch z ++ deter h) to one token embedding; the projected
states replace placeholder tokens inside the backbone's own chat template. Two LoRA adapters live on
one frozen backbone: `narrator` (trained with the projector on latents -> narration pairs; tied to a
world model) and `verifier` (trained on a text-only corpus of tasks and candidate narrations; reusable
across world models). The verifier can instead be the plain backbone, the narrator adapter, or an
external OpenAI-compatible chat endpoint (ChatVerifier).

Inference is batched: prompts share their longest common token prefix, computed once and expanded;
the rest is left-padded into one batch; narration decodes greedily with the KV cache; multiple choice
reads the option labels' log-likelihood at the last position."""

from __future__ import annotations

import contextlib
import json
import shutil
import string
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F
from safetensors.torch import load_file, save_file
from transformers import DynamicCache

LORA_TARGETS = ("q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj")
LATENT_MARK = "<|latents|>"  # stands in the prompt text where the soft tokens go
LABELS = string.ascii_uppercase  # option labels of the multiple-choice prompt
VERIFIER_KINDS = ("verifier", "narrator", "base")  # local verifiers: adapter name, or the bare backbone
CALIBRATIONS = ("cyclic", "prior", "none")  # how multiple-choice choose() removes position bias
CHOICE_METHODS = ("mcq", "judge")  # choose() by option-label likelihood, or by per-candidate judgement

DEFAULT_PROMPTS = {
    "system": "You are a robot's planning assistant.",
    "narrate": f"Predicted robot states: {LATENT_MARK}\nDescribe what the robot does.",
    "choose": "Task: {task}\nOptions:\n{options}\nWhich option fulfils the task best?",
    "choose_answer": "Answer:",
    "judge": "Task: {task}\nBehaviour: {narration}\nDoes the behaviour fulfil the task?",
    "judge_answer": "Answer:",
    "explain": "Task: {task}\nBehaviour: {narration}\nExplain briefly whether the behaviour fulfils the task.",
}


@dataclass(frozen=True)
class LoraSettings:
    r: int = 8
    alpha: int = 32
    dropout: float = 0.05
    targets: tuple[str, ...] = LORA_TARGETS
    first_layer: int = 0  # adapt layers first_layer.. only: backward then stops there (cheaper on a CPU)

    def peft_config(self, num_layers: int, random_init: bool = False):
        from peft import LoraConfig

        layers = list(range(self.first_layer, num_layers)) if self.first_layer else None
        return LoraConfig(r=self.r, lora_alpha=self.alpha, lora_dropout=self.dropout,
                          target_modules=list(self.targets), task_type="CAUSAL_LM",
                          layers_to_transform=layers, init_lora_weights=not random_init)

    @classmethod
    def from_peft(cls, cfg) -> LoraSettings:
        layers = cfg.layers_to_transform
        return cls(cfg.r, cfg.lora_alpha, cfg.lora_dropout, tuple(sorted(cfg.target_modules)),
                   min(layers) if layers else 0)

    def to_json(self) -> dict:
        return {**asdict(self), "targets": list(self.targets)}


def _common_prefix_len(seqs: Sequence[Sequence[int]]) -> int:
    first, n = seqs[0], min(len(s) for s in seqs)
    for i in range(n):
        if any(s[i] != first[i] for s in seqs):
            return i
    return n


def _check_options(task: str, narrations: Sequence[str]) -> None:
    if not isinstance(task, str) or not task.strip():
        raise ValueError("task: must be a non-empty string")
    if not 1 <= len(narrations) <= len(LABELS):
        raise ValueError(f"narrations: need 1..{len(LABELS)} candidates, got {len(narrations)}")


def portable_adapter_config(adapter_dir: Path) -> None:
    """peft records the backbone's local directory in adapter_config.json; keep only its name, so a
    bundle names no path of the machine it was trained on (loading passes the backbone itself)."""
    path = Path(adapter_dir) / "adapter_config.json"
    cfg = json.loads(path.read_text())
    if cfg.get("base_model_name_or_path"):
        cfg["base_model_name_or_path"] = Path(cfg["base_model_name_or_path"]).name
    path.write_text(json.dumps(cfg, indent=2))


class LatentLM(nn.Module):
    def __init__(self, model, tokenizer, latent_dim: int, n_latents: int = 16, prompts: dict | None = None,
                 verifier: str | ChatVerifier = "verifier", lora: LoraSettings | None = None,
                 calibration: str = "cyclic", position_prior: dict[int, list[float]] | None = None,
                 choice_method: str = "mcq"):
        super().__init__()
        self.model, self.tokenizer = model, tokenizer  # model: a peft PeftModel (or merged plain model)
        self.latent_dim, self.n_latents = latent_dim, n_latents
        self.prompts = {**DEFAULT_PROMPTS, **(prompts or {})}
        self.lora = lora or LoraSettings()
        self.hidden = model.get_input_embeddings().embedding_dim
        p = model.get_input_embeddings().weight
        self.projector = nn.Linear(latent_dim, self.hidden).to(device=p.device, dtype=p.dtype)
        self.verifier = verifier
        self.calibration, self.choice_method = calibration, choice_method
        self.share_prefix = True  # run the prompts' common prefix once (off only to measure what it saves)
        self.position_prior = {int(k): list(v) for k, v in (position_prior or {}).items()}
        self.pad_id = tokenizer.pad_token_id
        self.stop_ids = sorted({tokenizer.eos_token_id, tokenizer.convert_tokens_to_ids("<|im_end|>")} - {None})
        self.choice_label_ids = self._answer_token_ids(self.prompts["choose_answer"], LABELS)
        self.judge_label_ids = self._answer_token_ids(self.prompts["judge_answer"], ("Yes", "No"))

    # ---------------------------------------------------------------- construction and persistence
    @classmethod
    def create(cls, model, tokenizer, latent_dim: int, adapters: Sequence[str] = ("narrator", "verifier"),
               lora: LoraSettings | None = None, random_init: bool = False, **kw) -> LatentLM:
        """Fresh adapters (LoRA B = 0 unless random_init) and a fresh projector, for training."""
        from peft import get_peft_model

        lora = lora or LoraSettings()
        config = lora.peft_config(model.config.num_hidden_layers, random_init)
        peft_model = get_peft_model(model, config, adapter_name=adapters[0])
        for name in adapters[1:]:
            peft_model.add_adapter(name, lora.peft_config(model.config.num_hidden_layers, random_init))
        if "verifier" not in adapters and kw.get("verifier", "verifier") == "verifier":
            kw["verifier"] = "base"
        return cls(peft_model, tokenizer, latent_dim, lora=lora, **kw)

    @classmethod
    def load(cls, model, tokenizer, latent_dim: int, narrator_dir: Path, projector_path: Path,
             verifier_dir: Path | None = None, **kw) -> LatentLM:
        from peft import PeftModel

        peft_model = PeftModel.from_pretrained(model, str(narrator_dir), adapter_name="narrator")
        if verifier_dir is not None:
            peft_model.load_adapter(str(verifier_dir), adapter_name="verifier")
        elif kw.get("verifier", "verifier") == "verifier":
            raise ValueError("verifier: the verifier adapter is selected but no verifier adapter was given")
        lora = LoraSettings.from_peft(peft_model.peft_config["narrator"])
        lm = cls(peft_model.eval(), tokenizer, latent_dim, lora=lora, **kw)
        lm.load_projector(projector_path)
        return lm.eval()

    @classmethod
    def for_verifier(cls, model, tokenizer, adapter_dir: Path | None = None) -> LatentLM:
        """A text-only LatentLM for choose/judge: the verifier adapter, or the bare backbone when None."""
        if adapter_dir is None:
            return cls(model, tokenizer, latent_dim=1, verifier="base").eval()
        from peft import PeftModel

        peft_model = PeftModel.from_pretrained(model, str(adapter_dir), adapter_name="verifier")
        return cls(peft_model.eval(), tokenizer, latent_dim=1, verifier="verifier").eval()

    def load_projector(self, path: Path) -> None:
        state = load_file(str(path))
        w = state.get("weight")
        if w is None or tuple(w.shape) != (self.hidden, self.latent_dim):
            raise ValueError(f"projector: {path} holds weight {None if w is None else tuple(w.shape)}, "
                             f"this model needs ({self.hidden}, {self.latent_dim})")
        self.projector.load_state_dict({k: v.to(self.projector.weight.dtype) for k, v in state.items()})

    def save_projector(self, path: Path) -> None:
        save_file({k: v.detach().float().cpu().contiguous() for k, v in self.projector.state_dict().items()},
                  str(path))

    def save_adapter(self, name: str, out_dir: Path) -> None:
        """One adapter as a standard flat peft directory (adapter_config.json + adapter_model.safetensors)."""
        out_dir = Path(out_dir)
        tmp = out_dir.with_name(out_dir.name + ".tmp")
        shutil.rmtree(tmp, ignore_errors=True)
        self.model.save_pretrained(str(tmp), selected_adapters=[name], save_embedding_layers=False)
        src = tmp / name if (tmp / name).is_dir() else tmp  # peft nests adapters not named "default"
        shutil.rmtree(out_dir, ignore_errors=True)
        src.rename(out_dir)
        shutil.rmtree(tmp, ignore_errors=True)
        portable_adapter_config(out_dir)



    def merge(self) -> None:
        """Fold the narrator into the backbone weights for faster serving; only possible when the
        narrator is the sole adapter in use (verifier = narrator or external)."""
        if self.verifier in ("verifier", "base"):
            raise ValueError(f"verifier: cannot merge the narrator while the verifier is {self.verifier!r}")
        self.model.set_adapter("narrator")
        self.model = self.model.merge_and_unload()

    @property
    def device(self) -> torch.device:
        return self.projector.weight.device

    # ---------------------------------------------------------------- prompts
    def _render(self, user: str, answer_prefix: str = "") -> str:
        messages = [{"role": "system", "content": self.prompts["system"]}, {"role": "user", "content": user}]
        text = self.tokenizer.apply_chat_template(messages, tokenize=False, add_generation_prompt=True)
        return text + answer_prefix

    def _encode(self, text: str) -> list[int]:
        return self.tokenizer(text, add_special_tokens=False).input_ids

    def _answer_token_ids(self, answer_prefix: str, labels: Sequence[str]) -> list[int]:
        """Token ids of ' A', ' B', ... as they follow the answer prefix; each must be one token."""
        base = self._encode(answer_prefix)
        ids = []
        for label in labels:
            full = self._encode(answer_prefix + " " + label)
            if full[:len(base)] != base or len(full) != len(base) + 1:
                raise ValueError(f"prompts: label {label!r} after {answer_prefix!r} is not a single token")
            ids.append(full[-1])
        return ids

    def narration_prompt(self) -> tuple[list[int], int]:
        """Token ids of the narration prompt with n_latents placeholders, and where they start."""
        before, after = self._render(self.prompts["narrate"]).split(LATENT_MARK)
        head = self._encode(before)
        return head + [self.pad_id] * self.n_latents + self._encode(after), len(head)

    def choice_prompt(self, task: str, narrations: Sequence[str]) -> list[int]:
        options = "\n".join(f"{LABELS[i]}. {n.strip()}" for i, n in enumerate(narrations))
        return self._encode(self._render(self.prompts["choose"].format(task=task.strip(), options=options),
                                         self.prompts["choose_answer"]))

    def judge_prompt(self, task: str, narration: str) -> list[int]:
        return self._encode(self._render(self.prompts["judge"].format(task=task.strip(),
                                                                      narration=narration.strip()),
                                         self.prompts["judge_answer"]))

    # ---------------------------------------------------------------- batched forward
    @contextlib.contextmanager
    def adapter(self, name: str):
        """Run with one adapter active ('base' = no adapter)."""
        if not hasattr(self.model, "peft_config"):  # merged: the narrator is the backbone now
            yield
        elif name == "base":
            with self.model.disable_adapter():
                yield
        else:
            if name not in self.model.peft_config:
                raise ValueError(f"adapter {name!r} is not loaded (have {sorted(self.model.peft_config)})")
            self.model.set_adapter(name)
            yield

    def project(self, latents: torch.Tensor) -> torch.Tensor:
        if latents.ndim != 3 or latents.shape[1:] != (self.n_latents, self.latent_dim):
            raise ValueError(f"latents: expected [M,{self.n_latents},{self.latent_dim}], got {list(latents.shape)}")
        return self.projector(latents.to(self.device, self.projector.weight.dtype))

    def _batch_inputs(self, seqs: Sequence[Sequence[int]], skip: int, latents: torch.Tensor | None,
                      latent_starts: Sequence[int] | None):
        """Left-padded embeddings of seqs[i][skip:], with projected latents spliced in; the mask and
        position ids continue after `skip` already-cached prefix tokens."""
        rows = [s[skip:] for s in seqs]
        B, S = len(rows), max(len(r) for r in rows)
        ids = torch.full((B, S), self.pad_id, dtype=torch.long)
        mask = torch.zeros(B, S, dtype=torch.long)
        for i, r in enumerate(rows):
            ids[i, S - len(r):] = torch.tensor(r)
            mask[i, S - len(r):] = 1
        ids, mask = ids.to(self.device), mask.to(self.device)
        embeds = self.model.get_input_embeddings()(ids)
        if latents is not None:
            slots = torch.zeros(B, S, dtype=torch.bool, device=self.device)
            for i, r in enumerate(rows):
                start = S - len(r) + latent_starts[i] - skip
                slots[i, start:start + self.n_latents] = True
            embeds = embeds.masked_scatter(slots[..., None], self.project(latents).to(embeds.dtype))
        positions = (skip + mask.cumsum(1) - 1).clamp(min=skip)
        return embeds, mask, positions

    def _prefill(self, seqs: Sequence[Sequence[int]], latents: torch.Tensor | None = None,
                 latent_starts: Sequence[int] | None = None):
        """Forward the prompts: their common prefix once (batch 1, expanded), the rest in one batch.
        Returns last-position logits [B,V], the cache, the attention mask and the last positions."""
        B = len(seqs)
        skip = min(_common_prefix_len(seqs), min(len(s) for s in seqs) - 1) if self.share_prefix else 0
        if latent_starts is not None:
            skip = min(skip, min(latent_starts))  # soft tokens differ per row even where ids agree
        cache = DynamicCache()
        if skip:
            prefix = torch.tensor([list(seqs[0][:skip])], device=self.device)
            self.model(input_ids=prefix, cache=cache, use_cache=True)
            cache.batch_repeat_interleave(B)
        embeds, mask, positions = self._batch_inputs(seqs, skip, latents, latent_starts)
        attn = torch.cat([torch.ones(B, skip, dtype=mask.dtype, device=self.device), mask], 1)
        out = self.model(inputs_embeds=embeds, attention_mask=attn, position_ids=positions,
                         cache=cache, use_cache=True, logits_to_keep=1)
        return out.logits[:, -1].float(), cache, attn, positions[:, -1]

    def _greedy(self, seqs, latents=None, latent_starts=None, max_new_tokens: int = 32) -> list[str]:
        logits, cache, attn, pos = self._prefill(seqs, latents, latent_starts)
        B = len(seqs)
        stop = torch.tensor(self.stop_ids, device=self.device)
        done = torch.zeros(B, dtype=torch.bool, device=self.device)
        tokens = []
        for step in range(max_new_tokens):
            nxt = torch.where(done, self.pad_id, logits.argmax(-1))
            tokens.append(nxt)
            done |= torch.isin(nxt, stop)
            if done.all() or step == max_new_tokens - 1:
                break
            attn = torch.cat([attn, torch.ones(B, 1, dtype=attn.dtype, device=self.device)], 1)
            pos = pos + 1
            logits = self.model(input_ids=nxt[:, None], attention_mask=attn, position_ids=pos[:, None],
                                cache=cache, use_cache=True).logits[:, -1].float()
        out = []
        for row in torch.stack(tokens, 1).tolist():
            cut = next((i for i, t in enumerate(row) if t in self.stop_ids), len(row))
            out.append(self.tokenizer.decode(row[:cut], skip_special_tokens=True).strip())
        return out

    def _last_logits(self, seqs: Sequence[Sequence[int]], label_ids: Sequence[int], chunk: int = 48):
        """Log-probabilities of the label tokens (renormalised over the labels) at each prompt's end."""
        outs = []
        for i in range(0, len(seqs), chunk):
            logits = self._prefill(seqs[i:i + chunk])[0]
            outs.append(logits[:, list(label_ids)].log_softmax(-1))
        return torch.cat(outs).cpu()

    @contextlib.contextmanager
    def _inference(self, adapter: str):
        was_training = self.training
        self.eval()
        try:
            with torch.inference_mode(), self.adapter(adapter):
                yield
        finally:
            self.train(was_training)

    # ---------------------------------------------------------------- the public inference API
    def narrate(self, latents: torch.Tensor, max_new_tokens: int = 32) -> list[str]:
        """latents [M, n_latents, D] -> M narrations (greedy, batched)."""
        ids, start = self.narration_prompt()
        M = latents.shape[0]
        with self._inference("narrator"):
            return self._greedy([ids] * M, latents, [start] * M, max_new_tokens)

    def choose_many(self, items: Sequence[tuple[str, Sequence[str]]], calibrate: str | None = None,
                    method: str | None = None) -> list[torch.Tensor]:
        """Per (task, narrations): probabilities over the candidates.

        method "mcq" (multiple choice): the option labels' log-likelihood at the answer position of
        one prompt listing all candidates. Position bias is calibrated by `calibrate`: "cyclic" asks
        each request in all K cyclic orders (K rows, one batch) and averages each candidate's label
        log-likelihood, which cancels any preference for a position exactly; "prior" asks once and
        subtracts the per-position prior measured on a corpus (measure_position_prior); "none" asks
        once. method "judge": each candidate's judged log-odds of success (K rows, one batch),
        softmax-normalised; no position exists to be biased. Defaults: self.choice_method,
        self.calibration."""
        if isinstance(self.verifier, ChatVerifier):
            return self.verifier.choose_many(items)
        method = method or self.choice_method
        if method == "judge":
            return [self.choice_from_judgement(p) for p in self.judge_many(items)]
        if method != "mcq":
            raise ValueError(f"method: {method!r} is not one of {CHOICE_METHODS}")
        mode = calibrate or self.calibration
        if mode not in CALIBRATIONS:
            raise ValueError(f"calibrate: {mode!r} is not one of {CALIBRATIONS}")
        seqs, owners = [], []
        for r, (task, narrations) in enumerate(items):
            _check_options(task, narrations)
            K = len(narrations)
            if mode == "prior" and K > 1 and K not in self.position_prior:
                raise ValueError(f"calibrate: no position prior measured for K={K} (have "
                                 f"{sorted(self.position_prior)}); use 'cyclic'")
            for shift in range(K if mode == "cyclic" else 1):
                order = [(j + shift) % K for j in range(K)]  # position j shows candidate order[j]
                seqs.append(self.choice_prompt(task, [narrations[o] for o in order]))
                owners.append((r, order))
        scores = [torch.zeros(len(n)) for _, n in items]
        counts = [0] * len(items)
        # rows grouped by K: label log-likelihoods are renormalised over the request's own K labels
        groups: dict[int, list[int]] = {}
        for row, (r, _) in enumerate(owners):
            groups.setdefault(len(items[r][1]), []).append(row)
        with self._inference(self.verifier):
            for K, rows in groups.items():
                logp = self._last_logits([seqs[i] for i in rows], self.choice_label_ids[:K])
                if mode == "prior" and K > 1:
                    logp = logp - torch.tensor(self.position_prior[K])
                for lp, row in zip(logp, rows, strict=True):
                    r, order = owners[row]
                    scores[r][order] += lp
                    counts[r] += 1
        return [(s / c).softmax(-1) for s, c in zip(scores, counts, strict=True)]

    @staticmethod
    def choice_from_judgement(p_success: torch.Tensor) -> torch.Tensor:
        """The "judge" method's choice distribution from judge() output: softmax of the log-odds (a
        caller that already judged the candidates need not run choose again)."""
        return p_success.clamp(1e-6, 1 - 1e-6).logit().softmax(-1)

    def choose(self, task: str, narrations: Sequence[str], calibrate: str | None = None,
               method: str | None = None) -> torch.Tensor:
        return self.choose_many([(task, narrations)], calibrate, method)[0]

    def measure_position_prior(self, items: Sequence[tuple[str, Sequence[str]]]) -> dict[int, list[float]]:
        """Mean label log-likelihood per position, per K, over items whose right answers sit at
        random positions: what the model prefers by position alone. Stored for "prior" calibration."""
        sums: dict[int, torch.Tensor] = {}
        counts: dict[int, int] = {}
        seqs = [(len(n), self.choice_prompt(t, n)) for t, n in items]
        with self._inference(self.verifier):
            for K in sorted({k for k, _ in seqs if k > 1}):
                rows = [s for k, s in seqs if k == K]
                sums[K] = self._last_logits(rows, self.choice_label_ids[:K]).sum(0)
                counts[K] = len(rows)
        prior = {K: (sums[K] / counts[K] - (sums[K] / counts[K]).mean()).tolist() for K in sums}
        self.position_prior = prior
        return prior

    def judge_many(self, items: Sequence[tuple[str, Sequence[str]]]) -> list[torch.Tensor]:
        """Per (task, narrations): p_success of each narration under the task."""
        if isinstance(self.verifier, ChatVerifier):
            return [self.verifier.judge(t, n) for t, n in items]
        seqs, sizes = [], []
        for task, narrations in items:
            _check_options(task, narrations)
            seqs += [self.judge_prompt(task, n) for n in narrations]
            sizes.append(len(narrations))
        with self._inference(self.verifier):
            p_yes = self._last_logits(seqs, self.judge_label_ids)[:, 0].exp()
        return list(p_yes.split(sizes))

    def judge(self, task: str, narrations: Sequence[str]) -> torch.Tensor:
        return self.judge_many([(task, narrations)])[0]

    def explain(self, task: str, narrations: Sequence[str], max_new_tokens: int = 48) -> list[str]:
        """Optional free-text reasons (slow: a decode per candidate); the service leaves it off."""
        if isinstance(self.verifier, ChatVerifier):
            return [self.verifier.explain(task, n) for n in narrations]
        seqs = [self._encode(self._render(self.prompts["explain"].format(task=task, narration=n)))
                for n in narrations]
        with self._inference(self.verifier):
            return self._greedy(seqs, max_new_tokens=max_new_tokens)

    # ---------------------------------------------------------------- training losses
    def _teacher_forced(self, prompts, targets, latents=None, latent_starts=None):
        """Logits [B,S,V] and target-token mask for prompt ++ target sequences (left-padded)."""
        seqs = [p + t for p, t in zip(prompts, targets, strict=True)]
        embeds, mask, positions = self._batch_inputs(seqs, 0, latents, latent_starts)
        logits = self.model(inputs_embeds=embeds, attention_mask=mask, position_ids=positions).logits
        S = embeds.shape[1]
        labels = torch.full((len(seqs), S), -100, dtype=torch.long)
        for i, t in enumerate(targets):
            labels[i, S - len(t):] = torch.tensor(t)
        return logits, labels.to(self.device)

    def narration_loss(self, latents: torch.Tensor, narrations: Sequence[str]) -> torch.Tensor:
        """Mean token cross-entropy of the narrations (and the end-of-turn token) given the latents."""
        ids, start = self.narration_prompt()
        end = self.stop_ids[-1]
        targets = [self._encode(n.strip()) + [end] for n in narrations]
        with self.adapter("narrator"):
            logits, labels = self._teacher_forced([ids] * len(narrations), targets, latents,
                                                  [start] * len(narrations))
        return F.cross_entropy(logits[:, :-1].flatten(0, 1).float(), labels[:, 1:].flatten())

    def choice_loss(self, items: Sequence[tuple[str, Sequence[str], Sequence[int]]]) -> torch.Tensor:
        """-log P(any correct label) with the label distribution renormalised over the K labels, as
        choose() reads it; items are (task, narrations, indices of acceptable candidates)."""
        prompts = [self.choice_prompt(t, n) for t, n, _ in items]
        with self.adapter("verifier"):
            embeds, mask, positions = self._batch_inputs(prompts, 0, None, None)
            logits = self.model(inputs_embeds=embeds, attention_mask=mask, position_ids=positions,
                                logits_to_keep=1).logits[:, -1].float()
        losses = []
        for row, (_, narrations, good) in zip(logits, items, strict=True):
            logp = row[self.choice_label_ids[:len(narrations)]].log_softmax(-1)
            losses.append(-logp[list(good)].logsumexp(-1))
        return torch.stack(losses).mean()

    def judge_loss(self, items: Sequence[tuple[str, str, bool]]) -> torch.Tensor:
        prompts = [self.judge_prompt(t, n) for t, n, _ in items]
        with self.adapter("verifier"):
            embeds, mask, positions = self._batch_inputs(prompts, 0, None, None)
            logits = self.model(inputs_embeds=embeds, attention_mask=mask, position_ids=positions,
                                logits_to_keep=1).logits[:, -1].float()
        target = torch.tensor([0 if ok else 1 for _, _, ok in items], device=logits.device)
        return F.cross_entropy(logits[:, self.judge_label_ids], target)


class VerifierError(RuntimeError):
    """The external verifier endpoint failed or answered something unusable."""


class ChatVerifier:
    """An OpenAI-compatible chat-completions endpoint (vLLM, llama.cpp server, TGI, ...) as verifier.
    choose() reads the answer letter's top_logprobs when the server returns them and falls back to
    the letter in the text; judge() likewise with Yes/No."""

    def __init__(self, base_url: str, model: str, api_key: str | None = None, timeout_s: float = 30.0,
                 prompts: dict | None = None, max_workers: int = 8):
        import httpx

        self.model, self.prompts = model, {**DEFAULT_PROMPTS, **(prompts or {})}
        headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self.client = httpx.Client(base_url=base_url.rstrip("/"), headers=headers, timeout=timeout_s)
        self.max_workers = max_workers

    def _ask(self, user: str, max_tokens: int, logprobs: bool = True) -> tuple[str, dict[str, float]]:
        body = {"model": self.model, "temperature": 0, "max_tokens": max_tokens,
                "messages": [{"role": "system", "content": self.prompts["system"]},
                             {"role": "user", "content": user}]}
        if logprobs:
            body |= {"logprobs": True, "top_logprobs": 20}
        try:
            r = self.client.post("/chat/completions", json=body)
            r.raise_for_status()
            choice = r.json()["choices"][0]
            text = choice["message"]["content"] or ""
        except Exception as e:  # network, HTTP status, or a body that is not a chat completion
            raise VerifierError(f"verifier endpoint {self.client.base_url}: {e}") from e
        first: dict[str, float] = {}
        for entry in ((choice.get("logprobs") or {}).get("content") or [])[:1]:
            for alt in entry.get("top_logprobs") or [entry]:
                tok = alt["token"].strip().strip(".:)").upper()
                first[tok] = max(first.get(tok, float("-inf")), alt["logprob"])
        return text, first

    @staticmethod
    def _distribution(text: str, first: dict[str, float], labels: Sequence[str]) -> torch.Tensor:
        logp = torch.tensor([first.get(label.upper(), float("-inf")) for label in labels])
        if torch.isfinite(logp).any():
            return logp.softmax(-1)
        words = [w.strip(".:),;!").upper() for w in text.split()]
        for w in words:
            if w in [label.upper() for label in labels]:
                return F.one_hot(torch.tensor([label.upper() for label in labels].index(w)), len(labels)).float()
        raise VerifierError(f"verifier answered {text!r}, expected one of {list(labels)}")

    def choose_many(self, items):
        def one(item):
            task, narrations = item
            _check_options(task, narrations)
            options = "\n".join(f"{LABELS[i]}. {n.strip()}" for i, n in enumerate(narrations))
            prompt = self.prompts["choose"].format(task=task, options=options)
            text, first = self._ask(prompt + " Answer with the letter only.", 4)
            return self._distribution(text, first, LABELS[:len(narrations)])

        with ThreadPoolExecutor(self.max_workers) as pool:
            return list(pool.map(one, items))

    def choose(self, task, narrations):
        return self.choose_many([(task, narrations)])[0]

    def judge(self, task, narrations):
        _check_options(task, narrations)

        def one(n):
            prompt = self.prompts["judge"].format(task=task, narration=n)
            text, first = self._ask(prompt + " Answer Yes or No.", 3)
            return self._distribution(text, first, ("YES", "NO"))[0]

        with ThreadPoolExecutor(self.max_workers) as pool:
            return torch.stack(list(pool.map(one, narrations)))

    def explain(self, task, narration):
        return self._ask(self.prompts["explain"].format(task=task, narration=narration), 96, False)[0].strip()
