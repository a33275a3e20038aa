"""How wrong a model gets when it predicts open loop: k-step errors against the real simulator.

From every start t0 of held-out random-action episodes, the model predicts obs[t0 + 1 .. t0 + K]
from obs[t0] and the recorded actions; the error per horizon k is the MSE over starts and
dimensions (in the model's observation units: flat observations, or simulator states for the
mujoco model) and the mean Euclidean error of the predicted goal position (m).
Shapes: N episodes, T steps, K horizon, D observation, A action, G goal.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from testbed.collect import Collector
from testbed.protocols import Transitions, WorldModel
from testbed.tasks import Task
from testbed.types import Episodes
from world_models.common import episode_transitions
from world_models.rollout import rollout


@dataclass(frozen=True)
class KStepErrors:
    """Open-loop errors by horizon: horizon (K,) = 1..K, obs_mse (K,), goal_err (K,) (nan on goal-less
    tasks), over `starts` start points drawn uniformly. On tasks with an object, the same errors over
    windows in which the object moves (contact: some step moves it more than MOVED) and over windows in
    which it rests (free motion), each with its own count; nan and 0 where there are none."""

    horizon: np.ndarray
    obs_mse: np.ndarray
    goal_err: np.ndarray
    starts: int
    contact_obs_mse: np.ndarray | None = None
    contact_goal_err: np.ndarray | None = None
    contact_starts: int = 0
    free_obs_mse: np.ndarray | None = None
    free_goal_err: np.ndarray | None = None
    free_starts: int = 0


MOVED = 1e-3
"""metres the object must move in one step for a window to count as contact"""


def collect_random(task: Task, episodes: int, seed: int = 0, record_states: bool = False) -> Episodes:
    """`episodes` full episodes of uniformly random actions in [-1, 1] from the real env (in this process)."""
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    rng = np.random.default_rng([seed, 5])
    n_envs = min(episodes, 4)
    with Collector(task, n_envs=n_envs, n_workers=0, seed=seed, record_states=record_states) as c:
        parts = [c.rollout(lambda o: rng.uniform(-1.0, 1.0, (len(o["observation"]), task.act_dim)))
                 for _ in range(math.ceil(episodes / n_envs))]
    fields = [None if parts[0][i] is None else np.concatenate([p[i] for p in parts])[:episodes]
              for i in range(len(parts[0]))]
    return Episodes(*fields)


def model_obs(model: WorldModel, episodes: Episodes) -> np.ndarray:
    """What the model predicts, per step: simulator states for a model with `uses_state`, else the
    flat observations. -> (N, T + 1, D)."""
    if getattr(model, "uses_state", False):
        if episodes.states is None:
            raise ValueError("this model works on simulator states: collect with record_states=True")
        return episodes.states
    return episodes.obs


def transitions(model: WorldModel, episodes: Episodes) -> Transitions:
    """All N * T transitions of the episodes, in the model's observation space, with episode ids 0..N-1."""
    return episode_transitions(model_obs(model, episodes), episodes.actions)


def kstep_errors(model: WorldModel, episodes: Episodes, horizon: int, generator: torch.Generator | None = None,
                 max_starts: int = 2000, seed: int = 0) -> KStepErrors:
    """Open-loop k-step errors, k = 1..horizon, from up to max_starts random starts of the episodes (and,
    on tasks with an object, from up to max_starts contact and free-motion windows each)."""
    obs = model_obs(model, episodes)
    n, t = episodes.actions.shape[:2]
    if not 1 <= horizon <= t:
        raise ValueError(f"horizon must be in 1..{t} (the episode length), got {horizon}")
    ep, t0 = (a.reshape(-1) for a in np.meshgrid(np.arange(n), np.arange(t - horizon + 1), indexing="ij"))
    rng = np.random.default_rng([seed, 6])

    def some(rows: np.ndarray) -> np.ndarray:
        return rows if len(rows) <= max_starts else np.sort(rng.choice(rows, max_starts, replace=False))

    every = some(np.arange(len(ep)))
    obs_mse, goal_err = _errors(model, obs, episodes, ep[every], t0[every], horizon, generator)
    task = getattr(model, "task", None)
    if task is None or task.gripper_slice is None:  # no object to touch: no contact windows
        return KStepErrors(np.arange(1, horizon + 1), obs_mse, goal_err, len(every))
    window = t0[:, None] + np.arange(horizon + 1)
    obj = episodes.achieved[ep[:, None], window][..., :3]  # (S, K + 1, 3)
    moved = np.linalg.norm(np.diff(obj, axis=1), axis=-1).max(1) > MOVED
    split = {}
    for name, rows in (("contact", np.flatnonzero(moved)), ("free", np.flatnonzero(~moved))):
        rows = some(rows)
        errs = _errors(model, obs, episodes, ep[rows], t0[rows], horizon, generator) if len(rows) else \
            (np.full(horizon, np.nan), np.full(horizon, np.nan))
        split |= {f"{name}_obs_mse": errs[0], f"{name}_goal_err": errs[1], f"{name}_starts": len(rows)}
    return KStepErrors(np.arange(1, horizon + 1), obs_mse, goal_err, len(every), **split)


def _errors(model: WorldModel, obs: np.ndarray, episodes: Episodes, ep: np.ndarray, t0: np.ndarray, horizon: int,
            generator: torch.Generator | None) -> tuple[np.ndarray, np.ndarray]:
    """(obs MSE (K,), goal error (K,)) of open-loop rollouts from obs[ep, t0] with the recorded actions."""
    window = t0[:, None] + np.arange(horizon + 1)  # (B, K + 1)
    true = obs[ep[:, None], window]  # (B, K + 1, D)
    acts = episodes.actions[ep[:, None], window[:, :-1]]  # (B, K, A)
    dtype = getattr(model, "dtype", torch.float32)
    with torch.no_grad():
        pred = rollout(model, torch.as_tensor(true[:, 0], dtype=dtype), torch.as_tensor(acts, dtype=dtype),
                       generator).cpu()
        obs_mse = (pred[:, 1:].double() - torch.as_tensor(true[:, 1:], dtype=torch.float64)).square().mean((0, 2))
        if not episodes.achieved.shape[-1]:
            return obs_mse.numpy(), np.full(horizon, np.nan)
        ach_true = torch.as_tensor(episodes.achieved[ep[:, None], window[:, 1:]], dtype=torch.float64)[..., :3]
        ach_pred = model.achieved(pred[:, 1:]).double()[..., :3]
        return obs_mse.numpy(), torch.linalg.vector_norm(ach_pred - ach_true, dim=-1).mean(0).numpy()


def write_csv(errors: KStepErrors, path: Path) -> None:
    """Columns horizon, obs_mse, goal_err, and on tasks with an object contact_/free_ obs_mse and goal_err
    with the windows' counts; one row per horizon."""
    cols = {"obs_mse": errors.obs_mse, "goal_err": errors.goal_err}
    if errors.contact_goal_err is not None:
        cols |= {"contact_obs_mse": errors.contact_obs_mse, "contact_goal_err": errors.contact_goal_err,
                 "free_obs_mse": errors.free_obs_mse, "free_goal_err": errors.free_goal_err}
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["horizon", *cols, *(["contact_starts", "free_starts"] if len(cols) > 2 else [])])
        for i, k in enumerate(errors.horizon):
            counts = [errors.contact_starts, errors.free_starts] if len(cols) > 2 else []
            w.writerow([int(k), *(f"{v[i]:.6g}" for v in cols.values()), *counts])


def plot(errors: KStepErrors, path: Path, title: str) -> None:
    """Two panels over the horizon: observation MSE and goal-position error, log scale."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.5))
    panels = ((axes[0], errors.obs_mse, "observation MSE"), (axes[1], errors.goal_err, "goal error (m)"))
    for ax, values, label in panels:
        ax.plot(errors.horizon, values, marker="o")
        if np.all(np.isfinite(values)) and np.all(values > 0):
            ax.set_yscale("log")
        ax.set_xlabel("open-loop horizon k")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
