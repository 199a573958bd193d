"""The latent-aligned language model's runtime: world-model latents become soft tokens of a causal LM.

A linear projector maps each latent state (stoch z ++ deter h) to one token embedding; the projected
states replace placeholder tokens inside the backbone's own chat template. LoRA adapters live on one
frozen backbone: `narrator` (trained with the projector on latents -> narration pairs; tied to a world
model) and `verifier` (trained on a text-only corpus; reusable across world models). What each one is
asked lives in models/narrator.py and models/verifiers/.

Inference is batched: prompts share their longest common token prefix, computed once and expanded;
the rest is left-padded into one batch; decoding is greedy with the KV cache; label scoring reads the
log-likelihood of given answer tokens at the last position.

Three things make serving cheaper without changing any output:
- prefix KV cache: the key/values of a shared prompt prefix (the narration prompt's system turn, say)
  are kept after their first computation and reused while the weights and the active adapter are the
  same (any in-place change of a parameter, e.g. an optimiser step, invalidates them);
- speculative greedy decoding: a DraftTable (models/speculative.py) of what the LM itself decoded
  before (narrations repeat their canonical phrasings) proposes the next tokens of each row; one
  forward reads the model's own argmax after every drafted token, keeps the drafted tokens up to the
  first disagreement and then the model's token. Every emitted token is the argmax after exactly the
  tokens before it, as in plain greedy decoding; a wrong draft costs compute, never a different
  answer. The first draft rides along with the prompt, so a narration the table knows takes one
  forward, and finished rows leave the batch;
- label scores of a repeated call: label_logprobs() remembers its last few answers under the same
  key as the prefix cache plus the exact prompts, so a second pass over the same prompts (a steer
  decision that chooses by judging, then judges) costs nothing."""

from __future__ import annotations

import contextlib
import shutil
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import torch
import torch.nn as nn
from safetensors.torch import load_file, save_file
from transformers import DynamicCache

from models.cpu_load import CpuShare
from models.lora import LoraSettings, portable_adapter_config
from models.projector import LatentProjector
from models.speculative import DraftTable

LATENT_MARK = "<|latents|>"  # stands in the prompt text where the soft tokens go

DEFAULT_PROMPTS = {
    "system": "You are a robot's planning assistant.",
    "narrate": f"Predicted robot states: {LATENT_MARK}\nDescribe what the robot does.",
    "choose": "Task: {task}\nOptions:\n{options}\nWhich option fulfils the task best?",
    "choose_answer": "Answer:",
    "judge": "Task: {task}\nBehaviour: {narration}\nDoes the behaviour fulfil the task?",
    "judge_answer": "Answer:",
}


def _common_prefix_len(seqs: Sequence[Sequence[int]]) -> int:
    first, n = seqs[0], min(len(s) for s in seqs)
    for i in range(n):
        if any(s[i] != first[i] for s in seqs):
            return i
    return n


@dataclass
class RuntimeMemory:
    """What the runtime keeps between calls: per adapter the DraftTable of what greedy() decoded, the
    prefix KV entries and the remembered label scores (all keyed so that stale entries never match)."""

    drafts: dict[str | None, DraftTable] = field(default_factory=dict)
    prefixes: OrderedDict[tuple, list[tuple[torch.Tensor, torch.Tensor]]] = field(default_factory=OrderedDict)
    scores: OrderedDict[tuple, torch.Tensor] = field(default_factory=OrderedDict)


class LatentLM(nn.Module):
    def __init__(self, model, tokenizer, latent_dim: int, n_latents: int = 16, prompts: dict | None = None,
                 lora: LoraSettings | None = None):
        super().__init__()
        self.model, self.tokenizer = model, tokenizer  # model: a peft PeftModel, a merged or a bare backbone
        self.merged = False  # the narrator folded into the backbone's weights (merge())
        self.latent_dim, self.n_latents = latent_dim, n_latents
        self.prompts = {**DEFAULT_PROMPTS, **(prompts or {})}
        self.lora = lora or LoraSettings()
        self.hidden = model.get_input_embeddings().embedding_dim
        p = model.get_input_embeddings().weight
        self.projector = LatentProjector(latent_dim, self.hidden, n_latents).to(device=p.device, dtype=p.dtype)
        self.share_prefix = True  # run the prompts' common prefix once (off only to measure what it saves)
        self.cache_prefix = True  # keep a shared prefix's KV between calls (off only to measure it)
        self.cache_scores = True  # label_logprobs() answers a repeated call from memory (off: to measure it)
        self.speculative = True  # greedy() drafts from what it decoded before (off: one token per forward)
        self.max_draft = 16  # most drafted tokens per row and forward (16 and 32 cost the same on Cup)
        self.adaptive_threads = True  # a CPU decode uses fewer threads while other processes are busy
        self.cpu_share = CpuShare()
        self.memory = RuntimeMemory()  # replace it to start afresh (a benchmark row, say)
        self._active: str | None = None  # the adapter in use, as adapter() set it
        self.pad_id = tokenizer.pad_token_id
        self.stop_ids = sorted({tokenizer.eos_token_id, tokenizer.convert_tokens_to_ids("<|im_end|>")} - {None})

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
        return cls(peft_model, tokenizer, latent_dim, lora=lora, **kw)

    @classmethod
    def load(cls, model, tokenizer, latent_dim: int, narrator_dir: Path, projector_path: Path, **kw) -> LatentLM:
        from peft import PeftModel

        peft_model = PeftModel.from_pretrained(model, str(narrator_dir), adapter_name="narrator")
        lora = LoraSettings.from_peft(peft_model.peft_config["narrator"])
        lm = cls(peft_model.eval(), tokenizer, latent_dim, lora=lora, **kw)
        lm.load_projector(projector_path)
        return lm.eval()

    def load_adapter(self, adapter_dir: Path, name: str) -> None:
        """Add a saved peft adapter under `name` (a bare backbone becomes a peft model)."""
        from peft import PeftModel

        if self.has_adapters:
            self.model.load_adapter(str(adapter_dir), adapter_name=name)
        else:
            self.model = PeftModel.from_pretrained(self.model, str(adapter_dir), adapter_name=name)
        self.model.eval()

    def load_projector(self, path: Path) -> None:
        try:
            proj = LatentProjector.from_tensors(load_file(str(path)), self.latent_dim, self.hidden, self.n_latents)
        except ValueError as e:
            raise ValueError(f"{path}: {e}") from None
        self.projector = proj.to(self.device, self.dtype).eval()
        if proj.readout is not None:
            proj.readout.float()  # the probe's wide dot product stays in float32 (LatentProjector.class_posterior)

    def save_projector(self, path: Path) -> None:
        save_file(self.projector.tensors(), str(path))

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

    @property
    def has_adapters(self) -> bool:
        return hasattr(self.model, "peft_config")

    def has_adapter(self, name: str) -> bool:
        return self.has_adapters and name in self.model.peft_config

    def merge(self) -> None:
        """Fold the narrator into the backbone weights for faster serving (the caller checks that
        nothing else needs the unmodified backbone)."""
        self.model.set_adapter("narrator")
        self.model = self.model.merge_and_unload()
        self.merged = True

    @property
    def device(self) -> torch.device:
        return self.projector.weight.device

    @property
    def dtype(self) -> torch.dtype:
        return self.projector.weight.dtype

    # ---------------------------------------------------------------- prompts
    def render(self, user: str, answer_prefix: str = "") -> str:
        messages = [{"role": "system", "content": self.prompts["system"]}, {"role": "user", "content": user}]
        text = self.tokenizer.apply_chat_template(messages, tokenize=False, add_generation_prompt=True)
        return text + answer_prefix

    def encode(self, text: str) -> list[int]:
        return self.tokenizer(text, add_special_tokens=False).input_ids

    def answer_token_ids(self, answer_prefix: str, labels: Sequence[str]) -> list[int]:
        """Token ids of ' A', ' B', ... as they follow the answer prefix; each must be one token."""
        base = self.encode(answer_prefix)
        ids = []
        for label in labels:
            full = self.encode(answer_prefix + " " + label)
            if full[:len(base)] != base or len(full) != len(base) + 1:
                raise ValueError(f"prompts: label {label!r} after {answer_prefix!r} is not a single token")
            ids.append(full[-1])
        return ids

    # ---------------------------------------------------------------- batched forward
    @contextlib.contextmanager
    def adapter(self, name: str):
        """Run with one adapter active ('base' = no adapter)."""
        previous, self._active = self._active, name
        try:
            if not self.has_adapters:  # a bare backbone, or merged: the narrator is the backbone now
                yield
            elif name == "base":
                with self.model.disable_adapter():
                    yield
            else:
                if name not in self.model.peft_config:
                    raise ValueError(f"adapter {name!r} is not loaded (have {sorted(self.model.peft_config)})")
                self.model.set_adapter(name)
                yield
        finally:
            self._active = previous

    def project(self, latents: torch.Tensor) -> torch.Tensor:
        if latents.ndim != 3 or latents.shape[1:] != (self.n_latents, self.latent_dim):
            raise ValueError(f"latents: expected [M,{self.n_latents},{self.latent_dim}], got {list(latents.shape)}")
        return self.projector(latents.to(self.device, self.projector.weight.dtype))

    def batch_inputs(self, seqs: Sequence[Sequence[int]], skip: int, latents: torch.Tensor | None,
                     latent_starts: Sequence[int] | None, projected: bool = False):
        """Left-padded embeddings of seqs[i][skip:], with projected latents spliced in (`projected`:
        `latents` are soft tokens [M, n, H] already); the mask and position ids continue after `skip`
        already-cached prefix tokens."""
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
            soft = latents.to(self.device) if projected else self.project(latents)
            embeds = embeds.masked_scatter(slots[..., None], soft.to(embeds.dtype))
        positions = (skip + mask.cumsum(1) - 1).clamp(min=skip)
        return embeds, mask, positions

    def _prefix_len(self, seqs: Sequence[Sequence[int]], latent_starts: Sequence[int] | None) -> int:
        skip = min(_common_prefix_len(seqs), min(len(s) for s in seqs) - 1) if self.share_prefix else 0
        if latent_starts is not None:
            skip = min(skip, min(latent_starts))  # soft tokens differ per row even where ids agree
        return skip

    def _prefix_cache(self, prefix: Sequence[int], batch: int) -> DynamicCache:
        """A cache holding `prefix` (one prompt's first tokens) for each of `batch` rows. Its key/values
        are computed once and kept (a few, newest first) while the weights, the model object and the
        active adapter stay the same; only without autograd."""
        cache = DynamicCache()
        if not prefix:
            return cache
        keep = self.cache_prefix and not torch.is_grad_enabled()
        key = (*self._state_key(), tuple(prefix)) if keep else None
        layers = self.memory.prefixes.get(key) if keep else None
        if layers is None:
            scratch = DynamicCache()
            self.model(input_ids=torch.tensor([list(prefix)], device=self.device), cache=scratch, use_cache=True)
            layers = [(layer.keys, layer.values) for layer in scratch.layers]
            if keep:
                self.memory.prefixes[key] = layers
                while len(self.memory.prefixes) > 16:
                    self.memory.prefixes.popitem(last=False)
        elif keep:
            self.memory.prefixes.move_to_end(key)
        for i, (k, v) in enumerate(layers):
            cache.update(k.expand(batch, -1, -1, -1), v.expand(batch, -1, -1, -1), i)
        return cache

    def _state_key(self) -> tuple:
        """What a forward's result depends on besides its inputs: the model object, the active adapter
        and the weights (any in-place change of a parameter bumps its version, so stale entries of the
        caches never match)."""
        weights = hash(tuple((id(p), p._version) for p in self.model.parameters()))
        return id(self.model), self._active, getattr(self.model, "active_adapter", None), weights

    def clear_prefix_cache(self) -> None:
        self.memory.prefixes.clear()
        self.memory.scores.clear()

    def prefix_cache_size(self) -> int:
        return len(self.memory.prefixes)

    def _prefill(self, seqs: Sequence[Sequence[int]], latents: torch.Tensor | None = None,
                 latent_starts: Sequence[int] | None = None):
        """Forward the prompts: their common prefix once (batch 1, expanded; its KV kept between
        calls), the rest in one batch. Returns last-position logits [B,V], the cache, the attention
        mask and the last positions."""
        B = len(seqs)
        skip = self._prefix_len(seqs, latent_starts)
        cache = self._prefix_cache(seqs[0][:skip], B)
        embeds, mask, positions = self.batch_inputs(seqs, skip, latents, latent_starts)
        attn = torch.cat([torch.ones(B, skip, dtype=mask.dtype, device=self.device), mask], 1)
        out = self.model(inputs_embeds=embeds, attention_mask=attn, position_ids=positions,
                         cache=cache, use_cache=True, logits_to_keep=1)
        return out.logits[:, -1].float(), cache, attn, positions[:, -1]

    def _causal_lm(self):
        """The transformers causal LM under the peft wrapper (its LoRA layers stay in place)."""
        return self.model.get_base_model() if self.has_adapters else self.model

    def greedy(self, seqs, latents=None, latent_starts=None, max_new_tokens: int = 32,
               projected: bool = False) -> list[str]:
        """Greedy continuations of the prompts (batched; each stops at an end-of-turn token). With
        `speculative`, drafted tokens are checked several at a time (see the module docstring); the
        result is the same token for token, and what was decoded teaches the adapter's DraftTable. On a
        CPU with `adaptive_threads`, it runs on as many of torch's threads as other processes leave
        cores free (CpuShare), and gives the thread count back afterwards."""
        with self._decode_threads():
            return self._greedy(seqs, latents, latent_starts, max_new_tokens, projected)

    def _decode_threads(self):
        adaptive = self.adaptive_threads and self.device.type == "cpu"
        return self.cpu_share.torch_threads() if adaptive else contextlib.nullcontext()

    def _greedy(self, seqs, latents, latent_starts, max_new_tokens: int, projected: bool) -> list[str]:
        table = self.memory.drafts.setdefault(self._active, DraftTable()) if self.speculative else None
        causal = self._causal_lm()
        decoder, head = causal.get_decoder(), causal.get_output_embeddings()
        dev, B = self.device, len(seqs)
        skip = self._prefix_len(seqs, latent_starts)
        cache = self._prefix_cache(seqs[0][:skip], B)
        embeds, mask, positions = self.batch_inputs(seqs, skip, latents, latent_starts, projected)
        stop = set(self.stop_ids)
        out: list[list[int]] = [[] for _ in range(B)]
        done = [False] * B

        def draft(row: list[int]) -> list[int]:
            room = max_new_tokens - len(row) - 1  # the model's own token comes after the drafted ones
            return table.draft(row, min(self.max_draft, room)) if table is not None and room > 0 else []

        def padded(rows: list[list[int]]):
            width = max(len(r) for r in rows)
            ids = torch.full((len(rows), width), self.pad_id, dtype=torch.long)
            valid = torch.zeros(len(rows), width, dtype=mask.dtype)
            for i, r in enumerate(rows):
                ids[i, :len(r)] = torch.tensor(r, dtype=torch.long)
                valid[i, :len(r)] = 1
            return ids.to(dev), valid.to(dev)

        # first forward: the prompts (left-padded) and each row's first draft (right-padded)
        drafts = [draft([]) for _ in range(B)]
        ids, valid = padded(drafts)
        nextpos = (positions[:, -1] + 1).tolist()  # where each row's next cached token goes
        steps = torch.arange(ids.shape[1], device=dev)
        attn = torch.cat([torch.ones(B, skip, dtype=mask.dtype, device=dev), mask], 1)
        hidden = decoder(inputs_embeds=torch.cat([embeds, causal.get_input_embeddings()(ids)], 1),
                         attention_mask=torch.cat([attn, valid], 1),
                         position_ids=torch.cat([positions, positions[:, -1:] + 1 + steps], 1),
                         cache=cache, use_cache=True).last_hidden_state
        first, lead = embeds.shape[1] - 1, 0  # column predicting each row's next token; fed-token columns
        live = list(range(B))  # the unfinished rows, in their order in the batch (finished ones leave it)
        while True:
            r_idx = [b for b, i in enumerate(live) for _ in range(len(drafts[i]) + 1)]
            c_idx = [first + j for i in live for j in range(len(drafts[i]) + 1)]
            picked = head(hidden[torch.tensor(r_idx, device=dev), torch.tensor(c_idx, device=dev)])
            pred_all = picked.float().argmax(-1).tolist()
            keep = torch.zeros(len(live), hidden.shape[1] - first - 1 + lead, dtype=mask.dtype)
            offset = 0
            for b, i in enumerate(live):
                d = drafts[i]
                pred = pred_all[offset:offset + len(d) + 1]
                offset += len(d) + 1
                a = 0  # drafted tokens that are greedy's own choices
                while a < len(d) and d[a] == pred[a] and d[a] not in stop:
                    a += 1
                keep[b, :lead + a] = 1
                nextpos[i] += lead + a
                if table is not None and d:
                    table.record(len(d), a)
                out[i] += d[:a]
                nxt = d[a] if a < len(d) and d[a] == pred[a] else pred[a]  # a drafted stop, or the model's
                if len(out[i]) < max_new_tokens:
                    out[i].append(nxt)
                done[i] = nxt in stop or len(out[i]) >= max_new_tokens
            attn = torch.cat([attn, keep.to(dev)], 1)  # rejected drafts stay in the cache, masked
            still = [b for b, i in enumerate(live) if not done[i]]
            if not still:
                break
            if len(still) < len(live):  # finished rows leave the batch and the cache
                index = torch.tensor(still, device=dev)
                cache.batch_select_indices(index)
                attn, live = attn[index], [live[b] for b in still]
            for i in live:
                drafts[i] = draft(out[i])
            ids, valid = padded([[out[i][-1], *drafts[i]] for i in live])
            steps = torch.arange(ids.shape[1], device=dev)
            hidden = decoder(input_ids=ids, attention_mask=torch.cat([attn, valid], 1),
                             position_ids=torch.tensor([nextpos[i] for i in live], device=dev)[:, None] + steps,
                             cache=cache, use_cache=True).last_hidden_state
            first, lead = 0, 1
        if table is not None:
            for row in out:
                table.add(row)
        texts = []
        for row in out:
            cut = next((i for i, t in enumerate(row) if t in stop), len(row))
            texts.append(self.tokenizer.decode(row[:cut], skip_special_tokens=True).strip())
        return texts

    def label_logprobs(self, seqs: Sequence[Sequence[int]], label_ids: Sequence[int], chunk: int = 48):
        """Log-probabilities of the label tokens (renormalised over the labels) at each prompt's end.
        A call repeating one of the last few (same prompts, labels, weights, adapter) is answered from
        memory."""
        keep = self.cache_scores and not torch.is_grad_enabled()
        key = (*self._state_key(), tuple(map(tuple, seqs)), tuple(label_ids), chunk) if keep else None
        if keep and key in self.memory.scores:
            self.memory.scores.move_to_end(key)
            return self.memory.scores[key].clone()
        outs = []
        for i in range(0, len(seqs), chunk):
            logits = self._prefill(seqs[i:i + chunk])[0]
            outs.append(logits[:, list(label_ids)].log_softmax(-1))
        result = torch.cat(outs).cpu()
        if keep:
            self.memory.scores[key] = result.clone()
            while len(self.memory.scores) > 4:
                self.memory.scores.popitem(last=False)
        return result

    @contextlib.contextmanager
    def inference(self, adapter: str):
        """Eval mode, no autograd, one adapter active; the training mode comes back afterwards."""
        was_training = self.training
        self.eval()
        try:
            with torch.inference_mode(), self.adapter(adapter):
                yield
        finally:
            self.train(was_training)
