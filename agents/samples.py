"""What an off-policy update learns from (`Sample`, its `TDTerm`s) and what it hands on (`Updated`).

agents/offpolicy.py's one update reads these; a recipe (her_bc, ddpgfd, rlpd) builds a Sample in its
`sample_batch` and reads an Updated in its `after_update`. N rows, D observation, A action.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from testbed.types import Batch


class TDTerm(NamedTuple):
    """A further TD target of a Sample's rows, towards the same goals: reward (N,) (e.g. an n-step return),
    next_obs (N, D) the observation it bootstraps from, discount (N,) of that value, and the weight of its
    squared error in the critic loss (the batch's own target weighs 1)."""

    reward: np.ndarray
    next_obs: np.ndarray
    discount: np.ndarray
    weight: float


class Sample(NamedTuple):
    """What one update learns from: N rows.

    batch: the transitions; its reward and next_obs make the first TD target, reward + discount * V(next_obs)
    discount: of that target, gamma or per row (N,) (n-step returns)
    weights: importance weights (N,) of the rows' squared TD errors, or None (all 1)
    more: further TD targets of the same rows, each weighted in the critic loss (ddpgfd's n-step loss)
    slots: the rows' places in the replay (N,), handed on to `after_update` (priorities), or None
    floor: the rows' reference values (N,), their stored episodes' returns towards their goals, under which the
        conservative term does not push the actor's action's value (conservative_floor, Cal-QL), or None
    """

    batch: Batch
    discount: float | np.ndarray
    weights: np.ndarray | None = None
    more: tuple[TDTerm, ...] = ()
    slots: np.ndarray | None = None
    floor: np.ndarray | None = None


def joined(a: np.ndarray | None, b: np.ndarray | None) -> np.ndarray | None:
    """Two parts' per-row arrays (N,), (M,) as one (N + M,), or None where the parts have none."""
    return None if a is None or b is None else np.concatenate([a, b])


class Updated(NamedTuple):
    """What `after_update` sees of an update's N rows: the Sample's slots (N,) or None; td (N,) the first
    critic's error Q(x, a) - y of the first target, before the critic's step; action_grad (N, A) dQ/da of the
    first critic, after its step, at the actor's deterministic actions (before the actor's step), or None
    unless the agent's `wants_action_grad`. Tensors are detached."""

    slots: np.ndarray | None
    td: torch.Tensor
    action_grad: torch.Tensor | None
