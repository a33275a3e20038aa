"""Imitation pretraining then RL fine-tuning as one command: `testbed train --init-from BC_RUN`."""

import csv
import json

import pytest

from tests.helpers import cli, scripted_demos


def _rows(run_dir):
    with open(run_dir / "metrics.csv") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def bc_run(tmp_path_factory):
    with scripted_demos(tmp_path_factory.mktemp("init"), "FetchReach") as root:
        out = root / "bc"
        res = cli("train", "--task", "FetchReach", "--agent", "bc", "--demos", "fetch-reach/scripted-v0",
                  "--epochs", "2", "--out", str(out), "passes=5", "activation=tanh")
        assert res.returncode == 0, res.stderr
        yield out


@pytest.mark.parametrize("agent", ["ddpg_her", "ppo"])
def test_fine_tuning_starts_from_the_bc_policy(bc_run, tmp_path, agent):
    # one tiny epoch: too little to learn FetchReach from scratch, so success comes from the bc weights
    tiny = (["n_cycles=1", "n_batches=5", "critic_warmup=1"] if agent == "ddpg_her"
            else ["n_cycles=1", "rollouts_per_cycle=1", "update_epochs=1"])
    out = tmp_path / agent
    res = cli("train", "--task", "FetchReach", "--agent", agent, "--epochs", "1", "--out", str(out),
              "--init-from", str(bc_run), *tiny)
    assert res.returncode == 0, res.stderr
    assert float(_rows(out)[0]["test_success_rate"]) >= 0.8
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["init_from"] == str(bc_run) and cfg["agent_config"]["hidden"] == 256
    scratch = tmp_path / f"{agent}_scratch"
    res = cli("train", "--task", "FetchReach", "--agent", agent, "--epochs", "1", "--out", str(scratch), *tiny,
              "hidden=256", "layers=3", "activation=tanh" if agent == "ppo" else "her=future")
    assert res.returncode == 0, res.stderr
    assert float(_rows(scratch)[0]["test_success_rate"]) <= 0.5


def test_init_from_bad_sources(bc_run, tmp_path):
    for args, needle in [
        (["--task", "FetchPush", "--agent", "ddpg_her", "--init-from", str(bc_run)], "was trained on FetchReach"),
        (["--task", "FetchReach", "--agent", "ddpg_her", "--init-from", str(tmp_path / "nothing")], "no run"),
        (["--task", "FetchReach", "--agent", "bc", "--demos", "fetch-reach/scripted-v0", "--init-from", str(bc_run)],
         "cannot start from another run"),
    ]:
        res = cli("train", *args, "--epochs", "1", "--out", str(tmp_path / "x"))
        assert res.returncode == 2 and needle in res.stderr and "Traceback" not in res.stderr, res.stderr
        assert not (tmp_path / "x").exists()
