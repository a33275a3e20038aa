"""The batched task reward equals the env's own compute_reward, for every task."""

import numpy as np
import pytest

from testbed.errors import UserError
from testbed.tasks import TASKS, get_task


def _goal_batch(task, n_resets=6, n_steps=10):
    """Real achieved and desired goals from seeded resets and random steps, paired in many ways."""
    env = task.make_env()
    rng = np.random.default_rng(0)
    ach, des = [], []
    for s in range(n_resets):
        obs, _ = env.reset(seed=s)
        for _ in range(n_steps):
            obs, *_ = env.step(rng.uniform(-1, 1, task.act_dim))
            ach.append(obs["achieved_goal"])
            des.append(obs["desired_goal"])
    env_u = env.unwrapped
    ach, des = np.array(ach), np.array(des)
    # pairs: real, shuffled, and achieved against itself (success) slightly perturbed
    near = ach.copy()
    near[:, :3] += rng.normal(0, task.distance_threshold / 3, near[:, :3].shape)
    a = np.concatenate([ach, ach, ach])
    d = np.concatenate([des, des[rng.permutation(len(des))], near])
    return env_u, a, d


@pytest.mark.parametrize("name", list(TASKS))
def test_reward_equals_compute_reward(name):
    task = TASKS[name]
    if task.family == "dmc":
        pytest.skip("dm-control tasks have no goals: the env gives the reward (tests/unit/test_dmc.py)")
    env, a, d = _goal_batch(task)
    if task.ignore_z_rotation:  # the env's batched call overwrites row 2, not the z column: compare per row
        expected = np.array([env.compute_reward(x, y, None) for x, y in zip(a, d)])
    else:
        expected = env.compute_reward(a, d, None)
    got = task.reward(a, d)
    assert got.shape == (len(a),)
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-6)
    if task.reward_type == "sparse" and task.family == "fetch":
        assert 0 < (got == 0).mean() < 1  # both outcomes exercised
    if task.reward_type == "sparse":
        np.testing.assert_array_equal(task.success(a, d), env._is_success(a, d) if not task.ignore_z_rotation
                                      else [env._is_success(x, y) for x, y in zip(a, d)])


@pytest.mark.parametrize("name", ["FetchPush", "HandManipulateBlock", "HandReach", "HandManipulatePenRotate"])
def test_achieved_slice_locates_goal_in_observation(name):
    task = TASKS[name]
    obs, _ = task.make_env().reset(seed=3)
    lo, hi = task.achieved_slice
    np.testing.assert_allclose(obs["observation"][lo:hi], obs["achieved_goal"])


def test_pose_goals_ignore_what_the_task_ignores():
    """Rotate tasks count no position error, Pen tasks no spin about the pen's axis (z Euler angle)."""
    pose = np.array([[1.0, 0.9, 0.2, 1.0, 0.0, 0.0, 0.0]])
    moved = pose + np.array([[0.3, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]])
    spun = pose.copy()
    spun[0, 3:] = [np.cos(0.5), 0.0, 0.0, np.sin(0.5)]  # 1 rad about z
    assert TASKS["HandManipulateBlockRotateZ"].reward(moved, pose)[0] == 0.0
    assert TASKS["HandManipulateBlock"].reward(moved, pose)[0] == -1.0
    assert TASKS["HandManipulatePen"].reward(spun, pose)[0] == 0.0
    assert TASKS["HandManipulateBlock"].reward(spun, pose)[0] == -1.0


def test_goal_tasks_and_unknown_name():
    hand = {"HandReach", "HandManipulateBlock", "HandManipulateBlockRotateZ", "HandManipulateBlockRotateParallel",
            "HandManipulateBlockRotateXYZ", "HandManipulateEgg", "HandManipulateEggRotate", "HandManipulatePen",
            "HandManipulatePenRotate"}
    assert {n.removesuffix("-dense") for n, t in TASKS.items() if t.family == "hand"} == hand
    assert len([t for t in TASKS.values() if t.family != "dmc"]) == 8 + 2 * len(hand)
    with pytest.raises(UserError, match="valid tasks: FetchReach"):
        get_task("FetchPsh")
