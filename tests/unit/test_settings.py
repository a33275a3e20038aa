"""Tuned settings shipped as data: named sets per task pattern, under the command line's overrides."""

import re
from pathlib import Path

import pytest

from agents.offpolicy_config import OffPolicyConfig
from testbed import settings
from testbed.errors import UserError
from testbed.loop import TrainConfig, from_run_dir, resolve
from testbed.types import Budget
from tests.helpers import cli

FILE = '''
[baselines]
[tuned."Fetch*"]
n_test = 20
batch_size = 512
[tuned.FetchPush]
batch_size = 1024
same_params = true
[fast."*"]
n_batches = 10
'''


def test_later_narrower_patterns_win(tmp_path):
    path = tmp_path / "agent.toml"
    path.write_text(FILE)
    assert settings.pick(path, "FetchPush") == {"n_test": 20, "batch_size": 1024, "same_params": True}
    assert settings.pick(path, "FetchSlide") == {"n_test": 20, "batch_size": 512}
    assert settings.pick(path, "HandReach") == {}
    assert settings.pick(path, "HandReach", "fast") == {"n_batches": 10}
    assert settings.pick(path, "FetchPush", "baselines") == settings.pick(path, "FetchPush", "defaults") == {}
    assert settings.names(path) == ["defaults", "baselines", "tuned", "fast"]
    with pytest.raises(UserError, match="unknown settings 'nope'; valid: defaults, baselines, tuned, fast"):
        settings.pick(path, "FetchPush", "nope")
    path.write_text("[tuned\nx=")
    with pytest.raises(UserError, match="malformed"):
        settings.load(path)
    assert settings.as_overrides({"same_params": True, "lr": 0.5}) == ["same_params=true", "lr=0.5"]


def test_baselines_is_the_config_defaults_and_the_three_known_differences():
    run = resolve("FetchPush", "ddpg_her", 0, ["settings=baselines"], Budget(epochs=1), Path("unused"))
    assert run.agent_cfg == OffPolicyConfig(init="xavier", norm_goals="her", same_params=True)
    assert run.train_cfg == TrainConfig() and set(run.settings_applied) == {
        "init=xavier", "norm_goals=her", "same_params=true"}
    defaults = resolve("FetchPush", "ddpg_her", 0, ["settings=defaults"], Budget(epochs=1), Path("unused"))
    assert defaults.agent_cfg == OffPolicyConfig() and defaults.settings_applied == ()


def test_shipped_sets_apply_under_the_command_line(tmp_path):
    run = resolve("FetchPush", "ddpg_her", 0, ["settings=workers8", "batch_size=64"], Budget(epochs=1),
                  tmp_path / "r")
    assert run.agent_cfg.workers == 8 and run.agent_cfg.batch_size == 64
    assert "workers=8" in run.settings_applied
    run.run_dir.mkdir()
    from testbed import runs

    runs.write_config(run.run_dir, run.config())
    again = from_run_dir(run.run_dir)
    assert again.settings == "workers8" and again.agent_cfg == run.agent_cfg
    with pytest.raises(UserError, match="unknown settings 'fastest'"):
        resolve("FetchPush", "ddpg_her", 0, ["settings=fastest"], Budget(epochs=1), Path("unused"))


def test_agents_command_shows_a_tasks_values():
    res = cli("agents", "--settings", "ddpg_her", "--task", "FetchPush", "--use", "workers8")
    assert res.returncode == 0, res.stderr
    line = next(ln for ln in res.stdout.splitlines() if "workers *" in ln)
    assert "8" in line and "named sets (settings=NAME): defaults, baselines" in res.stdout
    res = cli("agents", "--settings", "ddpg_her", "--task", "FetchPush", "--use", "nope")
    assert res.returncode == 2 and "unknown settings 'nope'" in res.stderr and "Traceback" not in res.stderr


def test_ddpg_her_ships_tuned_multi_worker_settings_but_not_for_reach():
    push = resolve("FetchPush", "ddpg_her", 0, [], Budget(epochs=1), Path("unused"))
    assert push.settings == "tuned" and push.agent_cfg.workers == 2 and push.train_cfg.n_test == 20
    assert (push.agent_cfg.n_step, push.agent_cfg.replay_priority, push.agent_cfg.init) == (3, "energy", "xavier")
    assert push.train_cfg.grasp_starts == 0.0  # grasped starts only where the gripper grasps
    pick = resolve("FetchPickAndPlace", "ddpg_her", 0, [], Budget(epochs=1), Path("unused"))
    assert pick.train_cfg.grasp_starts == 0.5 and pick.agent_cfg.n_step == 3 and pick.agent_cfg.init == "torch"
    assert resolve("FetchPickAndPlace", "ddpg_her", 0, ["grasp_starts=0"], Budget(epochs=1),
                   Path("unused")).train_cfg.grasp_starts == 0.0  # the command line wins
    hand = resolve("HandManipulateBlockRotateZ", "ddpg_her", 0, [], Budget(epochs=1), Path("unused")).agent_cfg
    assert (hand.workers, hand.n_step, hand.replay_priority, hand.init) == (2, 1, "uniform", "torch")
    reach = resolve("FetchReach", "ddpg_her", 0, [], Budget(epochs=1), Path("unused"))
    assert reach.agent_cfg == OffPolicyConfig() and reach.settings_applied == ()


def test_her_bc_ships_the_reference_recipe_and_keeps_its_own_defaults():
    from testbed.loop import resolve
    from testbed.types import Budget

    ref = resolve("FetchPickAndPlace", "her_bc", 0, ["settings=reference", "demos=x"], Budget(epochs=1), Path("u"))
    cfg = ref.agent_cfg
    assert (cfg.batch_size + cfg.demo_batch_size, cfg.demo_batch_size, cfg.demo_her) == (1024, 128, "future")
    assert (cfg.random_eps, cfg.noise_eps, cfg.n_cycles) == (0.1, 0.1, 20)
    plain = resolve("FetchPickAndPlace", "her_bc", 0, ["demos=x"], Budget(epochs=1), Path("u")).agent_cfg
    assert (plain.batch_size, plain.demo_batch_size, plain.demo_her) == (256, 128, "none")  # today's recipe


def test_a_set_from_a_file_of_its_own(tmp_path):
    one = tmp_path / "best.toml"
    one.write_text('[best."Fetch*"]\nbatch_size = 512\n')
    assert settings.pick(None, "FetchPush", str(one)) == {"batch_size": 512}
    assert settings.pick(None, "HandReach", f"{one}:best") == {}
    two = tmp_path / "two.toml"
    two.write_text('[a."*"]\nn_step = 3\n[b."*"]\nn_step = 5\n')
    assert settings.pick(None, "FetchPush", f"{two}:b") == {"n_step": 5}
    for choice, said in ((str(two), "holds 2 sets (a, b); name one"), (f"{two}:c", "has no set 'c'; its sets: a, b"),
                         (str(tmp_path / "none.toml"), "no settings file")):
        with pytest.raises(UserError, match="settings=") as e:
            settings.pick(None, "FetchPush", choice)
        assert said in str(e.value)


@pytest.mark.parametrize("key, value, said", [
    ("seed", -5, "seed must be a seed in [0, 2**32), got -5"), ("seed", "abc", "seed must be a seed"),
    ("seed", True, "seed must be a seed"), ("task", 3, "task must be a task name"),
    ("train", [1], "train must be a table of run settings"), ("agent_config", "x", "agent_config must be a table"),
    ("settings_applied", [1], "of the wrong kind"), ("init_from", 5, "of the wrong kind"),
    ("train", {"n_envs": "x"}, "n_envs must be an int"), ("budget", [], "budget must be a table"),
])
def test_a_config_json_of_any_wrong_shape_is_named(tmp_path, key, value, said):
    from testbed.loop import run_from_config

    cfg = resolve("FetchReach", "ddpg_her", 0, [], Budget(epochs=1), tmp_path).config()
    with pytest.raises(UserError) as e:
        run_from_config({**cfg, key: value}, tmp_path)
    assert said in str(e.value)
    with pytest.raises(UserError, match="is not a table"):
        run_from_config([cfg], tmp_path)


@pytest.mark.parametrize("agent, setting, said", [
    ("ppo", "init_log_std=1e9", "init_log_std must be in [-20, 2]"),
    ("pilco", "policy_lr=-1", "policy_lr must be in (0, 1], got -1"),
    ("dapg", "bc_lr=2", "bc_lr must be in (0, 1], got 2"),
    ("ddpgfd", "beta=3", "beta must be in [0, 1], got 3"),
    ("ddpgfd", "alpha=-1", "alpha must be in [0, 1], got -1"),
])
def test_the_field_walks_findings_are_refused(agent, setting, said, tmp_path):
    """Values the walk over every agent's numeric fields found accepted (bench/RESULTS.md, chapter 5)."""
    task = "dmc:cartpole-balance" if agent == "pilco" else "FetchReach"
    demos = ["demos=x"] if agent in ("dapg", "ddpgfd") else []
    with pytest.raises(UserError, match=re.escape(said)):
        resolve(task, agent, 0, [*demos, setting], Budget(epochs=1), tmp_path)


def test_a_run_larger_than_the_free_memory_is_refused_before_it_is_built(tmp_path):
    from testbed.loop import check_memory

    run = resolve("HandManipulateBlockRotateZ", "ddpg_her", 0, ["workers=2"], Budget(epochs=1), tmp_path)
    need = run.spec.memory(run.task, run.agent_cfg, 2)
    assert 0.6 * 2**30 < need < 0.8 * 2**30  # two replays of 1M Hand transitions: the 0.72 GiB checkpoint it writes
    check_memory(run, available=2 * need)
    with pytest.raises(UserError, match="would hold about 0.7 GiB .* 0.4 GiB available; lower buffer_size"):
        check_memory(run, available=int(0.4 * 2**30))
    res = cli("train", "--task", "FetchPush", "--agent", "td3_her", "--epochs", "1", "--out", str(tmp_path / "big"),
              "buffer_size=100000000", "workers=8")
    assert res.returncode == 2 and "GiB available" in res.stderr and not (tmp_path / "big").exists()
