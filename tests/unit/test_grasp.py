"""Grasped starts (testbed/grasp.py): the block really is held by the fingers, only training episodes start so."""

import numpy as np
import pytest

from testbed.collect import Collector
from testbed.tasks import TASKS

TABLE_Z = 0.425  # the block's centre resting on the table


def _constant(action):
    return lambda o: np.tile(np.asarray(action, np.float32), (o["observation"].shape[0], 1))


def test_a_grasped_start_holds_the_block_while_the_arm_lifts_and_drops_it_when_the_fingers_open():
    task = TASKS["FetchPickAndPlace"]
    with Collector(task, n_envs=2, n_workers=0, seed=3, grasp_starts=1.0) as c:
        lift = c.rollout(_constant([0, 0, 1, -1]))  # up, fingers closing
        start_grip, start_obj = lift.obs[:, 0, :3], lift.achieved[:, 0]
        assert np.abs(start_obj - start_grip).max() < 0.01  # the block starts between the fingertips
        assert (start_obj[:, 2] > TABLE_Z + 0.05).all()  # in the air, where the reset's gripper is
        assert (lift.achieved[:, -1, 2] > start_obj[:, 2] + 0.1).all()  # carried up with the arm
        assert np.abs(lift.achieved[:, -1] - lift.obs[:, -1, :3]).max() < 0.02
        drop = c.rollout(_constant([0, 0, 1, 1]))  # up, fingers opening: the block falls to the table
        assert (drop.achieved[:, -1, 2] < TABLE_Z + 0.01).all()
        test = c.rollout(_constant([0, 0, 0, -1]), stream="test")  # test episodes: plain resets
        assert np.allclose(test.achieved[:, 0, 2], TABLE_Z, atol=0.005)


def test_the_grasped_share_follows_grasp_starts_and_the_train_stream():
    task = TASKS["FetchPickAndPlace"]
    with Collector(task, n_envs=2, n_workers=0, seed=0, grasp_starts=0.5) as c:
        lifted = [c.rollout(_constant([0, 0, 0, -1])).achieved[:, 0, 2] > TABLE_Z + 0.05 for _ in range(10)]
    share = np.concatenate(lifted).mean()
    assert 0.2 <= share <= 0.8, share  # 20 episodes at p = 0.5 (binomial: outside with p < 0.012)
    with Collector(task, n_envs=2, n_workers=0, seed=0) as c:
        assert (c.rollout(_constant([0, 0, 0, -1])).achieved[:, 0, 2] < TABLE_Z + 0.005).all()


def test_a_task_without_a_grasping_gripper_refuses_grasped_starts():
    with pytest.raises(ValueError, match="grasp_starts"):
        Collector(TASKS["FetchPush"], n_envs=1, n_workers=0, grasp_starts=0.5)
