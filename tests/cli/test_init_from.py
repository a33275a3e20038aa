"""Imitation pretraining then RL fine-tuning as one command: `testbed train --init-from BC_RUN`."""

import csv
import json

import numpy as np
import pytest
import torch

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


def test_a_fine_tune_killed_before_its_first_epoch_resumes_from_the_bc_policy(bc_run, tmp_path):
    """A resume that finds no checkpoint starts the run over, and a fine-tune's start is its source policy,
    not a fresh network (which the same tiny epoch leaves at <= 0.5, the test above)."""
    out = tmp_path / "killed"
    tiny = ["n_cycles=1", "n_batches=5", "critic_warmup=1"]
    res = cli("train", "--task", "FetchReach", "--agent", "ddpg_her", "--epochs", "1", "--out", str(out),
              "--init-from", str(bc_run), *tiny)
    assert res.returncode == 0, res.stderr
    for f in ("checkpoint.pt", "metrics.csv", "best.pt", "policy.pt"):  # as a kill in the first epoch leaves it
        (out / f).unlink(missing_ok=True)
    res = cli("train", "--resume", str(out), "--epochs", "1")
    assert res.returncode == 0, res.stderr
    assert float(_rows(out)[0]["test_success_rate"]) >= 0.8


@pytest.mark.parametrize("agent", ["ddpg_her", "ppo"])
@pytest.mark.parametrize("init_norm", ["keep", "update"])
def test_fine_tuning_keeps_the_bc_normalisers_unless_told(bc_run, tmp_path, agent, init_norm):
    """init_norm=keep: after an epoch of new data the normalisers are still the bc run's (the actor's inputs
    keep their meaning); update: they track the new data. Both survive a resume."""
    from testbed.runs import load_checkpoint

    out = tmp_path / init_norm
    tiny = ["n_cycles=2", "n_batches=2"] if agent == "ddpg_her" else ["n_cycles=1", "rollouts_per_cycle=1",
                                                                      "update_epochs=1"]
    res = cli("train", "--task", "FetchReach", "--agent", agent, "--epochs", "1", "--out", str(out),
              "--init-from", str(bc_run), *tiny, f"init_norm={init_norm}")
    assert res.returncode == 0, res.stderr
    res = cli("train", "--resume", str(out), "--epochs", "2")
    assert res.returncode == 0, res.stderr
    bc = load_checkpoint(bc_run / "checkpoint.pt")["agent"]["obs_norm"]
    tuned = load_checkpoint(out / "checkpoint.pt")["agent"]
    same = all(torch.equal(torch.as_tensor(bc[k]), torch.as_tensor(tuned["obs_norm"][k])) for k in bc)
    assert same == (init_norm == "keep") and tuned["norm_frozen"] == (init_norm == "keep")


def test_the_anchor_holds_the_fine_tuned_actor_near_the_bc_policy(bc_run, tmp_path):
    """anchor=W: the actor's deterministic actions stay much closer to the bc policy's than without it, after
    the same 40 updates; the frozen start survives a resume."""
    from agents.nets import DeterministicActor
    from testbed.runs import load_checkpoint

    far = {}
    for weight in ("0", "1000"):
        out = tmp_path / f"anchor{weight}"
        res = cli("train", "--task", "FetchReach", "--agent", "ddpg_her", "--epochs", "1", "--out", str(out),
                  "--init-from", str(bc_run), "n_cycles=2", "n_batches=20", f"anchor={weight}")
        assert res.returncode == 0, res.stderr
        state = load_checkpoint(out / "checkpoint.pt")["agent"]
        assert (state["start_actor"] is None) == (weight == "0")
        bc, tuned = (DeterministicActor(13, 4, (256,) * 3, torch.nn.Tanh) for _ in range(2))
        bc.net.load_state_dict({k.removeprefix("net."): v for k, v in load_checkpoint(bc_run / "checkpoint.pt")
                                ["agent"]["policy"].items()})
        tuned.load_state_dict({k.removeprefix("actor."): v for k, v in state["nets"].items() if k.startswith("actor.")})
        x = torch.randn(256, 13)
        with torch.no_grad():
            far[weight] = float((tuned(x) - bc(x)).abs().mean())
    assert far["1000"] < 0.2 * far["0"], far
    res = cli("train", "--resume", str(tmp_path / "anchor1000"), "--epochs", "2")
    assert res.returncode == 0, res.stderr
    assert load_checkpoint(tmp_path / "anchor1000" / "checkpoint.pt")["agent"]["anchor_steps"] == 80


def test_ibrl_logs_how_often_the_start_policy_acts_and_survives_a_resume(bc_run, tmp_path):
    from testbed.runs import load_checkpoint

    out = tmp_path / "ibrl"
    res = cli("train", "--task", "FetchReach", "--agent", "td3_her", "--epochs", "1", "--out", str(out),
              "--init-from", str(bc_run), "n_cycles=2", "n_batches=5", "ibrl=true")
    assert res.returncode == 0, res.stderr
    assert 0.0 <= float(_rows(out)[0]["start_share"]) <= 1.0
    res = cli("train", "--resume", str(out), "--epochs", "2")
    assert res.returncode == 0, res.stderr
    start = load_checkpoint(out / "checkpoint.pt")["agent"]["start_actor"]
    bc = load_checkpoint(bc_run / "checkpoint.pt")["agent"]["policy"]
    assert all(torch.equal(start[k], bc[k]) for k in bc)  # the frozen start is still the bc policy
    assert len(_rows(out)) == 2 and _rows(out)[1]["start_share"] != ""
    # and it acts as the bc run does, inputs normalised as bc normalised them (init_norm=keep), on fixed states
    import testbed
    from testbed.loop import from_run_dir, load_agent, make_agent
    from testbed.tasks import get_task

    run = from_run_dir(out)
    agent = make_agent(run)
    load_agent(run, agent, load_checkpoint(out / "checkpoint.pt"), "ibrl")
    env = get_task("FetchReach").make_env()
    obs = [env.reset(seed=s)[0] for s in range(8)]
    batch = {k: np.stack([o[k] for o in obs]).astype(np.float32) for k in obs[0]}
    with torch.no_grad():
        start_actions = agent.rule.act(agent.start, agent._inputs(batch["observation"], batch["desired_goal"]), False)
    np.testing.assert_allclose(start_actions.numpy(), testbed.load_policy(bc_run).predict(batch), atol=1e-5)


def test_init_from_bad_sources(bc_run, tmp_path):
    for args, needle in [
        (["--task", "FetchPush", "--agent", "ddpg_her", "--init-from", str(bc_run)], "was trained on FetchReach"),
        (["--task", "FetchReach", "--agent", "ddpg_her", "--init-from", str(tmp_path / "nothing")], "no run"),
        (["--task", "FetchReach", "--agent", "bc", "--demos", "fetch-reach/scripted-v0", "--init-from", str(bc_run)],
         "cannot start from another run"),
        (["--task", "FetchReach", "--agent", "ddpg_her", "ibrl=true"], "act on the start policy of --init-from"),
        (["--task", "FetchReach", "--agent", "td3_her", "anchor=10"], "act on the start policy of --init-from"),
        (["--task", "FetchPush", "--agent", "ddpg_her", "settings=finetune"], "anchor, ibrl act on the start policy"),
    ]:
        res = cli("train", *args, "--epochs", "1", "--out", str(tmp_path / "x"))
        assert res.returncode == 2 and needle in res.stderr and "Traceback" not in res.stderr, res.stderr
        assert not (tmp_path / "x").exists()
