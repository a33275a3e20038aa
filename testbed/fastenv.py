"""A faster path through gymnasium-robotics' observation code, with identical observations.

The Fetch and Hand envs read every robot joint by name on every step (a name lookup and a joint-type
check per joint): a quarter of FetchPush's step time. `speed_up` resolves those addresses once and
serves the same arrays by fancy indexing. tests/unit/test_collect.py checks the observations match.
"""

from __future__ import annotations

from types import ModuleType
from typing import Any

import mujoco
import numpy as np

_DIMS = {mujoco.mjtJoint.mjJNT_FREE: (7, 6), mujoco.mjtJoint.mjJNT_BALL: (4, 3)}


class _CachedUtils:
    """Stands in for gymnasium_robotics.utils.mujoco_utils, with robot_get_obs on cached addresses."""

    def __init__(self, utils: ModuleType, model: Any, joint_names: tuple[str, ...]) -> None:
        self._utils = utils
        qpos, qvel = [], []
        for name in joint_names:
            if not name.startswith("robot"):
                continue
            j = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
            npos, nvel = _DIMS.get(model.jnt_type[j], (1, 1))
            qpos.extend(range(model.jnt_qposadr[j], model.jnt_qposadr[j] + npos))
            qvel.extend(range(model.jnt_dofadr[j], model.jnt_dofadr[j] + nvel))
        self._qpos, self._qvel = np.array(qpos), np.array(qvel)

    def robot_get_obs(self, model: Any, data: Any, joint_names: Any) -> tuple[np.ndarray, np.ndarray]:
        if not self._qpos.size:
            return self._utils.robot_get_obs(model, data, joint_names)
        return np.squeeze(data.qpos[self._qpos]), np.squeeze(data.qvel[self._qvel])

    def __getattr__(self, name: str) -> Any:
        return getattr(self._utils, name)


CHECKED = ("1.4.",)
"""gymnasium-robotics versions whose robot_get_obs this stands in for (tests/unit/test_collect.py compares
the observations); envs of any other version pass through unpatched"""


def speed_up(env: Any) -> Any:
    """Patch an unwrapped gymnasium-robotics MuJoCo env in place; returns it. Others, and envs of a version
    not in CHECKED, pass through."""
    import gymnasium_robotics

    if not gymnasium_robotics.__version__.startswith(CHECKED):
        return env
    names = getattr(getattr(env, "_model_names", None), "joint_names", None)
    if names is not None and isinstance(getattr(env, "_utils", None), ModuleType):
        env._utils = _CachedUtils(env._utils, env.model, tuple(names))
    return env
