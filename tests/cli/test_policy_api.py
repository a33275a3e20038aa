"""The Python API: a trained run's policy acts in a plain gymnasium loop, from its folder or an exported file."""

import json

import gymnasium as gym
import numpy as np
import pytest

import testbed
from testbed.errors import UserError
from tests.cli.test_bad_input import _assert_clean_error
from tests.helpers import cli


def test_an_exported_policy_acts_in_a_plain_gymnasium_loop(tmp_path):
    run = tmp_path / "run"
    res = cli("train", "--task", "FetchReach", "--agent", "ddpg_her", "--steps", "4000", "--until", "0.9",
              "--out", str(run))
    assert res.returncode == 0, res.stderr
    assert (run / "policy.pt").stat().st_size < (run / "checkpoint.pt").stat().st_size / 2  # no replay in it
    res = cli("export", str(run), "--out", str(tmp_path / "policy.pt"))
    assert res.returncode == 0, res.stderr
    _assert_clean_error(cli("export", str(run), "--out", str(tmp_path / "policy.pt")), "exists")

    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    policy = testbed.load_policy(tmp_path / "policy.pt")
    assert policy.task.name == "FetchReach" and policy.agent_name == "ddpg_her"
    env = gym.make("FetchReach-v4")
    successes = []
    for episode in range(10):
        obs, _ = env.reset(seed=1000 + episode)
        for _ in range(50):
            obs, _, _, _, info = env.step(policy.predict(obs, deterministic=True))
        successes.append(info["is_success"])
    env.close()
    assert np.mean(successes) >= 0.7, successes  # the run tested >= 0.9; a plain env reaches its goals too
    same = testbed.load_policy(run)  # the run folder's policy.pt: the same actions
    batch = {k: np.stack([obs[k], obs[k]]) for k in ("observation", "achieved_goal", "desired_goal")}
    assert same.predict(batch).shape == (2, 4)
    np.testing.assert_allclose(same.predict(obs), policy.predict(obs))
    with pytest.raises(UserError, match="not a readable policy file"):
        (tmp_path / "junk.pt").write_bytes(b"not a policy")
        testbed.load_policy(tmp_path / "junk.pt")
    with pytest.raises(UserError, match="missing desired_goal"):
        policy.predict({"observation": obs["observation"], "achieved_goal": obs["achieved_goal"]})


def test_train_from_python_returns_the_run_folder(tmp_path):
    run_dir = testbed.train("FetchReach", "ddpg_her", steps=200, out=tmp_path / "r", n_cycles=2, n_test=1)
    assert (run_dir / "metrics.csv").exists() and (run_dir / "policy.pt").exists()
    with pytest.raises(UserError, match="unknown setting 'n_cyclez'"):
        testbed.train("FetchReach", "ddpg_her", steps=200, out=tmp_path / "s", n_cyclez=2)
    part = testbed.train("FetchReach", "mpc_mlp", steps=100, out=tmp_path / "p", planner="cem", n_test=1,
                         rollouts_per_epoch=1, planner_settings={"population": 8, "iterations": 1},
                         **{"model.hidden": 16})
    applied = json.loads((part / "config.json").read_text())["agent_config"]
    assert applied["planner"] == "cem" and applied["planner_settings"] == {"population": 8, "iterations": 1}
    assert applied["model_settings"] == {"hidden": 16}
