"""The contracts that agents, world models, planners and model-based agents plug into.

Shapes: B batch (population x particles when planning), H horizon, D observation (or simulator
state) size, A action size, G goal size. Tensors are float32 torch tensors on the CPU.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any, NamedTuple, Protocol, runtime_checkable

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


class PlanningProblem(Protocol):
    """A TrajectoryCost that also names the problem it scores (world_models.cost.GoalCost), for a planner
    that writes the problem in its own form rather than sampling the closure (casadi's NLP)."""

    start: np.ndarray
    """(D,) the observation planning starts from"""
    goal: np.ndarray
    """(G,) the goal"""
    model: WorldModel
    task: Any
    """the testbed.tasks.Task (its achieved-goal and gripper slices)"""
    shaping: str
    """the planning cost's shaping: none, dense or reach (world_models.cost.CostConfig)"""

    def __call__(self, actions: Tensor) -> Tensor: ...


class Planner(Protocol):
    """Optimises an (H, A) action sequence against a cost; warm-started from its last plan. `failures`
    counts the plans that fell back to the shifted previous one (0 for the sampling planners)."""

    failures: int

    def plan(self, cost: TrajectoryCost) -> np.ndarray:
        """The best sequence found, (H, A) in [-1, 1]. Call `reset()` at an episode start."""
        ...

    def reset(self) -> None: ...


@runtime_checkable
class Agent(Protocol):
    """What the training loop (testbed/loop.py) asks of every learner an AgentSpec makes.

    obs is a batch of goal observations: {"observation": (B, D), "achieved_goal": (B, G), "desired_goal":
    (B, G)} float32, plus "state" (B, S) float64 where the spec says needs_states, and from the collector
    "step" (B,) int, the steps into the episode (0 where one starts: an agent that keeps state per episode,
    as a planner's warm start, restarts it there; absent in a bare predict(obs)). learn() runs epochs on the
    collector until the budget says stop, yielding one EpochStats per epoch; the loop tests, checkpoints
    (state_dict) and logs between them. load_state_dict restores what state_dict gave, exactly enough that a
    resumed run repeats what an uninterrupted one does."""

    def learn(self, collector: Any, budget: Any) -> Iterator[Any]: ...
    def act(self, obs: dict[str, np.ndarray], *, explore: bool) -> np.ndarray: ...
    def state_dict(self) -> dict[str, Any]: ...
    def load_state_dict(self, state: dict[str, Any]) -> None: ...


class Movable(Protocol):
    """An agent whose spec says movable: its networks and updates can run on another device."""

    def to_device(self, device: str) -> None: ...


class StartsFromRun(Protocol):
    """An agent whose spec says starts_from_run: `train --init-from RUN` loads that run's policy into it
    (source: the run's agent name; state: its checkpoint's agent state)."""

    def init_policy(self, source: str, state: dict[str, Any]) -> None: ...
