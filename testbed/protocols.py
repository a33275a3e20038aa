"""The contracts that world models, planners and model-based agents plug into.

Shapes: B batch (population x particles when planning), H horizon, D observation (or simulator
state) size, A action size, G goal size. Tensors are float32 torch tensors on the CPU.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple, Protocol

import numpy as np
from torch import Tensor


class Transitions(NamedTuple):
    """N transitions for fitting a dynamics model: obs (N, D), action (N, A), next_obs (N, D), and
    optionally the episode each came from, episode (N,) int: ids that stay the same as data grows, so a
    model can hold whole episodes out of training, the same ones at every refit."""

    obs: np.ndarray
    action: np.ndarray
    next_obs: np.ndarray
    episode: np.ndarray | None = None


@dataclass(frozen=True)
class FitStats:
    """What one fit reports: epochs run (early stopping may end it sooner), final train loss,
    best held-out validation loss, and the held-out one-step MSE in observation units: over all dims,
    and per observation dim (D,) where the model reports it (else empty)."""

    epochs: int
    train_loss: float
    val_loss: float
    val_mse: float
    val_mse_dims: tuple[float, ...] = ()


class WorldModel(Protocol):
    """A dynamics model over a task's flat observation (or the simulator state, for the ground truth).

    `step` is batched; stochastic models draw from `generator`. `achieved` reads the achieved goal
    out of a (predicted) observation, so the planning cost can use the task's own reward.
    """

    def fit(self, data: Transitions) -> FitStats: ...

    def step(self, obs: Tensor, action: Tensor, generator: object | None = None) -> Tensor:
        """(B, D), (B, A) -> next (B, D)."""
        ...

    def achieved(self, obs: Tensor) -> Tensor:
        """(..., D) -> (..., G)."""
        ...


TrajectoryCost = Callable[[Tensor], Tensor]
"""Cost of action sequences, lower is better: (B, H, A) in [-1, 1] -> (B,). A closure over the
current observation, goal and model; every sampling planner sees only this."""


class Planner(Protocol):
    """Optimises an (H, A) action sequence against a cost; warm-started from its last plan."""

    def plan(self, cost: TrajectoryCost) -> np.ndarray:
        """The best sequence found, (H, A) in [-1, 1]. Call `reset()` at an episode start."""
        ...

    def reset(self) -> None: ...
