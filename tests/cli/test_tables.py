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


def test_piped_tables_print_whole_without_columns():
    """`testbed tasks | grep ...` sees every name whole: with stdout a pipe and no COLUMNS, no cut names."""
    import os
    import subprocess
    import sys

    from testbed.tasks import TASKS
    from tests.helpers import REPO

    env = {k: v for k, v in os.environ.items() if k != "COLUMNS"}
    out = subprocess.run([sys.executable, "-m", "testbed.cli", "tasks"], capture_output=True, text=True, cwd=REPO,
                         env=env, timeout=120).stdout
    assert "…" not in out and all(f" {name} " in out for name in TASKS)
