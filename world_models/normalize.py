"""Per-feature standardisation of model inputs and targets, fitted once on a data set (torch)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor


@dataclass(frozen=True)
class Standardizer:
    """z = (x - mean) / std per feature; mean, std: (dim,). std is floored when fitted, so a
    (nearly) constant feature maps to about 0 instead of blowing up."""

    mean: Tensor
    std: Tensor

    @classmethod
    def fit(cls, x: Tensor, min_std: float = 1e-6) -> Standardizer:
        """Mean and std over the rows of x (N, dim); std floored at min_std."""
        x = x.reshape(-1, x.shape[-1])
        mean = x.mean(0)
        std = x.std(0, unbiased=False).clamp_min(min_std) if x.shape[0] > 1 else torch.full_like(mean, 1.0)
        return cls(mean.detach().clone(), std.detach().clone())

    @classmethod
    def identity(cls, dim: int, dtype: torch.dtype = torch.float32) -> Standardizer:
        return cls(torch.zeros(dim, dtype=dtype), torch.ones(dim, dtype=dtype))

    @property
    def dim(self) -> int:
        return int(self.mean.shape[0])

    def __call__(self, x: Tensor) -> Tensor:
        """(..., dim) -> (..., dim) standardised."""
        return (x - self.mean) / self.std

    def inverse(self, z: Tensor) -> Tensor:
        """(..., dim) standardised -> (..., dim) in data units."""
        return z * self.std + self.mean

    def inverse_var(self, var_z: Tensor) -> Tensor:
        """A variance in standardised units, (..., dim), back in squared data units."""
        return var_z * self.std.square()

    def to(self, dtype: torch.dtype) -> Standardizer:
        return Standardizer(self.mean.to(dtype), self.std.to(dtype))

    def state_dict(self) -> dict[str, Any]:
        return {"mean": self.mean.clone(), "std": self.std.clone()}

    @classmethod
    def from_state_dict(cls, state: dict[str, Any]) -> Standardizer:
        return cls(torch.as_tensor(state["mean"]), torch.as_tensor(state["std"]))
