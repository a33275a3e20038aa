"""The listing commands: tasks, agents, and an agent's settings with their documented defaults."""

from tests.helpers import cli


def test_tasks_and_agents_tables():
    res = cli("tasks")
    assert res.returncode == 0 and "FetchPickAndPlace-dense" in res.stdout and "HandManipulateEgg" in res.stdout
    res = cli("agents")
    assert res.returncode == 0
    for name in ("ddpg", "ddpg_her", "td3_her", "sac_her", "ppo", "bc"):
        assert f" {name} " in res.stdout


def test_agent_settings_show_defaults_and_docs():
    res = cli("agents", "--settings", "ddpg_her")
    assert res.returncode == 0, res.stderr
    out = " ".join(res.stdout.split())
    assert "batch_size" in out and "256" in out and "transitions per gradient step" in out
    assert "n_test" in out and "'future'" in out
