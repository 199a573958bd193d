"""An OpenAI-compatible chat-completions endpoint (vLLM, llama.cpp server, TGI, ...) as verifier
(KINDS "openai"). choose() reads the answer letter's top_logprobs when the server returns them and
falls back to the letter in the text; judge() likewise with Yes/No."""

from __future__ import annotations

import os
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor

import torch
import torch.nn.functional as F

from models.lm_runtime import DEFAULT_PROMPTS
from models.verifiers import (
    LABELS,
    Items,
    Verifier,
    VerifierContext,
    VerifierError,
    VerifierSpec,
    VerifierSpecError,
    check_options,
)


class ChatVerifier(Verifier):
    def __init__(self, base_url: str, model: str, api_key: str | None = None, timeout_s: float = 30.0,
                 prompts: dict | None = None, max_workers: int = 8):
        import httpx

        self.model, self.prompts = model, {**DEFAULT_PROMPTS, **(prompts or {})}
        headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self.client = httpx.Client(base_url=base_url.rstrip("/"), headers=headers, timeout=timeout_s)
        self.max_workers = max_workers

    def _ask(self, user: str, max_tokens: int) -> tuple[str, dict[str, float]]:
        body = {"model": self.model, "temperature": 0, "max_tokens": max_tokens, "logprobs": True, "top_logprobs": 20,
                "messages": [{"role": "system", "content": self.prompts["system"]},
                             {"role": "user", "content": user}]}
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
        # the first word that is a label: option letters as written ("The answer is B.", not the
        # article in "a cup"), words (Yes / No) in any case
        for w in (w.strip(".:),;!\"'") for w in text.split()):
            for i, label in enumerate(labels):
                if w == label or (len(label) > 1 and w.upper() == label.upper()):
                    return F.one_hot(torch.tensor(i), len(labels)).float()
        raise VerifierError(f"verifier answered {text!r}, expected one of {list(labels)}")

    def choose_many(self, items: Items, calibrate: str | None = None) -> list[torch.Tensor]:
        """One question per item, listing the options; `calibrate` does not apply."""
        def one(item):
            task, narrations = item
            check_options(task, narrations)
            options = "\n".join(f"{LABELS[i]}. {n.strip()}" for i, n in enumerate(narrations))
            prompt = self.prompts["choose"].format(task=task, options=options)
            text, first = self._ask(prompt + " Answer with the letter only.", 8)  # room for "The answer is B"
            return self._distribution(text, first, LABELS[:len(narrations)])

        with ThreadPoolExecutor(self.max_workers) as pool:
            return list(pool.map(one, items))

    def judge_many(self, items: Items) -> list[torch.Tensor]:
        return [self._judge(task, narrations) for task, narrations in items]

    def _judge(self, task: str, narrations: Sequence[str]) -> torch.Tensor:
        check_options(task, narrations)

        def one(n):
            prompt = self.prompts["judge"].format(task=task, narration=n)
            text, first = self._ask(prompt + " Answer Yes or No.", 3)
            return self._distribution(text, first, ("YES", "NO"))[0]

        with ThreadPoolExecutor(self.max_workers) as pool:
            return torch.stack(list(pool.map(one, narrations)))


def build(spec: VerifierSpec, context: VerifierContext) -> ChatVerifier:
    missing = [k for k in ("base_url", "model") if not getattr(spec, k)]
    if missing:
        raise VerifierSpecError(f"verifier.{missing[0]}: required for an 'openai' verifier")
    key = os.environ.get(spec.api_key_env) if spec.api_key_env else None
    return ChatVerifier(spec.base_url, spec.model, key, spec.timeout_s, context.lm.prompts)
