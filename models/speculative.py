"""Drafts for LatentLM's speculative greedy decoding (models/lm_runtime.py): an n-gram index of what
the LM decoded before proposes the next tokens, which one forward then checks."""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Sequence


class DraftTable:
    """Token sequences an LM decoded, as an n-gram index that drafts continuations for speculative
    greedy decoding: the next token after the longest (up to max_n) matching suffix of what a row has
    so far (at least two tokens of it, START included), chained. START stands before every sequence,
    so openings are drafted too. Holds at most `capacity` distinct sequences (the oldest are forgotten
    first). Drafts only decide how much work a decode does, never what it returns; where they are
    mostly rejected (an LM that does not repeat itself) they shrink to `low_draft` tokens, so that
    checking them costs little."""

    START = -1

    def __init__(self, max_n: int = 8, capacity: int = 1024, min_n: int = 2, low_draft: int = 2):
        self.max_n, self.capacity, self.min_n, self.low_draft = max_n, capacity, min_n, low_draft
        self._next: dict[tuple[int, ...], dict[int, int]] = {}  # n-gram -> {next token: count}
        self._seqs: OrderedDict[tuple[int, ...], None] = OrderedDict()
        self._lock = threading.Lock()
        self.drafted = self.accepted = 0  # drafted tokens checked, and how many were right (recent)

    @property
    def acceptance(self) -> float:
        return self.accepted / self.drafted if self.drafted else 1.0

    def record(self, drafted: int, accepted: int) -> None:
        with self._lock:
            self.drafted += drafted
            self.accepted += accepted
            if self.drafted > 4096:  # recent behaviour counts
                self.drafted, self.accepted = self.drafted // 2, self.accepted // 2

    def __len__(self) -> int:
        return len(self._seqs)

    def _grams(self, seq: tuple[int, ...]):
        for end in range(1, len(seq)):
            for n in range(1, min(self.max_n, end) + 1):
                yield seq[end - n:end], seq[end]

    def add(self, tokens: Sequence[int]) -> None:
        seq = (self.START, *tokens)
        with self._lock:
            if seq in self._seqs:
                self._seqs.move_to_end(seq)
                return
            self._seqs[seq] = None
            for gram, nxt in self._grams(seq):
                counts = self._next.setdefault(gram, {})
                counts[nxt] = counts.get(nxt, 0) + 1
            while len(self._seqs) > self.capacity:
                old, _ = self._seqs.popitem(last=False)
                for gram, nxt in self._grams(old):
                    counts = self._next[gram]
                    counts[nxt] -= 1
                    if not counts[nxt]:
                        del counts[nxt]
                    if not counts:
                        del self._next[gram]

    def draft(self, generated: Sequence[int], k: int) -> list[int]:
        """Up to k tokens likely to follow `generated` (empty when nothing matches)."""
        ctx, out = [self.START, *generated], []
        if self.drafted >= 256 and self.acceptance < 0.2:
            k = min(k, self.low_draft)
        with self._lock:
            while len(out) < k:
                for n in range(min(self.max_n, len(ctx)), min(self.min_n, len(ctx)) - 1, -1):
                    counts = self._next.get(tuple(ctx[-n:]))
                    if counts:
                        nxt = max(counts, key=counts.__getitem__)
                        break
                else:
                    break
                out.append(nxt)
                ctx.append(nxt)
        return out
