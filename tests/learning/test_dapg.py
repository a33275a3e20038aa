"""DAPG on FetchReach-dense from 5 scripted demos: the NPG steps improve on the BC start, at the configured KL."""

import numpy as np
import pytest
import torch

from demos import dataset as ds
from demos.experts import scripted_expert
from testbed.collect import Collector
from testbed.loop import make_agent, resolve, train
from testbed.tasks import get_task
from testbed.types import Budget
from tests.helpers import cli

DEMOS = "fetch-reach-dense/scripted-v0"


@pytest.fixture(scope="module")
def reach_demos(tmp_path_factory):
    root = tmp_path_factory.mktemp("dapg")
    mp = pytest.MonkeyPatch()
    mp.setenv("MINARI_DATASETS_PATH", str(root / "minari"))
    task = get_task("FetchReach-dense")
    with Collector(task, n_envs=5, n_workers=0, seed=0) as c:  # in process: a CLI subprocess costs ~10 s here
        ds.write(DEMOS, task, [c.rollout(scripted_expert(task.name))], "scripted", 0.0)
    yield root
    mp.undo()


def test_dapg_npg_steps_improve_on_the_bc_start_at_the_configured_kl(reach_demos):
    torch.set_num_threads(1)
    # epoch 1 is BC (no env steps); then 4 NPG steps of 1,000 env steps each, tested on 20 episodes per epoch.
    # A small policy (2 x 64, 20 BC passes) leaves room above the BC start: the default 3 x 256 clones the reach
    # expert almost exactly from 5 demos (test return -0.56), and then NPG has nothing to add
    overrides = [f"demos={DEMOS}", "n_envs=10", "n_workers=0", "rollouts=2", "n_test=20", "kl_delta=0.05",
                 "hidden=64", "layers=2", "bc_epochs=20", "squash=false"]
    rows = train(resolve("FetchReach-dense", "dapg", 0, overrides, Budget(epochs=5), reach_demos / "run"))
    assert rows[0]["env_steps"] == 0 and "bc_loss" in rows[0] and rows[-1]["env_steps"] == 4000
    bc_start, last = rows[0]["test_return"], max(r["test_return"] for r in rows[-2:])
    assert last > bc_start + 0.5, (bc_start, [r["test_return"] for r in rows])
    kls = [r["kl"] for r in rows[1:]]
    assert all(0.025 <= kl <= 0.1 for kl in kls), kls  # measured KL(old || new) of each step, delta = 0.05
    assert all(r["demo_weight"] > 0 and r["surrogate"] > 0 for r in rows[1:])


def test_dapg_state_dict_round_trip(reach_demos):
    run = resolve("FetchReach-dense", "dapg", 0, [f"demos={DEMOS}"], Budget(epochs=1), reach_demos / "x")
    agent, other = make_agent(run), make_agent(run)
    agent._pretrain()
    other.load_state_dict(agent.state_dict())
    obs = {"observation": np.random.default_rng(0).normal(size=(3, 10)).astype(np.float32),
           "desired_goal": np.random.default_rng(1).normal(size=(3, 3)).astype(np.float32)}
    assert np.array_equal(agent.act(obs, explore=False), other.act(obs, explore=False))
    assert other.pretrained and other.epoch == agent.epoch


def test_dapg_refuses_to_start_without_demos(tmp_path):
    res = cli("train", "--task", "FetchReach-dense", "--agent", "dapg", "--epochs", "1", "--out", str(tmp_path / "r"))
    assert res.returncode == 2 and "needs a dataset" in res.stderr and "Traceback" not in res.stderr, res.stderr
    assert not (tmp_path / "r").exists()
