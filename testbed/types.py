"""Data that crosses a seam: frozen dataclasses and NamedTuples with their shapes."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

Obs = Mapping[str, np.ndarray]
"""A batched goal observation: observation (B, D), achieved_goal (B, G), desired_goal (B, G)."""


class Starts(NamedTuple):
    """Where a rollout's episodes start instead of a plain reset: on (B,) bool, which envs; states (B, S) the
    MuJoCo integration states to restore there (mj_setState); goals (B, G) the goals to pursue from them."""

    on: np.ndarray
    states: np.ndarray
    goals: np.ndarray


class Episodes(NamedTuple):
    """B complete episodes of horizon T, as the collector returns them.

    obs (B, T+1, D), achieved (B, T+1, G), desired (B, T, G), actions (B, T, A),
    rewards (B, T), success (B, T) (the env's is_success after each step),
    seeds (B,) the reset seed of each episode, states (B, T+1, S) the MuJoCo integration state
    (mj_getState) before each step and after the last, when the collector records it, else None;
    labels (B, T, A) the expert's own actions where the executed `actions` carried noise (demos collected
    DART-style), else None.
    """

    obs: np.ndarray
    achieved: np.ndarray
    desired: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    success: np.ndarray
    seeds: np.ndarray
    states: np.ndarray | None = None
    labels: np.ndarray | None = None

    @property
    def n_steps(self) -> int:
        return int(self.actions.shape[0] * self.actions.shape[1])


class Batch(NamedTuple):
    """N transitions sampled from a replay: obs (N, D), achieved (N, G), goal (N, G), action (N, A),
    reward (N,), next_obs (N, D), next_achieved (N, G), hindsight (N,) bool: the goal is the achieved goal
    of a later step of the row's own episode (a HER relabel), so that episode reached it. Episodes never
    terminate inside the horizon (timeouts are truncations), so there is no done flag."""

    obs: np.ndarray
    achieved: np.ndarray
    goal: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    next_obs: np.ndarray
    next_achieved: np.ndarray
    hindsight: np.ndarray


@dataclass(frozen=True)
class Budget:
    """How long to learn: stop at the first epoch end at or past `epochs` or `env_steps`, or (when `success`
    is given) at the first epoch whose test success is >= `success`."""

    epochs: int | None = None
    """stop at the first epoch end at or past this many epochs"""
    env_steps: int | None = None
    """stop at the first epoch end at or past this many env steps"""
    success: float | None = None
    """also stop at the first epoch whose test success is >= this (`--until`)"""
    eval_every: int | None = None
    """test at the first epoch end at or past every multiple of this many env steps (and at the last epoch);
    None: after every epoch. Epochs that spend no env steps (bc) test every epoch"""

    def met(self, test_success: float) -> bool:
        """Whether an epoch's test success ends the run early (`--until`)."""
        return self.success is not None and test_success >= self.success

    def due(self, env_steps: int, last_tested: int) -> bool:
        """Whether the epoch ending at env_steps tests, the previous test having been at last_tested env steps
        (0 if none): every epoch without eval_every, else once env_steps reaches the next multiple of it."""
        if self.eval_every is None or env_steps == 0:
            return True
        return env_steps >= (last_tested // self.eval_every + 1) * self.eval_every

    def reached(self, epoch: int, env_steps: int) -> bool:
        return (self.epochs is not None and epoch >= self.epochs) or (
            self.env_steps is not None and env_steps >= self.env_steps
        )


@dataclass(frozen=True)
class EpochStats:
    """What an agent reports at the end of one epoch of learning.

    epoch counts from 1; env_steps is the total of training steps so far (test episodes excluded);
    train_success_rate is the success at the end of the epoch's training episodes;
    losses holds scalar diagnostics by name (critic_loss, actor_loss, ...).
    """

    epoch: int
    env_steps: int
    train_success_rate: float
    train_return: float
    losses: dict[str, float] = field(default_factory=dict)
