"""Demonstrations as replay data for the learners that keep them beside their own (her_bc, ddpgfd, rlpd)."""

from __future__ import annotations

import numpy as np

from demos import dataset as ds
from testbed.replay import EpisodeReplay
from testbed.tasks import Task
from testbed.types import Batch, Episodes


def load_demos(task: Task, dataset_id: str) -> Episodes:
    """Every episode of the dataset (a missing, corrupt or other-task dataset raises UserError)."""
    return ds.to_episodes(ds.load(dataset_id), task)


def demo_replay(task: Task, episodes: Episodes) -> EpisodeReplay:
    """A replay holding exactly the demo episodes, never overwritten."""
    replay = EpisodeReplay(episodes.actions.shape[0] * task.horizon, task.horizon, task.obs_dim, task.goal_dim,
                           task.act_dim)
    replay.add(episodes)
    return replay


def concat(a: Batch, b: Batch) -> Batch:
    """The rows of batch a followed by those of b. (N, ...), (M, ...) -> (N + M, ...)"""
    return Batch(*(np.concatenate([x, y]) for x, y in zip(a, b)))
