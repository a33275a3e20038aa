import numpy as np

from testbed.collect import Collector
from testbed.tasks import TASKS


def _random_policy(seed):
    rng = np.random.default_rng(seed)
    return lambda o: rng.uniform(-1, 1, (o["observation"].shape[0], 4))


def test_workers_and_in_process_give_the_same_episodes():
    task = TASKS["FetchPush"]
    with Collector(task, n_envs=3, n_workers=1, seed=5) as a, Collector(task, n_envs=3, n_workers=0, seed=5) as b:
        ea, eb = a.rollout(_random_policy(0)), b.rollout(_random_policy(0))
    np.testing.assert_array_equal(ea.seeds, eb.seeds)
    np.testing.assert_allclose(ea.obs, eb.obs)
    assert a.env_steps == 3 * task.horizon
    # the env's reward is the task's batched reward of the next achieved goal
    np.testing.assert_allclose(ea.rewards, task.reward(ea.achieved[:, 1:].reshape(-1, 3),
                                                       ea.desired.reshape(-1, 3)).reshape(3, -1), atol=1e-6)


def test_test_stream_does_not_count_and_state_round_trips():
    task = TASKS["FetchReach"]
    with Collector(task, n_envs=2, n_workers=0, seed=1) as c:
        c.rollout(_random_policy(1), stream="test")
        assert c.env_steps == 0
        state = c.state_dict()
        first = c.rollout(_random_policy(2)).seeds
        c.load_state_dict(state)
        assert (c.rollout(_random_policy(2)).seeds == first).all()


def test_fast_observation_path_matches_the_env():
    import pytest

    from testbed.fastenv import speed_up

    for name in ("FetchPush", "HandManipulateEgg"):
        task = TASKS[name]
        plain, fast = task.make_env().unwrapped, speed_up(task.make_env().unwrapped)
        assert fast._utils is not plain._utils
        rng = np.random.default_rng(0)
        for env in (plain, fast):
            env.reset(seed=4)
        for _ in range(20):
            a = rng.uniform(-1, 1, task.act_dim)
            o1, o2 = plain.step(a)[0], fast.step(a)[0]
            for k in o1:
                assert o1[k] == pytest.approx(o2[k], abs=0), k


def test_a_dead_worker_is_an_error_not_a_hang():
    import os
    import signal

    import pytest

    c = Collector(TASKS["FetchReach"], n_envs=2, n_workers=1, seed=0)
    try:
        os.kill(c._procs[0].pid, signal.SIGKILL)
        c._procs[0].join(timeout=5)
        from testbed.errors import WorkerDied

        with pytest.raises(WorkerDied, match=r"worker 0 died \(killed by signal 9\); .* run the command again"):
            c.rollout(lambda o: np.zeros((2, 4), np.float32))
        with pytest.raises(WorkerDied, match="worker 0 died"):  # asked for its CPU time: the same line
            c.worker_cpu_s()
    finally:
        c.close()


def test_a_rollout_can_start_from_recorded_states_and_goals():
    """Resets to demo states: the marked envs begin exactly at a recorded state, pursuing its episode's goal,
    and from there step as the recording did; the unmarked env resets from its seed as usual."""
    from demos.experts import scripted_expert
    from testbed.types import Starts

    task = TASKS["FetchPush"]
    expert = scripted_expert("FetchPush")
    with Collector(task, 3, 1, seed=0, record_states=True) as c:
        rec = c.rollout(expert)
        t = 10
        starts = Starts(np.array([True, False, True]), rec.states[:, t], rec.desired[:, t].astype(np.float64))
        steps = iter(range(task.horizon))

        def recorded_actions(o):  # the recording's actions from step t on
            return rec.actions[:, min(t + next(steps), task.horizon - 1)]

        ep = c.rollout(recorded_actions, starts=starts, seeds=rec.seeds)
    for i in (0, 2):
        np.testing.assert_allclose(ep.obs[i, 0], rec.obs[i, t], atol=1e-6)
        np.testing.assert_allclose(ep.desired[i, 0], rec.desired[i, t], atol=1e-6)
        np.testing.assert_allclose(ep.obs[i, 1:5], rec.obs[i, t + 1:t + 5], atol=1e-5)  # same actions, same path
    np.testing.assert_allclose(ep.obs[1, 0], rec.obs[1, 0], atol=1e-6)  # a plain reset from the same seed


def test_the_policy_is_told_where_each_episode_starts():
    """obs["step"]: the steps into the episode, 0 at its start (a planner restarts its warm start there)."""
    task = TASKS["FetchReach"]
    seen = []

    def policy(o):
        seen.append(o["step"].copy())
        return np.zeros((o["observation"].shape[0], task.act_dim))

    with Collector(task, n_envs=2, n_workers=0, seed=1) as c:
        c.rollout(policy)
        c.rollout(policy, stream="test")
    steps = np.array(seen)
    assert steps.shape == (2 * task.horizon, 2)
    np.testing.assert_array_equal(steps[:, 0], np.tile(np.arange(task.horizon), 2))


def test_worker_cpu_is_counted_and_grows_with_the_workers_steps():
    task = TASKS["FetchPush"]
    with Collector(task, n_envs=4, n_workers=1, seed=0) as c, Collector(task, n_envs=4, n_workers=0, seed=0) as alone:
        before = c.worker_cpu_s()
        for _ in range(3):
            c.rollout(_random_policy(0))
        # the worker stepped half of 3 x 4 x 50 env steps (~1 ms each): well over 0.1 CPU-s
        assert c.worker_cpu_s() - before > 0.1
        assert alone.worker_cpu_s() == 0.0
