"""device=auto|cpu|cuda: what each request picks for which agent, and the moved path (to_device) of every
agent that can move, run on this machine's CPU: the same seed gives the same first epoch moved or not."""

from pathlib import Path

import numpy as np
import pytest
import torch

from demos import dataset as ds
from demos.experts import scripted_expert
from testbed.collect import Collector
from testbed.errors import UserError
from testbed.loop import choose_device, make_agent, movable, resolve
from testbed.tasks import get_task
from testbed.types import Budget

DEMOS = "fetch-reach/device-test-v0"


@pytest.mark.parametrize(("requested", "can_move", "cuda", "expected"), [
    ("auto", True, True, "cuda"), ("auto", True, False, "cpu"), ("auto", False, True, "cpu"),
    ("cpu", True, True, "cpu"), ("cuda", True, True, "cuda"),
])
def test_each_request_picks_one_device(requested, can_move, cuda, expected):
    assert choose_device(requested, "x", can_move, cuda) == expected


def test_cuda_for_an_agent_that_cannot_move_is_bad_input():
    with pytest.raises(UserError, match="agent 'pilco' runs on the CPU only"):
        choose_device("cuda", "pilco", False, True)


def test_the_simulator_planner_and_pilco_stay_on_the_cpu():
    oracle = resolve("FetchReach", "mpc_oracle", 0, [], Budget(epochs=1), Path("unused"))
    assert not movable(oracle, oracle.spec.make(oracle.task, oracle.agent_cfg, 0))
    pilco = resolve("dmc:cartpole-balance", "pilco", 0, [], Budget(epochs=1), Path("unused"))
    assert not movable(pilco, pilco.spec.make(pilco.task, pilco.agent_cfg, 0))


@pytest.fixture(scope="module")
def reach_demos(tmp_path_factory):
    root = tmp_path_factory.mktemp("devices")
    mp = pytest.MonkeyPatch()
    mp.setenv("MINARI_DATASETS_PATH", str(root / "minari"))
    task = get_task("FetchReach")
    with Collector(task, n_envs=4, n_workers=0, seed=0) as c:
        ds.write(DEMOS, task, [c.rollout(scripted_expert(task.name))], "scripted", 0.0)
    yield root
    mp.undo()


SMALL_PLANS = ["planner.population=16", "planner.iterations=2", "planner.horizon=5"]
MOVERS = {
    "ddpg_her": ["n_cycles=2"],
    "sac_her": ["n_cycles=2", "n_critics=3", "critic_layernorm=true"],
    "ppo": ["n_cycles=1", "rollouts_per_cycle=2", "update_epochs=2"],
    "mpc_mlp": ["rollouts_per_epoch=1", "random_rollouts=1", *SMALL_PLANS],
    "mpc_ensemble": ["rollouts_per_epoch=1", "random_rollouts=1", *SMALL_PLANS],
    "mpc_value": ["n_cycles=2", "refit_every=1", *SMALL_PLANS, "proposals=2", "side_test=0"],
    "bc": [f"demos={DEMOS}", "passes=2"],
    "dapg": [f"demos={DEMOS}", "rollouts=1", "bc_epochs=2", "vf_epochs=1"],
    "ddpgfd": [f"demos={DEMOS}", "n_cycles=2", "pretrain_steps=5"],
}


@pytest.fixture
def one_torch_thread():
    """As `train` sets it (torch_threads=1): a second OpenMP thread beside any busy process crawls."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _first_epochs(name: str, moved: bool, epochs: int = 1) -> list:
    run = resolve("FetchReach", name, 0, ["device=cpu", *MOVERS[name]], Budget(epochs=epochs), Path("unused"))
    agent = make_agent(run)
    assert movable(run, agent)
    if moved:
        agent.to_device("cpu")  # the path a GPU takes, on the CPU
    with Collector(run.task, 2, 0, seed=0) as c:
        return list(agent.learn(c, Budget(epochs=epochs)))


@pytest.mark.parametrize("name", list(MOVERS))
def test_a_moved_agent_learns_as_an_unmoved_one(name, reach_demos, one_torch_thread):
    torch.manual_seed(0)
    plain = _first_epochs(name, moved=False)
    torch.manual_seed(0)
    moved = _first_epochs(name, moved=True)
    assert [s.env_steps for s in moved] == [s.env_steps for s in plain]
    for a, b in zip(plain, moved):
        assert a.losses.keys() == b.losses.keys()
        np.testing.assert_allclose([b.losses[k] for k in a.losses], list(a.losses.values()), rtol=1e-5, atol=1e-7)
        assert np.isclose(a.train_success_rate, b.train_success_rate, equal_nan=True)


@pytest.mark.parametrize("name", sorted(set(MOVERS) | {"mpc_oracle", "td3_her", "ddpg"}))
def test_the_spec_declares_what_the_agent_can_do(name, reach_demos):
    """The Agent contract (testbed/protocols.py): every agent acts, learns and saves; the capabilities its
    spec declares (movable, starts_from_run) are the methods it has, so the loop asks the spec, not hasattr."""
    from testbed.protocols import Agent

    overrides = [o for o in MOVERS.get(name, []) if o.startswith("demos=")]
    run = resolve("FetchReach", name, 0, overrides, Budget(epochs=1), Path("unused"))
    agent = run.spec.make(run.task, run.agent_cfg, 0)
    assert isinstance(agent, Agent)
    assert run.spec.movable == hasattr(agent, "to_device") or (name == "mpc_oracle" and not agent.movable)
    assert run.spec.starts_from_run == hasattr(agent, "init_policy")
    assert run.spec.takes_demos == bool(overrides)


def test_her_bc_is_the_shared_update_with_its_terms(reach_demos):
    """her_bc's batch and BC term ride on the shared update, so settings of that update act on it too:
    same_params (actor gradient before the critic's step) keeps the BC term and changes the losses."""
    losses = []
    for same in ("false", "true"):
        run = resolve("FetchReach", "her_bc", 0, [f"demos={DEMOS}", "n_cycles=2", "n_batches=5", f"same_params={same}"],
                      Budget(epochs=1), Path("unused"))
        torch.manual_seed(0)
        agent = make_agent(run)
        with Collector(run.task, 2, 0, seed=0) as c:
            losses.append(next(agent.learn(c, Budget(epochs=1))).losses)
    assert all({"bc_loss", "q_filter_pass", "actor_loss"} <= set(x) for x in losses), losses
    assert losses[0]["actor_loss"] != losses[1]["actor_loss"], losses
