"""dm-control suite tasks behind the gymnasium interface the rest of the testbed speaks.

`DMCEnv` wraps one dm-control task: a Box action space in [-1, 1], a Dict observation with
`observation` (the flat concatenation of dm-control's observation dict, in its order) and
zero-size `achieved_goal` / `desired_goal`, so the Collector, replays and agents work unchanged.
The reward is dm-control's own reward at the end of each control step, in [0, 1]; it comes from
the env, not from goals (`Task.reward` refuses dm-control tasks).

Control: dm-control's physics steps 0.01 s; the adapter repeats each action for `n_sub_steps`
physics steps (dm-control's own `n_sub_steps`), 10 by default, i.e. one control step every 0.1 s
as in the PILCO cart-pole experiments. dm-control's own time limit is switched off: episodes last
the task's horizon (gymnasium's TimeLimit and the Collector both stop there).

`info["is_success"]` is a per-step criterion, one per task (see `SUCCESS`):
  cartpole (swing-up and balance): the pole is upright within about 18 degrees (cos > 0.95) and
      nearly still (|angular velocity| < 1 rad/s, so a pole spinning through the top does not count),
      and the cart is within 0.25 m of the rail centre (dm-control's own sparse-reward cart range).
  pendulum swing-up: the pole is within 30 degrees of upright (dm-control's sparse reward bound).

The MuJoCo model and data are `env.unwrapped.model` / `.data` (raw mujoco.MjModel / MjData), so the
Collector can record integration states with mj_getState.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np

if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
    os.environ["MUJOCO_GL"] = "egl"  # dm-control picks a GL backend at import; headless machines need EGL

N_SUB_STEPS = 10
"""Physics steps (0.01 s each) per control step: 0.1 s control, as PILCO's cart-pole."""


def _cartpole_success(physics: Any) -> bool:
    return bool(physics.pole_angle_cosine()[0] > 0.95 and abs(physics.cart_position()) < 0.25
                and abs(physics.angular_vel()[0]) < 1.0)


def _pendulum_success(physics: Any) -> bool:
    return bool(physics.pole_vertical() > np.cos(np.deg2rad(30)))


SUCCESS: dict[str, Callable[[Any], bool]] = {"cartpole": _cartpole_success, "pendulum": _pendulum_success}
"""Per-domain success test of one step, read from the dm-control physics."""


class DMCEnv(gym.Env):
    """One dm-control suite task as a gymnasium env with goal-style Dict observations.

    Observation: observation (obs_dim,) float64, achieved_goal (0,), desired_goal (0,).
    Action: (act_dim,) in [-1, 1] (every suite task used here has that action range).
    `reset(seed=s)` reseeds the dm-control task's RandomState, so equal seeds give equal episodes.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, domain: str, task: str, n_sub_steps: int = N_SUB_STEPS,
                 render_mode: str | None = None) -> None:
        from dm_control import suite

        self.domain, self.task_name, self.render_mode = domain, task, render_mode
        self._env = suite.load(domain, task, task_kwargs={"random": 0, "time_limit": float("inf")},
                               environment_kwargs={"n_sub_steps": n_sub_steps})
        spec = self._env.action_spec()
        if not (np.allclose(spec.minimum, -1) and np.allclose(spec.maximum, 1)):
            raise ValueError(f"dm-control {domain}-{task} has actions in [{spec.minimum}, {spec.maximum}], not [-1, 1]")
        obs_dim = sum(int(np.prod(s.shape)) for s in self._env.observation_spec().values())
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=spec.shape, dtype=np.float32)
        self.observation_space = gym.spaces.Dict({
            "observation": gym.spaces.Box(-np.inf, np.inf, shape=(obs_dim,), dtype=np.float64),
            "achieved_goal": gym.spaces.Box(-np.inf, np.inf, shape=(0,), dtype=np.float64),
            "desired_goal": gym.spaces.Box(-np.inf, np.inf, shape=(0,), dtype=np.float64),
        })
        self._success = SUCCESS[domain]

    @property
    def physics(self) -> Any:
        """The dm-control Physics (named access: physics.named.data.qpos[...])."""
        return self._env.physics

    @property
    def model(self) -> Any:
        """The raw mujoco.MjModel."""
        return self._env.physics.model.ptr

    @property
    def data(self) -> Any:
        """The raw mujoco.MjData."""
        return self._env.physics.data.ptr

    def _obs(self, time_step: Any) -> dict[str, np.ndarray]:
        flat = np.concatenate([np.asarray(v, np.float64).ravel() for v in time_step.observation.values()])
        return {"observation": flat, "achieved_goal": np.zeros(0), "desired_goal": np.zeros(0)}

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        super().reset(seed=seed)
        if seed is not None:
            self._env.task._random = np.random.RandomState(seed)
        time_step = self._env.reset()
        return self._obs(time_step), {"is_success": float(self._success(self.physics))}

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        action = np.clip(np.asarray(action, np.float64), -1.0, 1.0)
        time_step = self._env.step(action)
        info = {"is_success": float(self._success(self.physics))}
        return self._obs(time_step), float(time_step.reward), False, False, info

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        return self.physics.render(height=480, width=480, camera_id=0)

    def close(self) -> None:
        self._env.close()


DMC_ENVS: dict[str, tuple[str, str, int]] = {
    "testbed/dmc-cartpole-swingup-v0": ("cartpole", "swingup", 40),
    "testbed/dmc-cartpole-balance-v0": ("cartpole", "balance", 40),
    "testbed/dmc-pendulum-swingup-v0": ("pendulum", "swingup", 50),
}
"""gymnasium id -> (dm-control domain, task, episode length in control steps)."""


def register() -> None:
    """Register every DMC_ENVS id with gymnasium (idempotent)."""
    for env_id, (domain, task, steps) in DMC_ENVS.items():
        if env_id not in gym.registry:
            gym.register(env_id, entry_point=DMCEnv, max_episode_steps=steps,
                         kwargs={"domain": domain, "task": task}, disable_env_checker=True)
