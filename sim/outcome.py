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


def phrase(templates: list[str], rng: np.random.Generator, **values) -> str:
    """One of several equivalent phrasings, so narrations vary in wording but not in meaning."""
    return templates[int(rng.integers(len(templates)))].format(**values)


def cm(metres: float) -> int:
    return max(0, round(metres * 100))
