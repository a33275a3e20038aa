"""Pieces the learned models share: input/target arrays from Transitions, splits, activations, errors.

Shapes: N transitions, D observation size, A action size. Learned models see the input
x = concat(obs, clip(action, -1, 1)) (N, D+A) and predict the delta y = next_obs - obs (N, D).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor, nn

from testbed.protocols import FitStats, Transitions
from testbed.tasks import Task


class NotFittedError(ValueError):
    """A model was stepped or queried before `fit` gave it weights."""


def require_fitted(fitted: bool, name: str) -> None:
    if not fitted:
        raise NotFittedError(f"{name} is not fitted yet: call fit(transitions) before step/predict")


ACTIVATIONS: dict[str, type[nn.Module]] = {"silu": nn.SiLU, "relu": nn.ReLU, "tanh": nn.Tanh}
"""Hidden-layer activations by name (silu is PETS' swish)."""


def transition_arrays(data: Transitions, obs_dim: int, act_dim: int) -> tuple[Tensor, Tensor]:
    """Checked float32 tensors: inputs x = (obs, clipped action) (N, D+A), targets y = next - obs (N, D)."""
    obs, action, nxt = (np.asarray(a, np.float64) for a in data[:3])
    n = obs.shape[0] if obs.ndim == 2 else -1
    if obs.shape != (n, obs_dim) or nxt.shape != (n, obs_dim) or action.shape != (n, act_dim):
        raise ValueError(f"transitions must be obs (N, {obs_dim}), action (N, {act_dim}), next_obs (N, {obs_dim}); "
                         f"got {obs.shape}, {action.shape}, {nxt.shape}")
    if n < 2:
        raise ValueError(f"need at least 2 transitions to fit a model, got {n}")
    if not (np.isfinite(obs).all() and np.isfinite(action).all() and np.isfinite(nxt).all()):
        raise ValueError("transitions contain NaN or inf")
    x = np.concatenate([obs, np.clip(action, -1.0, 1.0)], axis=1)
    return torch.as_tensor(x, dtype=torch.float32), torch.as_tensor(nxt - obs, dtype=torch.float32)


CPU = torch.device("cpu")


def model_device(model: object) -> torch.device:
    """Where a world model's tensors live (`model.device`; the CPU for a model without one)."""
    return getattr(model, "device", CPU)


def model_inputs(obs: Tensor, action: Tensor, obs_dim: int, act_dim: int, dtype: torch.dtype,
                 device: torch.device = CPU) -> Tensor:
    """concat(obs, clip(action, -1, 1)) as `dtype` on `device`. (B, D), (B, A) -> (B, D+A)."""
    if obs.ndim != 2 or obs.shape[1] != obs_dim or action.shape != (obs.shape[0], act_dim):
        raise ValueError(f"step expects obs (B, {obs_dim}) and action (B, {act_dim}); "
                         f"got {tuple(obs.shape)} and {tuple(action.shape)}")
    return torch.cat([obs.to(device, dtype), action.to(device, dtype).clamp(-1.0, 1.0)], dim=1)


def episode_transitions(obs: np.ndarray, actions: np.ndarray) -> Transitions:
    """The N * T transitions of N whole episodes, obs (N, T+1, D) and actions (N, T, A), with episode ids
    0..N-1 in the order given (keep the order stable as data grow: the held-out split keys on the ids)."""
    (n, t), d, a = actions.shape[:2], obs.shape[-1], actions.shape[-1]
    return Transitions(obs[:, :-1].reshape(-1, d), actions.reshape(-1, a), obs[:, 1:].reshape(-1, d),
                       np.repeat(np.arange(n), t))


def split_data(data: Transitions, val_fraction: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Train and validation row indices: by whole episodes when data.episode is given (held_out), else
    a random split by transition (data without episodes, e.g. toy systems)."""
    if data.episode is None:
        return split(len(data.obs), val_fraction, rng)
    val = held_out(np.asarray(data.episode), val_fraction)
    return np.flatnonzero(~val), np.flatnonzero(val)


def held_out(episode: np.ndarray, val_fraction: float) -> np.ndarray:
    """Which rows validate: those of every k-th episode (k = round(1 / val_fraction); ids 1, k+1, 2k+1, ...).
    A rule on the id alone, so an episode is on one side only, and the same side at every refit: nothing
    validated on is ever trained on later. Episode 0 always trains. (N,) int -> (N,) bool."""
    if val_fraction <= 0:
        return np.zeros(episode.shape, bool)
    return episode % max(2, round(1.0 / val_fraction)) == 1


def split(n: int, val_fraction: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A random train/validation split of range(n); validation gets max(1, round(n * val_fraction))
    points when val_fraction > 0 (never all of them), else it is empty."""
    perm = rng.permutation(n)
    n_val = 0 if val_fraction <= 0 else min(n - 1, max(1, int(round(n * val_fraction))))
    return perm[n_val:], perm[:n_val]


def achieved_of(task: Task | None, obs: Tensor) -> Tensor:
    """The achieved goal inside a (predicted) flat observation, via task.achieved_slice. (..., D) -> (..., G)."""
    if task is None:
        raise ValueError("this model was built from dims, not a task: it has no achieved goal")
    lo, hi = task.achieved_slice
    return obs[..., lo:hi]


def part_errors(task: Task, stats: FitStats) -> dict[str, float]:
    """The held-out one-step MSE of the parts the planning cost reads, beside the all-dims figure (which
    can hide a part the model gets wrong): model_val_mse_goal over the achieved goal's dims, and on tasks
    with an object model_val_mse_gripper over the gripper's. Empty where the model has no per-dim figures."""
    dims = np.asarray(stats.val_mse_dims)
    if dims.size != task.obs_dim:
        return {}
    out = {"model_val_mse_goal": float(dims[slice(*task.achieved_slice)].mean())}
    if task.gripper_slice is not None:
        out["model_val_mse_gripper"] = float(dims[slice(*task.gripper_slice)].mean())
    return out


def require_gripper(task: Task | None) -> None:
    """ValueError for a model without a task, or a task without an object for a gripper to reach."""
    if task is None or task.gripper_slice is None:
        raise ValueError(f"{getattr(task, 'name', 'this model')} has no gripper to reach an object with")


def gripper_of(task: Task | None, obs: Tensor) -> Tensor:
    """The gripper's position inside a (predicted) flat observation, via task.gripper_slice. (..., D) -> (..., 3)."""
    require_gripper(task)
    lo, hi = task.gripper_slice
    return obs[..., lo:hi]


def step_grad(*tensors: Tensor) -> bool:
    """Build an autograd graph through a model step only when an input asks for gradients."""
    return torch.is_grad_enabled() and any(t.requires_grad for t in tensors)
