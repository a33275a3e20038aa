"""Training episodes that start with the object held in the gripper: the HER paper's exploration aid on
PickAndPlace (Andrychowicz et al. 2017 start half the training episodes from a state with the box grasped).

Lifting is what a PickAndPlace agent finds last: an air goal pays only once the fingers close on the block
and the arm rises, a sequence random exploration rarely strings together. A grasped start shows the agent,
from the first epoch, what a held block does. `grasp(env)` turns a fresh reset into such a start: the block
moves to the grip site (the point between the fingertips) with the fingers shut on its faces, at rest. The
arm, the goal and everything else stay as the reset drew them. Test episodes never start this way.
"""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np

from testbed.tasks import Task

OBJECT_JOINT, OBJECT_GEOM, GRIP_SITE = "object0:joint", "object0", "robot0:grip"
FINGER_JOINTS = ("robot0:r_gripper_finger_joint", "robot0:l_gripper_finger_joint")


def check_task(task: Task, share: float) -> None:
    """ValueError when a share of grasped starts is asked of a task whose gripper cannot grasp."""
    if share and not task.grasps:
        raise ValueError(f"grasp_starts needs a task whose gripper grasps (FetchPickAndPlace); {task.name}'s "
                         "gripper is blocked or absent")


def _qpos_adr(model: Any, joint: str) -> int:
    return int(model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, joint)])


def grasp(env: Any) -> dict[str, np.ndarray]:
    """Place the object of a just-reset Fetch env between its fingers, fingers closed on it; -> the observation.

    Each finger's slide joint is 0 when shut and opens by its qpos, so a finger touches the block's face when
    its qpos is the block's half-width (the object geom's own size). The closing action of the first step
    keeps the hold; an opening one drops the block."""
    model, data = env.model, env.data
    half_width = float(model.geom_size[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, OBJECT_GEOM)][1])
    for joint in FINGER_JOINTS:
        data.qpos[_qpos_adr(model, joint)] = half_width
    obj = _qpos_adr(model, OBJECT_JOINT)
    data.qpos[obj:obj + 3] = data.site_xpos[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, GRIP_SITE)]
    data.qpos[obj + 3:obj + 7] = (1.0, 0.0, 0.0, 0.0)
    data.qvel[:] = 0.0
    mujoco.mj_forward(model, data)
    return env._get_obs()
