"""Open-loop rollouts of a world model over batches of action sequences."""

from __future__ import annotations

import torch
from torch import Tensor

from testbed.protocols import WorldModel
from world_models.common import model_device


def rollout(model: WorldModel, obs0: Tensor, actions: Tensor, generator: torch.Generator | None = None) -> Tensor:
    """Predicted observations from obs0 under the action sequences.

    obs0 (B, D), actions (B, H, A) -> obs (B, H + 1, D), obs[:, 0] = obs0, in the model's dtype
    (`model.dtype`, float32 when it has none) and on its device. Stochastic models draw from `generator`.
    """
    if obs0.ndim != 2 or actions.ndim != 3 or actions.shape[0] != obs0.shape[0]:
        raise ValueError(f"rollout expects obs0 (B, D) and actions (B, H, A); got {tuple(obs0.shape)}, "
                         f"{tuple(actions.shape)}")
    dtype, device = getattr(model, "dtype", torch.float32), model_device(model)
    obs, actions = [obs0.to(device, dtype)], actions.to(device, dtype)
    for t in range(actions.shape[1]):
        obs.append(model.step(obs[-1], actions[:, t], generator))
    return torch.stack(obs, dim=1)
