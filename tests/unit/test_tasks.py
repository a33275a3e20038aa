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
    expected = env.compute_reward(a, d, None)
    got = task.reward(a, d)
    assert got.shape == (len(a),)
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-6)
    if task.reward_type == "sparse" and task.family == "fetch":
        assert 0 < (got == 0).mean() < 1  # both outcomes exercised


@pytest.mark.parametrize("name", ["FetchPush", "HandManipulateBlock"])
def test_achieved_slice_locates_goal_in_observation(name):
    task = TASKS[name]
    obs, _ = task.make_env().reset(seed=3)
    lo, hi = task.achieved_slice
    np.testing.assert_allclose(obs["observation"][lo:hi], obs["achieved_goal"])


def test_twelve_tasks_and_unknown_name():
    assert len([t for t in TASKS.values() if t.family != "dmc"]) == 12
    with pytest.raises(UserError, match="valid tasks: FetchReach"):
        get_task("FetchPsh")
