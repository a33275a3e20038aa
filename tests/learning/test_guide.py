"""agents/guide.py: a reach skill learned from the agent's own transitions walks the gripper to the object."""

import dataclasses

import numpy as np
import pytest

from agents.guide import ReachGuide, reach_task
from agents.offpolicy import OffPolicyAgent
from agents.offpolicy_config import OffPolicyConfig, memory_bytes
from testbed.collect import Collector
from testbed.errors import UserError
from testbed.tasks import get_task
from testbed.types import Budget


def moved_share(task_name: str, guide: float, epochs: int) -> tuple[float, OffPolicyAgent]:
    """The share of training episodes in which the block moved > 5 cm, over `epochs` epochs of 10 cycles."""
    task = get_task(task_name)
    agent = OffPolicyAgent(task, OffPolicyConfig(guide=guide, n_cycles=10), "ddpg", 0)
    moved = []
    observe = agent.observe

    def watch(ep, worker=0):
        moved.append(np.linalg.norm(ep.achieved[:, 1:] - ep.achieved[:, :1], axis=-1).max(1))
        observe(ep, worker)

    agent.observe = watch
    with Collector(task, n_envs=2, n_workers=0, seed=0) as c:
        for _ in agent.learn(c, Budget(epochs=epochs)):
            pass
    return float(np.mean(np.concatenate(moved) > 0.05)), agent


def test_the_guide_learns_to_reach_the_block_and_moves_it_far_more_often():
    """3,000 env steps of FetchPush: the reach learner walks the gripper to the block in most guided episodes,
    and the block moves > 5 cm in at least twice as many training episodes as without the guide."""
    plain, _ = moved_share("FetchPush", 0.0, 3)
    guided, agent = moved_share("FetchPush", 1.0, 3)
    assert guided >= max(2 * plain, 0.1), (plain, guided)
    task = get_task("FetchPush")
    with Collector(task, n_envs=10, n_workers=0, seed=1) as c:
        ep = c.rollout(lambda o: agent.act(o, explore=True))
    gap = np.linalg.norm(ep.obs[:, :, 0:3] - ep.obs[:, :, 3:6], axis=-1).min(1)  # gripper to block, (B,)
    assert np.mean(gap <= task.distance_threshold + 0.01) >= 0.7, gap
    # test episodes are never guided: acting greedily is the actor alone
    x = agent._inputs(ep.obs[:, 0], ep.desired[:, 0])
    greedy = agent.act({"observation": ep.obs[:, 0], "achieved_goal": ep.achieved[:, 0],
                        "desired_goal": ep.desired[:, 0], "step": np.zeros(10, int)}, explore=False)
    assert np.allclose(greedy, agent.nets.actor(x).detach().numpy(), atol=1e-6)


def test_guided_episodes_hand_over_at_the_threshold_or_after_guide_steps():
    task = get_task("FetchPush")
    cfg = OffPolicyConfig(guide=1.0, guide_steps=3)
    guide = ReachGuide(task, cfg, np.random.default_rng(0), lambda t: OffPolicyAgent(t, OffPolicyConfig(), "ddpg"))
    o = np.zeros((2, task.obs_dim), np.float32)
    o[1, 3:6] = (0.3, 0.0, 0.0)  # env 1: the block 30 cm from the gripper; env 0: at the gripper
    actor = np.full((2, task.act_dim), 0.5, np.float32)
    steps = [guide.steer({"observation": o, "step": np.full(2, t)}, actor) for t in range(5)]
    assert np.array_equal(steps[0][0], actor[0])  # within the threshold at once: the actor acts
    assert all(not np.array_equal(s[1], actor[1]) for s in steps[:3])  # the reach policy, for 3 steps
    assert all(np.array_equal(s, actor) for s in steps[3:])  # then the actor, for good
    cfg_half = dataclasses.replace(cfg, guide=0.5, guide_steps=20)
    half = ReachGuide(task, cfg_half, np.random.default_rng(0), lambda t: OffPolicyAgent(t, OffPolicyConfig(), "ddpg"))
    shares = []
    for _ in range(200):
        half.steer({"observation": np.repeat(o[1:], 50, 0), "step": np.zeros(50, int)}, np.zeros((50, 4)))
        shares.append(half.guided.mean())
    assert abs(np.mean(shares) - 0.5) < 0.03


def test_the_reach_task_reads_the_gripper_and_is_refused_without_an_object():
    push = get_task("FetchPush")
    reach = reach_task(push)
    assert reach.achieved_slice == push.gripper_slice == (0, 3) and reach.distance_threshold == push.distance_threshold
    for name in ("FetchReach", "HandManipulateBlockRotateZ"):
        with pytest.raises(UserError, match="guide needs a Fetch task with an object"):
            reach_task(get_task(name))


def test_the_reach_episodes_are_the_gripper_towards_the_block():
    task = get_task("FetchPush")
    with Collector(task, n_envs=2, n_workers=0, seed=0) as c:
        ep = c.rollout(lambda o: np.random.default_rng(0).uniform(-1, 1, (2, 4)))
    guide = ReachGuide(task, OffPolicyConfig(guide=1.0), np.random.default_rng(0),
                       lambda t: OffPolicyAgent(t, OffPolicyConfig(), "ddpg"))
    r = guide.as_reach(ep)
    assert np.array_equal(r.achieved, ep.obs[..., 0:3]) and np.array_equal(r.desired, ep.obs[:, :-1, 3:6])
    gap = np.linalg.norm(ep.obs[:, 1:, 0:3] - ep.obs[:, :-1, 3:6], axis=-1)
    assert np.array_equal(r.rewards, np.where(gap <= task.distance_threshold, 0.0, -1.0).astype(np.float32))


def test_the_guide_resumes_and_is_counted_in_memory(tmp_path):
    task = get_task("FetchPush")
    _, agent = moved_share("FetchPush", 0.5, 1)
    again = OffPolicyAgent(task, agent.cfg, "ddpg", 0)
    again.load_state_dict(agent.state_dict())
    o = {"observation": np.random.default_rng(0).normal(size=(3, task.obs_dim)).astype(np.float32)}
    o |= {"achieved_goal": o["observation"][:, 3:6], "desired_goal": o["observation"][:, 0:3]}
    assert np.array_equal(again.guide.learner.act(o, explore=False), agent.guide.learner.act(o, explore=False))
    assert again.guide.learner.replay.n_transitions == agent.guide.learner.replay.n_transitions > 0
    assert memory_bytes(task, agent.cfg, 2) > memory_bytes(task, OffPolicyConfig(), 2)
