"""Outcome fields: the typed vocabulary a task's outcome reader produces and task specs test, and the
helpers that word narrations (one of several phrasings, lengths in cm)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class FieldSpec:
    kind: str  # "bool" | "float" | "enum"
    doc: str
    choices: tuple[str, ...] = ()

    def check(self, value) -> bool:
        """Whether value is a valid value of this field (used on rule constants)."""
        if self.kind == "bool":
            return isinstance(value, bool)
        if self.kind == "float":
            return isinstance(value, int | float) and not isinstance(value, bool)
        return value in self.choices


def phrase(templates: list[str], rng: np.random.Generator | None, **values) -> str:
    """One of several equivalent phrasings, so narrations vary in wording but not in meaning; without an
    rng the canonical (first) one, which narrators learn: a narrator cannot tell from the latents which
    wording a random draw picked, so varied targets only teach it the most common opening words."""
    index = 0 if rng is None else int(rng.integers(len(templates)))
    return templates[index].format(**values)


def cm(metres: float) -> int:
    return max(0, round(metres * 100))
