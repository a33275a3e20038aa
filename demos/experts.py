"""Scripted closed-loop experts for the Fetch tasks: state machines on the observation only.

Fetch observation (25): grip_pos 0:3, object_pos 3:6, object_rel_pos 6:9 (object - grip),
gripper_state 9:11 (finger openings, 0 = shut, ~0.05 each = open), object_rot 11:14, object_velp 14:17
(object minus gripper velocity, in m per step: velocities are multiplied by the step time dt = 0.04 s),
object_velr 17:20, grip_velp 20:23 (m per step), gripper_vel 23:25. FetchReach (10): grip_pos 0:3, ...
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


# FetchSlide: the puck (radius 2.5 cm, table friction 0.1) must slide to a goal up to ~0.8 m away, mostly out of
# the arm's reach (the gripper reaches x ~ 1.3 m at table height). The expert strikes it once with the leading
# corner of the shut finger pair, at a command chosen from the distance, and strikes again if it stops short.
# The constants below were measured with `python bench/experts.py --calibrate-slide`: single strikes at a fixed
# command toward 18 directions (-85..85 deg, goal moved 0.9 m out, 7 reset seeds), the puck's travel until it stops.
DT = 0.04  # s per env step (20 substeps of 2 ms)
PUCK_R = 0.025
FINGERS = np.array([0.0137, 0.0149])  # half extents (x, y) of the shut finger pair about the grip site (m), geoms
RUN_UP = 0.03  # gap (m) between the corner and the puck before a strike ...
RUN_UP_FULL = 0.09  # ... widened for the hardest strikes (command 0.8 -> 1.0), which then hit at full arm speed
V_REST = 0.02  # m/s: below this the puck is at rest
SLIDE_STOP = 0.02  # puck this close to the goal (m) and at rest: hold still
DEFLECT = np.radians(12.5)  # a corner strike aimed at angle psi sends the puck off at psi + DEFLECT * sin(4 psi)
STRIKE_COMMAND = np.array([0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0])  # strike command (action units)
STRIKE_TRAVEL = np.array([0.068, 0.115, 0.16, 0.259, 0.359, 0.455, 0.54, 0.625])  # mean travel (m), monotone-smoothed
# travel also depends on the strike angle: diagonal strikes go further, x (0.88 + 0.21 sin^2(2 psi)) (least squares)
AIM_SHORT = 0.05  # aim this fraction short of the goal: an undershoot can be struck again, an overshoot not
# travel varies ~9% (1 sd) between strikes of one command and angle; corrected deflections are within 3 deg


def _aim(u: np.ndarray) -> np.ndarray:
    """(B, 2) unit strike directions w whose deflected path, w + DEFLECT sin(4 w), runs along u (B, 2)."""
    phi = np.arctan2(u[:, 1], u[:, 0])
    psi = phi.copy()
    for _ in range(4):  # fixed point of psi = phi - DEFLECT sin(4 psi): a contraction (4 DEFLECT < 1)
        psi = phi - DEFLECT * np.sin(4 * psi)
    return np.stack([np.cos(psi), np.sin(psi)], 1)


def strike_command(dist: np.ndarray, w: np.ndarray) -> np.ndarray:
    """(B,) command of a strike along w (B, 2) that slides the puck dist (B,) metres, less AIM_SHORT."""
    gain = 0.88 + 0.21 * np.sin(2 * np.arctan2(w[:, 1], w[:, 0])) ** 2
    return np.interp(dist * (1 - AIM_SHORT) / gain, STRIKE_TRAVEL, STRIKE_COMMAND)


def slide(obs: Obs, command: float | None = None) -> np.ndarray:
    """Line up the fingers' leading corner behind the puck, stopped, then strike; wait while it slides.

    The corner (not the flat face, which would send the puck along its normal) is put on the puck's centre
    line along the strike direction. `command` forces every strike's command (calibration only).
    """
    o, g = obs["observation"], obs["desired_goal"]
    grip, obj = o[:, :3], o[:, 3:6]
    vel = (o[:, 14:16] + o[:, 20:22]) / DT  # the puck's own velocity (m/s)
    moving = np.linalg.norm(vel, axis=1) > V_REST
    d = g[:, :2] - obj[:, :2]
    dist = np.linalg.norm(d, axis=1)
    w = _aim(d / np.maximum(dist, 1e-6)[:, None])
    corner = np.tanh(w / 0.05) * FINGERS  # the leading corner; blends to the face centre for near-axis strikes
    c_along = (corner * w).sum(1)
    contact = PUCK_R + c_along  # grip site to puck centre, along w, at contact
    line = obj[:, :2] - (corner - c_along[:, None] * w)  # grip sites on this line put the corner on the centre line
    s = strike_command(dist, w) if command is None else np.full(len(o), command)
    run_up = np.interp(s, [0.8, 1.0], [RUN_UP, RUN_UP_FULL])
    behind = line - w * (contact + run_up)[:, None]
    rel = grip[:, :2] - line
    along = (rel * w).sum(1)
    lateral = np.linalg.norm(rel - along[:, None] * w, axis=1)
    h = obj[:, 2] - 0.002  # strike height: the fingers just clear the table
    low = np.abs(grip[:, 2] - h) < 0.008
    gap = -along - contact  # corner to puck surface along w
    on_line = low & (lateral < 0.01) & (gap > -0.005)
    still = np.linalg.norm(o[:, 20:22], axis=1) < 0.001
    ready = low & (lateral < 0.001) & (np.abs(gap - run_up) < 0.004) & still
    striking = low & (lateral < 0.004) & (gap < run_up + 0.004) & (~moving | (gap < 0.004))  # run-up and contact
    strike = (ready | striking) & (dist >= SLIDE_STOP)
    # otherwise: straight up, over the run-up point, down onto it; on the line (or following a sliding puck), along it
    over_behind = np.linalg.norm(grip[:, :2] - behind, axis=1) < 0.005
    safe = grip[:, 2] > obj[:, 2] + 0.035
    down = np.concatenate([behind, h[:, None]], axis=1)
    hover = np.concatenate([behind, obj[:, 2:3] + 0.05], axis=1)
    rise = np.concatenate([grip[:, :2], obj[:, 2:3] + 0.05], axis=1)
    target = np.where((over_behind | on_line)[:, None], down, np.where(safe[:, None], hover, rise))
    hit = np.concatenate([s[:, None] * w, GAIN * 2 * (h - grip[:, 2])[:, None]], axis=1)
    move = np.where(strike[:, None], np.clip(hit, -1.0, 1.0), _move(grip, target, 2 * GAIN))
    hold = (moving & ~on_line & ~strike) | (~moving & (dist < SLIDE_STOP))
    move = np.where(hold[:, None], 0.0, move)
    return np.concatenate([move, -np.ones((len(o), 1))], axis=1)


EXPERTS: dict[str, Callable[[Obs], np.ndarray]] = {
    "FetchReach": reach,
    "FetchPush": push,
    "FetchSlide": slide,
    "FetchPickAndPlace": pick_and_place,
}


def scripted_expert(task_name: str) -> Callable[[Obs], np.ndarray]:
    """The scripted expert of a task (its dense variant shares it), or a UserError naming those that exist."""
    base = task_name.removesuffix("-dense")
    if base not in EXPERTS:
        raise UserError(f"no scripted expert for {task_name!r}; scripted experts: {', '.join(EXPERTS)}")
    return EXPERTS[base]
