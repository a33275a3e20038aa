"""Scripted closed-loop experts for the Fetch tasks: state machines on the observation only.

Fetch observation (25): grip_pos 0:3, object_pos 3:6, object_rel_pos 6:9 (object - grip),
gripper_state 9:11 (finger openings, 0 = shut, ~0.05 each = open), object_rot 11:14, object_velp 14:17,
object_velr 17:20, grip_velp 20:23, gripper_vel 23:25. FetchReach (10): grip_pos 0:3, ...
Actions: (dx, dy, dz) in units of 5 cm per step, clipped to [-1, 1], then the gripper (+1 open, -1 close).
Every expert is batched: obs leaves (B, ...) -> actions (B, 4).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from testbed.errors import UserError
from testbed.types import Obs

GAIN = 10.0  # action units per metre of error: one step covers at most a fifth of the error... x 0.05 m
BLOCK = 0.025  # half-size of the Fetch object
LATERAL = 0.03  # how far off the push line the fingers may be while pushing
STOP = 0.025  # object this close to the goal (m): hold still
PUSH_STEP = 0.02  # how far ahead of the object's back face the fingers aim while pushing


def _move(grip: np.ndarray, target: np.ndarray, gain: float = GAIN) -> np.ndarray:
    """(B, 3) position commands towards target."""
    return np.clip(gain * (target - grip), -1.0, 1.0)


def reach(obs: Obs) -> np.ndarray:
    o, g = obs["observation"], obs["desired_goal"]
    return np.concatenate([_move(o[:, :3], g), np.zeros((len(o), 1))], axis=1)


def pick_and_place(obs: Obs) -> np.ndarray:
    """Hover above the object, descend open, close, carry to the goal (in the air or on the table)."""
    o, g = obs["observation"], obs["desired_goal"]
    grip, obj, fingers = o[:, :3], o[:, 3:6], o[:, 9:11].sum(1)
    rel = obj - grip
    xy_err = np.linalg.norm(rel[:, :2], axis=1)
    held = (np.linalg.norm(rel, axis=1) < 0.02) & (fingers < 2 * BLOCK + 0.008)
    aligned = xy_err < 0.01
    at_object = aligned & (np.abs(rel[:, 2]) < 0.01)
    above = obj + np.array([0.0, 0.0, 0.05])
    target = np.where(held[:, None], g, np.where(aligned[:, None], obj, above))
    move = np.where(at_object[:, None] & ~held[:, None], 0.0, _move(grip, target))
    gripper = np.where(held | at_object, -1.0, 1.0)
    return np.concatenate([move, gripper[:, None]], axis=1)


def push(obs: Obs) -> np.ndarray:
    """Get behind the object (opposite the goal) at table height with a shut gripper, then push it."""
    o, g = obs["observation"], obs["desired_goal"]
    grip, obj = o[:, :3], o[:, 3:6]
    d = g[:, :2] - obj[:, :2]
    dist = np.linalg.norm(d, axis=1, keepdims=True)
    u = d / np.maximum(dist, 1e-6)
    behind = obj[:, :2] - u * (BLOCK + 0.02)
    # the gripper is "in place" when it sits on the line behind the object, close to it
    g_rel = grip[:, :2] - obj[:, :2]
    along = (g_rel * u).sum(1)  # negative: behind the object
    lateral = np.abs(g_rel[:, 0] * u[:, 1] - g_rel[:, 1] * u[:, 0])
    low = np.abs(grip[:, 2] - obj[:, 2]) < 0.02
    in_place = (along < -BLOCK + 0.005) & (along > -BLOCK - 0.06) & (lateral < LATERAL) & low
    over_behind = np.linalg.norm(grip[:, :2] - behind, axis=1) < 0.01
    safe = grip[:, 2] > obj[:, 2] + 0.04
    # pushing: keep the fingers on the object's centre line and advance gently, so it is not kicked away
    push_to = np.concatenate([obj[:, :2] - u * BLOCK + u * np.minimum(dist, PUSH_STEP), obj[:, 2:3]], axis=1)
    descend = np.concatenate([behind, obj[:, 2:3]], axis=1)
    hover = np.concatenate([behind, obj[:, 2:3] + 0.06], axis=1)
    rise = np.concatenate([grip[:, :2], obj[:, 2:3] + 0.06], axis=1)  # straight up, never across the object
    target = np.where(
        in_place[:, None], push_to,
        np.where(over_behind[:, None], descend, np.where(safe[:, None], hover, rise)),
    )
    move = np.where(dist < STOP, 0.0, _move(grip, target))  # near the goal the push direction is noise
    return np.concatenate([move, -np.ones((len(o), 1))], axis=1)


EXPERTS: dict[str, Callable[[Obs], np.ndarray]] = {
    "FetchReach": reach,
    "FetchPush": push,
    "FetchPickAndPlace": pick_and_place,
}


def scripted_expert(task_name: str) -> Callable[[Obs], np.ndarray]:
    """The scripted expert of a task (its dense variant shares it), or a UserError naming those that exist."""
    base = task_name.removesuffix("-dense")
    if base not in EXPERTS:
        raise UserError(f"no scripted expert for {task_name!r}; scripted experts: {', '.join(EXPERTS)}")
    return EXPERTS[base]
