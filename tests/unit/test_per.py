"""Prioritised sampling and n-step returns: exact against brute force."""

import numpy as np

from testbed.per import SumTree, importance_weights, sample_slots
from testbed.replay import EpisodeReplay
from testbed.tasks import TASKS
from testbed.types import Episodes


def test_sum_tree_sums_and_finds_like_a_cumulative_sum():
    rng = np.random.default_rng(0)
    tree = SumTree(37)
    p = rng.random(37)
    tree.set(np.arange(37), p)
    tree.set(np.array([3, 3, 20]), np.array([5.0, 5.0, 0.0]))  # repeated index, and a zeroed leaf
    p[3], p[20] = 5.0, 0.0
    assert np.isclose(tree.total, p.sum())
    u = rng.random(1000) * p.sum()
    assert np.array_equal(tree.find(u), np.searchsorted(np.cumsum(p), u, side="right"))


def test_sampling_follows_priorities_and_weights_correct_them():
    rng = np.random.default_rng(1)
    tree = SumTree(4)
    tree.set(np.arange(4), np.array([1.0, 2.0, 3.0, 0.0]))
    slots = np.concatenate([sample_slots(tree, 600, rng) for _ in range(20)])
    freq = np.bincount(slots, minlength=4) / slots.size
    assert np.allclose(freq, [1 / 6, 2 / 6, 3 / 6, 0.0], atol=0.01)
    w = importance_weights(tree, np.array([0, 1, 2]), held=3, beta=1.0)
    assert np.allclose(w, [1.0, 0.5, 1 / 3])  # (N P)^-1, scaled to max 1
    # normalised by the buffer's largest weight (its smallest priority), not the batch's: a batch without
    # slot 0 keeps the same weights
    assert np.allclose(importance_weights(tree, np.array([1, 2]), held=3, beta=1.0), [0.5, 1 / 3])
    assert tree.min_positive == 1.0
    tree.set(np.array([0]), np.array([0.0]))  # an emptied leaf does not count as the smallest
    assert tree.min_positive == 2.0
    other = SumTree(4)
    other.load_state_dict(tree.state_dict())
    assert other.min_positive == 2.0


def test_n_step_return_matches_a_loop_and_stops_at_the_horizon():
    task = TASKS["FetchReach"]
    rng = np.random.default_rng(2)
    t_max, b = task.horizon, 3
    f32 = np.float32
    ep = Episodes(rng.normal(size=(b, t_max + 1, task.obs_dim)).astype(f32),
                  rng.normal(scale=0.05, size=(b, t_max + 1, 3)).astype(f32),
                  rng.normal(scale=0.05, size=(b, t_max, 3)).astype(f32), np.zeros((b, t_max, 4), f32),
                  np.zeros((b, t_max), f32), np.zeros((b, t_max), f32), np.arange(b))
    replay = EpisodeReplay(10 * t_max, t_max, task.obs_dim, 3, 4)
    replay.add(ep)
    e, t = np.array([0, 1, 2, 2]), np.array([0, 10, t_max - 2, t_max - 1])
    goal = ep.achieved[e, t + 1] + 0.01
    gamma, n = 0.9, 5
    ret, obs_n, disc = replay.n_step(e, t, goal, n, gamma, task.reward)
    for i in range(len(e)):
        steps = min(n, t_max - t[i])
        want = sum(gamma**k * task.reward(ep.achieved[e[i], t[i] + 1 + k][None], goal[i][None])[0]
                   for k in range(steps))
        assert np.isclose(ret[i], want, atol=1e-5)
        assert np.array_equal(obs_n[i], ep.obs[e[i], t[i] + steps]) and np.isclose(disc[i], gamma**steps)
