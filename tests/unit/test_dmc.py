"""The dm-control adapter: gymnasium interface, seeding, rewards, success, and the Collector on top."""

import mujoco
import numpy as np
import pytest

from testbed.collect import STATE_SPEC, Collector
from testbed.errors import UserError
from testbed.tasks import TASKS

DMC = [name for name, t in TASKS.items() if t.family == "dmc"]


def _run(env, seed: int, steps: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=seed)
    o, r = [obs["observation"]], []
    for _ in range(steps):
        obs, reward, terminated, truncated, info = env.step(rng.uniform(-1, 1, env.action_space.shape))
        assert not terminated and info["is_success"] in (0.0, 1.0)
        o.append(obs["observation"])
        r.append(reward)
    return np.array(o), np.array(r)


@pytest.mark.parametrize("name", DMC)
def test_adapter_steps_seeds_and_rewards(name):
    task = TASKS[name]
    env = task.make_env()
    assert env.action_space.shape == (task.act_dim,) and env.action_space.low.min() == -1.0
    obs, info = env.reset(seed=0)
    assert obs["observation"].shape == (task.obs_dim,)
    assert obs["achieved_goal"].shape == (0,) and obs["desired_goal"].shape == (0,)
    a_obs, a_rew = _run(env, 3, 20)
    b_obs, b_rew = _run(env, 3, 20)
    c_obs, _ = _run(env, 4, 20)
    np.testing.assert_array_equal(a_obs, b_obs)
    np.testing.assert_array_equal(a_rew, b_rew)
    assert not np.allclose(a_obs[0], c_obs[0])  # the seed reaches dm-control's initial state
    assert ((0.0 <= a_rew) & (a_rew <= 1.0)).all()
    assert task.reward_type == "sparse" or a_rew.max() > 0  # cart-pole's reward is dense
    env.close()


def test_time_limit_and_control_step():
    env = TASKS["dmc:cartpole-swingup"].make_env()
    env.reset(seed=0)
    u = env.unwrapped
    t0 = u.physics.data.time
    for _ in range(TASKS["dmc:cartpole-swingup"].horizon):
        *_, terminated, truncated, _ = env.step(np.zeros(1))
    assert truncated and not terminated  # gymnasium's TimeLimit ends the episode at the task horizon
    np.testing.assert_allclose(u.physics.data.time - t0, 0.1 * TASKS["dmc:cartpole-swingup"].horizon)


def test_cartpole_success_criterion():
    env = TASKS["dmc:cartpole-swingup"].make_env().unwrapped
    obs, info = env.reset(seed=0)
    assert info["is_success"] == 0.0 and obs["observation"][1] < -0.99  # starts hanging down
    cases = [([0.0, 0.0], [0.0, 0.0], True), ([0.2, 0.25], [1.0, -0.9], True), ([0.3, 0.0], [0.0, 0.0], False),
             ([0.0, 0.4], [0.0, 0.0], False), ([0.0, 0.0], [0.0, 1.5], False)]  # off centre, tilted, spinning
    for qpos, qvel, ok in cases:
        with env.physics.reset_context():
            env.physics.data.qpos[:] = qpos
            env.physics.data.qvel[:] = qvel
        assert env._success(env.physics) == ok, (qpos, qvel)


def test_collector_records_and_replays_states():
    task = TASKS["dmc:cartpole-swingup"]

    def policy(o):
        return np.tile(np.sin(np.arange(o["observation"].shape[0]))[:, None], (1, 1))

    with Collector(task, n_envs=2, n_workers=1, seed=0, record_states=True) as a, \
            Collector(task, n_envs=2, n_workers=0, seed=0) as b:
        ea, eb = a.rollout(policy), b.rollout(policy)
    np.testing.assert_allclose(ea.obs, eb.obs)
    assert ea.obs.shape == (2, task.horizon + 1, 5) and ea.achieved.shape == (2, task.horizon + 1, 0)
    assert ((0 <= ea.rewards) & (ea.rewards <= 1)).all()
    # the recorded MuJoCo state replays a step exactly
    env = task.make_env().unwrapped
    env.reset(seed=int(ea.seeds[0]))
    t = 7
    mujoco.mj_setState(env.model, env.data, ea.states[0, t], STATE_SPEC)
    obs, *_ = env.step(ea.actions[0, t])
    np.testing.assert_allclose(obs["observation"], ea.obs[0, t + 1], atol=1e-5)


def test_goal_rewards_are_refused():
    task = TASKS["dmc:cartpole-swingup"]
    assert task.goal_dim == 0 and task.reward_range == (0.0, 1.0)
    with pytest.raises(UserError, match="has no goals"):
        task.reward(np.zeros((1, 0)), np.zeros((1, 0)))


def test_pilco_serves_dmc_and_reach_but_not_hand(tmp_path):
    from testbed.loop import resolve
    from testbed.registry import get_agent
    from testbed.types import Budget

    spec = get_agent("pilco")
    assert spec.family == "model-based"
    assert spec.supports(TASKS["dmc:cartpole-swingup"]) and spec.supports(TASKS["FetchReach"])
    assert not spec.supports(TASKS["HandManipulateBlock"])
    with pytest.raises(UserError, match="cannot serve task 'HandManipulateBlock'"):
        resolve("HandManipulateBlock", "pilco", 0, [], Budget(epochs=1), tmp_path / "run")
