"""The task reward in torch, equal to `Task.reward` (and so to the env's compute_reward), batched.

Used by the planning cost on predicted achieved goals. Shapes: (..., G) x (..., G) -> (...).
"""

from __future__ import annotations

import torch
from torch import Tensor

from testbed.tasks import Task


def _quat_mul(q: Tensor, r: Tensor) -> Tensor:
    """Hamilton product of quaternions (w, x, y, z). (..., 4) x (..., 4) -> (..., 4)."""
    w0, x0, y0, z0 = q.unbind(-1)
    w1, x1, y1, z1 = r.unbind(-1)
    return torch.stack([
        w0 * w1 - x0 * x1 - y0 * y1 - z0 * z1,
        w0 * x1 + x0 * w1 + y0 * z1 - z0 * y1,
        w0 * y1 - x0 * z1 + y0 * w1 + z0 * x1,
        w0 * z1 + x0 * y1 - y0 * x1 + z0 * w1,
    ], dim=-1)


def hand_distances(achieved: Tensor, desired: Tensor, task: Task | None = None) -> tuple[Tensor, Tensor]:
    """Position (m) and rotation (rad) distances of object poses xyz + quat, as `task` counts them (the
    Rotate tasks ignore the position, the Pen tasks the z Euler angle). (..., 7) x (..., 7) -> (...), (...)."""
    if task is not None and task.ignore_z_rotation:  # Euler round trips: numpy's, no gradient needed here
        d_pos, d_rot = task.pose_distances(achieved.detach().cpu().double().numpy(),
                                           desired.detach().cpu().double().numpy())
        return (torch.as_tensor(d_pos, dtype=achieved.dtype, device=achieved.device),
                torch.as_tensor(d_rot, dtype=achieved.dtype, device=achieved.device))
    d_pos = torch.linalg.vector_norm(achieved[..., :3] - desired[..., :3], dim=-1)
    if task is not None and task.ignore_position:
        d_pos = torch.zeros_like(d_pos)
    conj = desired[..., 3:] * torch.tensor([1.0, -1.0, -1.0, -1.0], dtype=desired.dtype, device=desired.device)
    w = _quat_mul(achieved[..., 3:], conj)[..., 0]
    return d_pos, 2.0 * torch.arccos(w.clamp(-1.0, 1.0))


def require_goals(task: Task) -> None:
    """UserError for a task without goals (dm-control), whose reward only the env knows."""
    if task.goal_dim == 0:
        from testbed.errors import UserError

        raise UserError(f"task {task.name!r} has no goals: its reward comes from the env, not from goals")


def goal_distance(task: Task, achieved: Tensor, desired: Tensor) -> Tensor:
    """What the dense reward negates: Fetch the Euclidean distance, Hand 10 * d_pos + d_rot. -> (...)."""
    require_goals(task)
    if task.pose_goal:
        d_pos, d_rot = hand_distances(achieved, desired, task)
        return 10.0 * d_pos + d_rot
    return torch.linalg.vector_norm(achieved - desired, dim=-1)


def success(task: Task, achieved: Tensor, desired: Tensor) -> Tensor:
    """1.0 where the goal is reached, as Task.success. -> (...) in achieved's dtype."""
    require_goals(task)
    if task.pose_goal:
        d_pos, d_rot = hand_distances(achieved, desired, task)
        ok = (d_pos < task.distance_threshold) & (d_rot < task.rotation_threshold)
    elif task.family == "hand":
        ok = torch.linalg.vector_norm(achieved - desired, dim=-1) < task.distance_threshold
    else:
        ok = torch.linalg.vector_norm(achieved - desired, dim=-1) <= task.distance_threshold
    return ok.to(achieved.dtype)


def reward(task: Task, achieved: Tensor, desired: Tensor) -> Tensor:
    """The task's reward: sparse success - 1, dense minus goal_distance. (..., G) x (..., G) -> (...)."""
    if task.reward_type == "sparse":
        return success(task, achieved, desired) - 1.0
    return -goal_distance(task, achieved, desired)
