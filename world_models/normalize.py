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

    def to(self, where: torch.dtype | torch.device) -> Standardizer:
        """The same standardiser in another dtype or on another device."""
        return Standardizer(self.mean.to(where), self.std.to(where))

    def state_dict(self) -> dict[str, Any]:
        return {"mean": self.mean.clone(), "std": self.std.clone()}

    @classmethod
    def from_state_dict(cls, state: dict[str, Any]) -> Standardizer:
        return cls(torch.as_tensor(state["mean"]), torch.as_tensor(state["std"]))


@torch.no_grad()
def carry_over(first_w: Tensor, first_b: Tensor, last_w: Tensor, last_b: Tensor, old_x: Standardizer,
               new_x: Standardizer, old_y: Standardizer, new_y: Standardizer) -> Tensor:
    """Rewrite, in place, a network's first and last affine layers (as z @ w + b) so that under the new
    input and target standardisers it computes exactly the function, in data units, it computed under
    the old ones: a warm start after a refit of the standardisers then starts from the model it had.

    first_w (..., X, H), first_b (..., H) or (..., 1, H); last_w (..., H, Y'), last_b likewise, whose first
    Y = new_y.dim columns are the standardised target. Returns the shift to add to standardised
    log-variances, 2 log(old std / new std) (Y,), for a network that also predicts them."""
    # input: z_old = (x - m_old) / s_old = z_new * s_new / s_old + (m_new - m_old) / s_old
    shift = (new_x.mean - old_x.mean) / old_x.std
    first_b += torch.einsum("x,...xh->...h", shift, first_w).reshape(first_b.shape)
    first_w *= (new_x.std / old_x.std)[:, None]
    # target: y = z_old * s_old + m_old = z_new * s_new + m_new
    y = new_y.dim
    scale = old_y.std / new_y.std
    last_w[..., :y] *= scale
    last_b[..., :y] = (last_b[..., :y] * old_y.std + old_y.mean - new_y.mean) / new_y.std
    return 2.0 * scale.log()
