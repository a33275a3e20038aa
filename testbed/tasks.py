"""The task registry: env ids, horizons, goal layout and the batched reward of every seed task.

`Task.reward(achieved, desired)` equals `env.unwrapped.compute_reward` (tests/unit/test_tasks.py
proves it for every goal task); HER relabelling, planner costs and demo rewards all call it.
dm-control tasks (family "dmc", names `dmc:<domain>-<task>`, testbed/dmc.py) have no goals
(goal_dim 0): their dense reward in [0, 1] comes from the env, and `Task.reward` refuses them.
"""

from __future__ import annotations

import contextlib
import io
import warnings
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from testbed.errors import UserError


def fetch_distance(achieved: np.ndarray, desired: np.ndarray) -> np.ndarray:
    """Euclidean goal distance. achieved, desired: (..., 3) -> (...)."""
    return np.linalg.norm(achieved - desired, axis=-1)


def _quat_mul(q: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Hamilton product of quaternions (w, x, y, z) along the last axis. (..., 4) x (..., 4) -> (..., 4)."""
    w0, x0, y0, z0 = np.moveaxis(q, -1, 0)
    w1, x1, y1, z1 = np.moveaxis(r, -1, 0)
    return np.stack(
        [
            w0 * w1 - x0 * x1 - y0 * y1 - z0 * z1,
            w0 * x1 + x0 * w1 + y0 * z1 - z0 * y1,
            w0 * y1 - x0 * z1 + y0 * w1 + z0 * x1,
            w0 * z1 + x0 * y1 - y0 * x1 + z0 * w1,
        ],
        axis=-1,
    )


def _free_z(quat_a: np.ndarray, quat_b: np.ndarray) -> np.ndarray:
    """quat_a with its z Euler angle (xyz convention) replaced by quat_b's: the Pen's goal ignores the spin
    about the pen's axis. (..., 4) x (..., 4) -> (..., 4)."""
    from gymnasium_robotics.utils import rotations

    euler_a, euler_b = rotations.quat2euler(quat_a), rotations.quat2euler(quat_b)
    euler_a[..., 2] = euler_b[..., 2]
    return rotations.euler2quat(euler_a)


def hand_distances(achieved: np.ndarray, desired: np.ndarray, ignore_position: bool = False,
                   ignore_z_rotation: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Position (m) and rotation (rad) distance of object poses. achieved, desired: (..., 7) = xyz + quat.

    ignore_position: the position distance is 0 (the Rotate tasks); ignore_z_rotation: the z Euler angle
    does not count (the Pen tasks)."""
    d_pos = np.linalg.norm(achieved[..., :3] - desired[..., :3], axis=-1)
    if ignore_position:
        d_pos = np.zeros_like(d_pos)
    quat_a = achieved[..., 3:]
    if ignore_z_rotation:
        quat_a = _free_z(quat_a, desired[..., 3:])
    conj = desired[..., 3:] * np.array([1.0, -1.0, -1.0, -1.0])
    diff = _quat_mul(quat_a, conj)
    d_rot = 2.0 * np.arccos(np.clip(diff[..., 0], -1.0, 1.0))
    return d_pos, d_rot


@dataclass(frozen=True)
class Task:
    """One goal-conditioned task of the testbed.

    Observations are dicts: observation (obs_dim,), achieved_goal (goal_dim,), desired_goal (goal_dim,).
    `achieved_slice` says where the achieved goal sits inside `observation`, so a dynamics model that
    predicts the next observation also predicts the next achieved goal.
    """

    name: str
    env_id: str
    family: str  # "fetch", "hand" or "dmc"
    reward_type: str  # "sparse" or "dense"
    horizon: int
    obs_dim: int
    goal_dim: int
    act_dim: int
    achieved_slice: tuple[int, int]
    distance_threshold: float
    rotation_threshold: float = 0.0
    gripper_slice: tuple[int, int] | None = None
    """where the gripper's position sits inside `observation`, on tasks where it must reach an object first"""
    grasps: bool = False
    """the gripper can close on the object (PickAndPlace); on Push and Slide it is blocked and can only push"""
    pose_goal: bool = False
    """the goal is an object pose, xyz + quaternion (the Hand manipulation tasks); else goal positions whose
    Euclidean distance counts (Fetch, HandReach's five fingertips)"""
    ignore_position: bool = False
    """a pose goal whose position does not count (the Rotate tasks)"""
    ignore_z_rotation: bool = False
    """a pose goal whose z Euler angle does not count (the Pen tasks)"""

    def success(self, achieved: np.ndarray, desired: np.ndarray) -> np.ndarray:
        """1.0 where the goal is reached. (..., goal_dim) x (..., goal_dim) -> (...) float32."""
        self._require_goals()
        if self.pose_goal:
            d_pos, d_rot = self.pose_distances(achieved, desired)
            ok = (d_pos < self.distance_threshold) & (d_rot < self.rotation_threshold)
        elif self.family == "hand":  # HandReach: strictly below the threshold, as the env has it
            ok = fetch_distance(achieved, desired) < self.distance_threshold
        else:
            ok = fetch_distance(achieved, desired) <= self.distance_threshold
        return ok.astype(np.float32)

    def pose_distances(self, achieved: np.ndarray, desired: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(d_pos, d_rot) of pose goals as this task counts them. (..., 7) x (..., 7) -> (...), (...)."""
        return hand_distances(achieved, desired, self.ignore_position, self.ignore_z_rotation)

    def reward(self, achieved: np.ndarray, desired: np.ndarray) -> np.ndarray:
        """The env's reward for a batch. (B, goal_dim) x (B, goal_dim) -> (B,) float32."""
        self._require_goals()
        achieved = np.asarray(achieved, dtype=np.float64)
        desired = np.asarray(desired, dtype=np.float64)
        if self.reward_type == "sparse":
            return self.success(achieved, desired) - 1.0
        if self.pose_goal:
            d_pos, d_rot = self.pose_distances(achieved, desired)
            return (-(10.0 * d_pos + d_rot)).astype(np.float32)
        return (-fetch_distance(achieved, desired)).astype(np.float32)

    def _require_goals(self) -> None:
        if self.goal_dim == 0:
            raise UserError(f"task {self.name!r} has no goals: its reward comes from the env, "
                            "so it cannot be computed (or relabelled) from goals")

    @property
    def reward_range(self) -> tuple[float, float]:
        """Bounds of one step's reward, used to clip TD targets: sparse in [-1, 0], dense <= 0, dmc in [0, 1]."""
        if self.family == "dmc":
            return (0.0, 1.0)
        return (-1.0, 0.0) if self.reward_type == "sparse" else (-np.inf, 0.0)

    def make_env(self, render_mode: str | None = None):
        """A fresh gymnasium env of this task."""
        return make_gym_env(self.env_id, render_mode=render_mode)


def make_gym_env(env_id: str, render_mode: str | None = None):
    """gym.make with gymnasium-robotics registered and its import-time chatter silenced."""
    import gymnasium as gym

    # gymnasium-robotics prints a notice about Adroit (not used here) on import
    with warnings.catch_warnings(), contextlib.redirect_stderr(io.StringIO()):
        warnings.simplefilter("ignore")
        import gymnasium_robotics

        gym.register_envs(gymnasium_robotics)
    from testbed import dmc

    dmc.register()
    return gym.make(env_id, render_mode=render_mode)


def _fetch(name: str, base: str, obs_dim: int, grasps: bool = False) -> list[Task]:
    return [
        Task(
            name=name + suffix,
            env_id=f"{base}{'Dense' if suffix else ''}-v4",
            family="fetch",
            reward_type="dense" if suffix else "sparse",
            horizon=50,
            obs_dim=obs_dim,
            goal_dim=3,
            act_dim=4,
            achieved_slice=(0, 3) if obs_dim == 10 else (3, 6),
            distance_threshold=0.05,
            gripper_slice=None if obs_dim == 10 else (0, 3),
            grasps=grasps,
        )
        for suffix in ("", "-dense")
    ]


def _hand(name: str, ignore_position: bool = False, pen: bool = False) -> list[Task]:
    """A Shadow Hand manipulation task (Block, Egg, Pen): reach an object pose, xyz + quaternion."""
    return [
        Task(
            name=name + suffix,
            env_id=f"{name}{'Dense' if suffix else ''}-v1",
            family="hand",
            reward_type="dense" if suffix else "sparse",
            horizon=100,
            obs_dim=61,
            goal_dim=7,
            act_dim=20,
            achieved_slice=(54, 61),
            distance_threshold=0.05 if pen else 0.01,
            rotation_threshold=0.1,
            pose_goal=True,
            ignore_position=ignore_position,
            ignore_z_rotation=pen,
        )
        for suffix in ("", "-dense")
    ]


def _hand_reach() -> list[Task]:
    """HandReach: put the five fingertips on goal positions (15 = 5 x xyz), within 1 cm in all."""
    return [
        Task(name="HandReach" + suffix, env_id=f"HandReach{'Dense' if suffix else ''}-v3", family="hand",
             reward_type="dense" if suffix else "sparse", horizon=50, obs_dim=63, goal_dim=15, act_dim=20,
             achieved_slice=(48, 63), distance_threshold=0.01)
        for suffix in ("", "-dense")
    ]


def _dmc(domain: str, task: str, obs_dim: int, act_dim: int, reward_type: str) -> Task:
    """A dm-control suite task; horizon and control step as testbed/dmc.py registers them."""
    from testbed.dmc import DMC_ENVS

    env_id = f"testbed/dmc-{domain}-{task}-v0"
    return Task(name=f"dmc:{domain}-{task}", env_id=env_id, family="dmc", reward_type=reward_type,
                horizon=DMC_ENVS[env_id][2], obs_dim=obs_dim, goal_dim=0, act_dim=act_dim,
                achieved_slice=(0, 0), distance_threshold=0.0)


TASKS: dict[str, Task] = {
    t.name: t
    for t in [
        *_fetch("FetchReach", "FetchReach", 10),
        *_fetch("FetchPush", "FetchPush", 25),
        *_fetch("FetchSlide", "FetchSlide", 25),
        *_fetch("FetchPickAndPlace", "FetchPickAndPlace", 25, grasps=True),
        *_hand_reach(),
        *_hand("HandManipulateBlock"),  # gymnasium-robotics' alias of HandManipulateBlockFull
        *_hand("HandManipulateBlockRotateZ", ignore_position=True),
        *_hand("HandManipulateBlockRotateParallel", ignore_position=True),
        *_hand("HandManipulateBlockRotateXYZ", ignore_position=True),
        *_hand("HandManipulateEgg"),
        *_hand("HandManipulateEggRotate", ignore_position=True),
        *_hand("HandManipulatePen", pen=True),
        *_hand("HandManipulatePenRotate", ignore_position=True, pen=True),
        # 0.1 s control (10 physics steps per action); cart-pole episodes 40 steps = 4 s (PILCO's
        # trials: 2.5-4 s; dm-control's 1 m pole takes about 2 s to swing up, so 4 s leave 2 s of
        # holding it before the final-step success check); pendulum 50 steps = 5 s. Rewards are dm-control's, in [0, 1]:
        # smooth for cart-pole, 0/1 for pendulum. See testbed/dmc.py for the success criteria.
        _dmc("cartpole", "swingup", 5, 1, "dense"),
        _dmc("cartpole", "balance", 5, 1, "dense"),
        _dmc("pendulum", "swingup", 3, 1, "sparse"),
    ]
}


def get_task(name: str) -> Task:
    """The task called `name`, or a UserError listing the valid names."""
    if name not in TASKS:
        raise UserError(f"unknown task {name!r}; valid tasks: {', '.join(TASKS)}")
    return TASKS[name]


RewardFn = Callable[[np.ndarray, np.ndarray], np.ndarray]
