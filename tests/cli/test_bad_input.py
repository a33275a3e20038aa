"""Bad input through the real CLI: one line on stderr, exit code 2, no traceback, nothing overwritten."""

import json
import re

import pytest

from tests.helpers import cli


def _assert_clean_error(res, *needles):
    assert res.returncode == 2, (res.returncode, res.stderr)
    assert "Traceback" not in res.stderr
    lines = [ln for ln in res.stderr.strip().splitlines() if ln]
    assert len(lines) == 1, res.stderr
    assert not re.search(r"[A-Z]\w*(Error|Exception)\b", lines[0]), f"names an exception class: {lines[0]}"
    for n in needles:
        assert n in lines[0], lines[0]


@pytest.mark.parametrize(
    "args, needles",
    [
        (["train", "--task", "FetchPsh", "--agent", "ddpg_her"], ["unknown task", "FetchPush"]),
        (["train", "--task", "FetchPush", "--agent", "dqn"], ["unknown agent", "ddpg_her"]),
        (["train", "--task", "FetchPush", "--agent", "ddpg_her", "gama=0.9"], ["unknown setting", "gamma"]),
        (["train", "--task", "FetchPush", "--agent", "ddpg_her", "batch_size=abc"], ["batch_size", "int"]),
        (["train", "--task", "FetchPush", "--agent", "ddpg_her", "gamma=1.5"], ["gamma"]),
        (["train", "--task", "FetchPush", "--agent", "ddpg_her", "her=futur"], ["her must be one of future, final"]),
        (["train", "--task", "FetchPush", "--agent", "ddpg_her", "nonsense"], ["field=value"]),
        (["train", "--task", "FetchPush", "--agent", "ddpg_her", "--epochs", "0"], ["--epochs"]),
        (["train", "--task", "FetchPush", "--agent", "ddpg_her", "--epochs", "x"], ["epochs"]),
        (["train", "--task", "FetchPush", "--agent", "ddpg_her", "--until", "0"], ["--until", "(0, 1]"]),
        (["train", "--task", "FetchPush", "--agent", "ddpg_her", "--until", "nan"], ["--until", "(0, 1]"]),
        (["train", "--task", "FetchPush", "--agent", "ddpg_her", "--until", "most"], ["until"]),
        (["train", "--task", "FetchPush", "--agent", "ddpg_her", "grasp_starts=0.5"], ["grasp_starts", "PickAndPlace"]),
        (["train", "--task", "FetchPickAndPlace", "--agent", "ddpg_her", "grasp_starts=2"], ["grasp_starts", "[0, 1]"]),
        (["train", "--task", "dmc:cartpole-swingup", "--agent", "ddpg_her"], ["cannot serve task"]),
        (["train", "--task", "dmc:cartpole-swingup", "--agent", "ppo"], ["cannot serve task"]),
        (["train", "--task", "FetchPush", "--agent", "ppo", "max_grad_norm=-1"], ["max_grad_norm must be > 0, got -1"]),
        (["train", "--task", "FetchPush", "--agent", "ppo", "vf_coef=-1"], ["vf_coef must be > 0, got -1"]),
        (["train", "--task", "FetchPush", "--agent", "ddpg_her", "--eval-every", "0"], ["--eval-every"]),
        (["train", "--task", "FetchPush", "--agent", "ddpg_her", "n_envs=1e9"],
         ["n_envs must be in [1, 1,024], got 1,000,000,000"]),
        (["train", "--task", "FetchPush", "--agent", "ddpg_her", "torch_threads=100000"],
         ["torch_threads must be in [0, 256]"]),
        (["train", "--task", "FetchPush", "--agent", "ddpg_her", "hidden=1e6"], ["hidden must be in [1, 16,384]"]),
        (["train", "--task", "FetchPush", "--agent", "ppo", "minibatch=1e9"],
         ["minibatch must be in [1, 1,000,000], got 1,000,000,000"]),
        (["compare", "--preset", "huge"], ["unknown preset", "quick"]),
        (["eval", "/nonexistent/run"], ["no run"]),
    ],
)
def test_bad_names_and_numbers(args, needles, tmp_path):
    _assert_clean_error(cli(*args, cwd=tmp_path), *needles)


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "reach"
    res = cli("train", "--task", "FetchReach", "--agent", "ddpg_her", "--epochs", "1", "--out", str(out),
                  "n_cycles=1", "n_batches=2")
    assert res.returncode == 0, res.stderr
    return out


def test_out_that_holds_a_run_is_never_overwritten(finished_run):
    before = (finished_run / "metrics.csv").read_bytes()
    res = cli("train", "--task", "FetchReach", "--agent", "ddpg_her", "--epochs", "1", "--out", str(finished_run))
    _assert_clean_error(res, "already exists")
    assert (finished_run / "metrics.csv").read_bytes() == before


def test_resume_with_another_task_or_agent(finished_run):
    _assert_clean_error(cli("train", "--resume", str(finished_run), "--task", "FetchPush"), "task", "FetchReach")
    _assert_clean_error(cli("train", "--resume", str(finished_run), "--agent", "ppo"), "agent", "ddpg_her")


def test_missing_and_corrupt_checkpoint(finished_run, tmp_path):
    copy = tmp_path / "copy"
    copy.mkdir()
    (copy / "config.json").write_text((finished_run / "config.json").read_text())
    _assert_clean_error(cli("eval", str(copy)), "no checkpoint")
    (copy / "checkpoint.pt").write_bytes(b"not a checkpoint at all")
    _assert_clean_error(cli("eval", str(copy)), "corrupt")
    (copy / "config.json").write_text("{broken")
    _assert_clean_error(cli("eval", str(copy)), "corrupt")


def test_eval_reports_success_and_records_a_gif(finished_run, tmp_path):
    gif = tmp_path / "reach.gif"
    res = cli("eval", str(finished_run), "--episodes", "2", "--video", str(gif))
    assert res.returncode == 0, res.stderr
    assert "test success" in res.stdout
    assert gif.exists() and gif.stat().st_size > 1000
    _assert_clean_error(cli("eval", str(finished_run), "--video", str(gif)), "already exists")


def test_config_records_resolved_settings_and_versions(finished_run):
    cfg = json.loads((finished_run / "config.json").read_text())
    assert cfg["agent_config"]["n_cycles"] == 1 and cfg["agent_config"]["gamma"] == 0.0
    assert cfg["versions"]["mujoco"].startswith("3.11")
    header = (finished_run / "metrics.csv").read_text().splitlines()[0]
    assert header.startswith("epoch,env_steps,wall_s,cpu_s,test_success_rate,test_return,train_success_rate")


def test_wording_cases_of_the_hostile_review(finished_run, tmp_path):
    """Issue 29's low-severity cases: each one line and exit 2, nothing written."""
    _assert_clean_error(cli("train", "--resume", str(finished_run), "--steps", "10"), "is below the")
    grid = str(tmp_path / "g.toml")
    _assert_clean_error(cli("compare", "--preset", "smoke", "--grid", grid, "--dry-run"), "name two grids")
    _assert_clean_error(cli("compare", "--grid", str(tmp_path), "--dry-run"), "cannot read it (is a directory)")
    for agent, setting, said in (("td3_her", "min_over=3", "more than the 2 critics"),
                                 ("ddpg_her", "min_over=2", "min_over is for td3_her and sac_her")):
        _assert_clean_error(cli("train", "--task", "FetchReach", "--agent", agent, "--epochs", "1", setting,
                                "--out", str(tmp_path / agent)), said)
        assert not (tmp_path / agent).exists()
