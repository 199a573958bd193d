"""Min-max scaling of proprio and actions to [-1, 1]; the statistics travel with the weights."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

# A dimension that never moved in the data (e.g. a fixed quaternion component) keeps unit scale
# instead of dividing by ~0.
_MIN_RANGE = 1e-6


@dataclass
class MinMax:
    low: list[float]
    high: list[float]

    @classmethod
    def identity(cls, dim: int) -> MinMax:
        return cls([-1.0] * dim, [1.0] * dim)

    @classmethod
    def fit(cls, values: np.ndarray) -> MinMax:
        flat = np.asarray(values, dtype=np.float64).reshape(-1, np.shape(values)[-1])
        return cls(flat.min(0).tolist(), flat.max(0).tolist())

    @property
    def dim(self) -> int:
        return len(self.low)

    def _params(self, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        low = torch.tensor(self.low, dtype=like.dtype, device=like.device)
        span = torch.tensor(self.high, dtype=like.dtype, device=like.device) - low
        flat = span.abs() < _MIN_RANGE
        # centre a constant dimension on 0 with unit scale
        return torch.where(flat, low - 1, low), torch.where(flat, torch.full_like(span, 2.0), span)

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        low, span = self._params(x)
        return 2 * (x - low) / span - 1

    def denormalize(self, x: torch.Tensor) -> torch.Tensor:
        low, span = self._params(x)
        return (x + 1) / 2 * span + low

    def to_json(self) -> dict:
        return {"low": self.low, "high": self.high}

    @classmethod
    def from_json(cls, d: dict, dim: int, what: str) -> MinMax:
        low, high = d.get("low"), d.get("high")
        if not (isinstance(low, list) and isinstance(high, list) and len(low) == len(high) == dim):
            raise ValueError(f"normalisation stats for {what} must be two lists of {dim} numbers")
        if not all(np.isfinite(v) for v in low + high):
            raise ValueError(f"normalisation stats for {what} contain NaN or Inf")
        return cls([float(v) for v in low], [float(v) for v in high])
