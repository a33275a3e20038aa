import numpy as np
import pytest

from testbed.errors import UserError
from testbed.normalizer import Normalizer
from testbed.replay import EpisodeReplay, HerConfig
from testbed.tasks import TASKS
from testbed.types import Episodes


def _episodes(task, b, rng):
    t = task.horizon
    return Episodes(
        obs=rng.normal(size=(b, t + 1, task.obs_dim)).astype(np.float32),
        achieved=rng.normal(0, 0.05, size=(b, t + 1, task.goal_dim)).astype(np.float32),
        desired=np.repeat(rng.normal(0, 0.05, size=(b, 1, task.goal_dim)), t, 1).astype(np.float32),
        actions=rng.uniform(-1, 1, size=(b, t, task.act_dim)).astype(np.float32),
        rewards=np.zeros((b, t), np.float32), success=np.zeros((b, t), np.float32), seeds=np.arange(b),
    )


def test_her_rewards_equal_compute_reward_for_relabelled_goals():
    task = TASKS["FetchPush"]
    env = task.make_env().unwrapped
    rng = np.random.default_rng(0)
    replay = EpisodeReplay(10_000, task.horizon, task.obs_dim, task.goal_dim, task.act_dim)
    replay.add(_episodes(task, 8, rng))
    batch = replay.sample(4096, HerConfig("future", 4), task.reward, rng)
    np.testing.assert_allclose(batch.reward, env.compute_reward(batch.next_achieved, batch.goal, None))
    # about 80% of goals are relabelled to achieved goals of the same episode
    original = np.isin(batch.goal[:, 0], replay.desired[:, 0, 0])
    assert 0.75 < 1 - original.mean() < 0.85
    assert (batch.reward == 0).any() and (batch.reward == -1).any()


@pytest.mark.parametrize("strategy", ["future", "final", "episode"])
def test_relabelled_goals_come_from_the_right_steps(strategy):
    task = TASKS["FetchReach"]
    rng = np.random.default_rng(1)
    replay = EpisodeReplay(1000, task.horizon, task.obs_dim, task.goal_dim, task.act_dim)
    ep = _episodes(task, 1, rng)
    # encode the step index in the achieved goal so the sampled goal tells where it came from
    ep.achieved[0, :, 0] = np.arange(task.horizon + 1)
    ep.obs[0, :, 0] = np.arange(task.horizon + 1)
    ep.desired[0, :, 0] = -1
    replay.add(ep)
    b = replay.sample(2000, HerConfig(strategy, 1e9), task.reward, rng)
    t, goal_t = b.obs[:, 0], b.goal[:, 0]
    assert (goal_t >= 0).all()
    np.testing.assert_array_equal(b.hindsight, goal_t > t)  # a goal of a later step of the same episode
    if strategy == "future":
        assert (goal_t > t).all() and (goal_t <= task.horizon).all()
    elif strategy == "final":
        assert (goal_t == task.horizon).all()
    else:
        assert goal_t.min() == 0 and goal_t.max() == task.horizon


def test_none_keeps_goals_and_ring_overwrites_oldest():
    task = TASKS["FetchReach"]
    rng = np.random.default_rng(2)
    replay = EpisodeReplay(3 * task.horizon, task.horizon, task.obs_dim, task.goal_dim, task.act_dim)
    for _ in range(2):
        replay.add(_episodes(task, 2, rng))
    assert replay.size == 3 and replay.n_episodes == 4
    b = replay.sample(500, HerConfig("none"), task.reward, rng)
    assert np.isin(b.goal[:, 0], replay.desired[:, 0, 0]).all() and not b.hindsight.any()
    state = replay.state_dict()
    other = EpisodeReplay(3 * task.horizon, task.horizon, task.obs_dim, task.goal_dim, task.act_dim)
    other.load_state_dict(state)
    np.testing.assert_array_equal(other.obs, replay.obs)


def test_million_push_transitions_fit_in_a_gigabyte():
    task = TASKS["FetchPush"]
    replay = EpisodeReplay(1_000_000, task.horizon, task.obs_dim, task.goal_dim, task.act_dim)
    nbytes = sum(a.nbytes for a in (replay.obs, replay.achieved, replay.desired, replay.actions))
    assert nbytes < 1.0e9


def test_bad_her_config():
    with pytest.raises(UserError, match="valid: future"):
        HerConfig("futur")


def test_normalizer_matches_numpy_and_clips():
    rng = np.random.default_rng(0)
    x = rng.normal(3.0, 2.0, size=(5000, 4))
    n = Normalizer(4, clip=5.0)
    n.update(x[:2000])
    n.update(x[2000:])
    np.testing.assert_allclose(n.mean, x.mean(0), rtol=1e-5)
    np.testing.assert_allclose(n.std, x.std(0), rtol=1e-4)
    assert np.abs(n(x * 100)).max() == pytest.approx(5.0)
    m = Normalizer(4)
    m.load_state_dict(n.state_dict())
    np.testing.assert_allclose(m(x), n(x))


def test_moved_relabels_take_later_steps_where_the_object_has_left_its_place():
    """her_moved=1: every relabel of a row before the push takes a step after it at which the object lies
    beyond the threshold; rows after the push, with no such step left, take any later step."""
    task = TASKS["FetchPush"]
    rng = np.random.default_rng(3)
    replay = EpisodeReplay(1000, task.horizon, task.obs_dim, task.goal_dim, task.act_dim)
    ep = _episodes(task, 1, rng)
    ep.obs[0, :, 0] = np.arange(task.horizon + 1)  # the step, read back from the sampled obs
    ep.achieved[0] = 0.0
    ep.achieved[0, 30:, 0] = 0.1  # the object moves 10 cm at step 30 and stays
    ep.achieved[0, :, 1] = np.arange(task.horizon + 1) * 1e-4  # the goal's step, within the threshold
    ep.desired[0] = -1.0
    replay.add(ep)
    b = replay.sample(4000, HerConfig("future", 1e9, moved=1.0, away=task.distance_threshold), task.reward, rng)
    t, goal_t = b.obs[:, 0], np.rint(b.goal[:, 1] / 1e-4)
    before = t < 30
    assert (goal_t[before] >= 30).all() and (goal_t > t).all()
    assert goal_t[~before].min() == t[~before].min() + 1  # after the push: uniform later steps, as future
    plain = replay.sample(4000, HerConfig("future", 1e9), task.reward, rng)
    assert (np.rint(plain.goal[plain.obs[:, 0] < 30, 1] / 1e-4) < 30).mean() > 0.2
    with pytest.raises(UserError, match="needs her=future"):
        HerConfig("final", moved=0.5)


def test_next_relabels_take_the_next_step_so_the_transition_itself_earns_the_reward():
    """her_next=p: that share of future relabels take the goal achieved at t + 1; those rows earn the success
    reward (the step's own next achieved goal is the goal), the other relabels stay uniform later steps."""
    task = TASKS["FetchPush"]
    rng = np.random.default_rng(4)
    replay = EpisodeReplay(1000, task.horizon, task.obs_dim, task.goal_dim, task.act_dim)
    ep = _episodes(task, 2, rng)
    for e in range(2):
        ep.obs[e, :, 0] = np.arange(task.horizon + 1)
        ep.achieved[e, :, 1] = np.arange(task.horizon + 1)  # a step apart: 1 m, far beyond the threshold
    replay.add(ep)
    b = replay.sample(6000, HerConfig("future", 1e9, next=0.5), task.reward, rng)
    t, goal_t = b.obs[:, 0], np.rint(b.goal[:, 1])
    nxt = goal_t == t + 1
    assert (goal_t > t).all() and (b.reward[nxt] == 0).all() and (b.reward[~nxt] == -1).all()
    early = t < 25  # there, a plain future relabel takes t + 1 with probability 1 / (50 - t) <= 1/25
    assert 0.45 < nxt[early].mean() < 0.6 and b.hindsight.all()
    with pytest.raises(UserError, match="needs her=future"):
        HerConfig("episode", next=0.5)
