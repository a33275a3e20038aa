"""RL with demonstrations on FetchPickAndPlace: real training runs with 100 scripted demos."""

from pathlib import Path

import numpy as np
import pytest

from testbed.loop import make_agent, resolve, train
from testbed.types import Budget
from tests.helpers import cli, scripted_demos

DEMOS = "fetch-pick-and-place/scripted-v0"


@pytest.fixture(scope="module")
def pnp_demos(tmp_path_factory):
    with scripted_demos(tmp_path_factory.mktemp("pnp"), "FetchPickAndPlace") as root:
        yield root


def _run(agent: str, root: Path, epochs: int, *overrides: str) -> list[dict]:
    demos = [f"demos={DEMOS}"] if agent != "ddpg_her" else []
    run = resolve("FetchPickAndPlace", agent, 0, ["n_cycles=10", *demos, *overrides], Budget(epochs=epochs),
                  root / f"{agent}_{epochs}")
    return train(run)


def test_her_bc_lifts_in_pick_and_place_within_5000_env_steps(pnp_demos):
    """her_bc with 100 scripted demos succeeds on FetchPickAndPlace within 5,000 env steps; ddpg_her from
    scratch takes hundreds of thousands to lift at all (bench/RESULTS.md, chapter 1: best 0.80 in 1M without
    grasped starts). This test ran ddpg_her beside it until 2026-12-18; that half moved out for the suite's
    time (bench/demos_pickandplace.py runs both)."""
    # 3,000 steps proved too few to be reliable: 0.6 at 2,000 once, 0.3 in another draw of the same seed
    with_demos = [r["test_success_rate"] for r in _run("her_bc", pnp_demos, 5)]
    assert max(with_demos) >= 0.5 and np.mean(with_demos) >= 0.25, with_demos


def test_ddpgfd_pretrains_on_demos_and_keeps_sampling_them(pnp_demos):
    rows = _run("ddpgfd", pnp_demos, 1, "pretrain_steps=50", "n_cycles=2", "n_batches=10")
    assert 0.0 < rows[0]["demo_fraction"] < 1.0  # demos and agent transitions are both drawn
    # the share drawn follows the priorities: uniform (alpha=0) draws demos as often as they are held (5,000
    # demo transitions beside 100 more agent ones each cycle: the mean over the 10 cycles' updates is 0.903);
    # a large demo bonus draws more of them (not all: new agent episodes enter at the highest priority seen,
    # the demos' own; measured 0.956 against 0.903)
    share = np.mean([5000 / (5000 + 100 * c) for c in range(1, 11)])
    uniform = _run("ddpgfd", pnp_demos / "uniform", 1, "pretrain_steps=1", "n_batches=10", "alpha=0")
    favoured = _run("ddpgfd", pnp_demos / "favoured", 1, "pretrain_steps=1", "n_batches=10", "eps_demo=100",
                    "alpha=1")
    assert abs(uniform[0]["demo_fraction"] - share) < 0.02, (uniform[0]["demo_fraction"], share)
    assert favoured[0]["demo_fraction"] > uniform[0]["demo_fraction"] + 0.03, (favoured, uniform)
    run = resolve("FetchPickAndPlace", "ddpgfd", 0, [f"demos={DEMOS}"], Budget(epochs=1), pnp_demos / "x")
    agent = make_agent(run)
    assert agent.tree.total > 0 and agent.n_demo == 100 * 50
    state = agent.state_dict()
    other = make_agent(run)
    other.load_state_dict(state)
    assert np.array_equal(other.tree.tree, agent.tree.tree)


def test_rlpd_solves_fetch_reach_in_2000_steps_with_demos(tmp_path):
    """RLPD with 100 scripted demos, half of every batch: FetchReach within 2,000 env steps (sac_her alone
    needs ~5,000, tests/learning/test_model_free.py). PickAndPlace figures: bench/RESULTS.md."""
    with scripted_demos(tmp_path, "FetchReach"):
        run = resolve("FetchReach", "rlpd", 0, ["demos=fetch-reach/scripted-v0", "n_test=10"],
                      Budget(env_steps=2000, success=0.8), tmp_path / "rlpd")
        rows = train(run)
    assert max(r["test_success_rate"] for r in rows) >= 0.8, rows


@pytest.mark.parametrize("agent, needle", [("her_bc", "needs a dataset"), ("ddpgfd", "needs a dataset"),
                                           ("rlpd", "needs a dataset")])
def test_demo_agents_refuse_to_start_without_demos(tmp_path, agent, needle):
    res = cli("train", "--task", "FetchPickAndPlace", "--agent", agent, "--epochs", "1", "--out", str(tmp_path / "r"))
    assert res.returncode == 2 and needle in res.stderr and "Traceback" not in res.stderr, res.stderr
    assert not (tmp_path / "r").exists()


def test_her_bc_resets_training_episodes_to_demo_states(pnp_demos):
    """demo_resets=1: every training episode starts at a state of a demo, pursuing that demo's goal."""
    from testbed.collect import Collector

    run = resolve("FetchPickAndPlace", "her_bc", 0, [f"demos={DEMOS}", "demo_resets=1.0"], Budget(epochs=1),
                  pnp_demos / "resets")
    agent = make_agent(run)
    with Collector(run.task, 2, 0, seed=0, record_states=True) as c:
        ep = c.rollout(lambda o: agent.act(o, explore=True), starts=agent.starts(2))
        test = c.rollout(lambda o: agent.act(o, explore=False), stream="test")
    demo_obs = agent.demos.obs[:, :-1].reshape(-1, run.task.obs_dim)
    demo_states = agent.demo_states[:, :-1].reshape(-1, agent.demo_states.shape[-1])
    for state, first, goal in zip(ep.states[:, 0], ep.obs[:, 0], ep.desired[:, 0]):
        assert np.abs(demo_states - state).max(1).min() < 1e-9  # exactly one of the demos' states
        # (its observation to 1e-3: the env observes positions one substep old after a step, fresh after a reset)
        assert np.abs(demo_obs - first).max(1).min() < 1e-3
        assert np.abs(agent.demos.desired.reshape(-1, run.task.goal_dim) - goal).max(1).min() < 1e-6
    assert np.abs(demo_obs - test.obs[0, 0]).max(1).min() > 1e-3  # test episodes reset plainly


def test_her_bc_takes_td3_with_a_critic_ensemble_under_its_demo_terms(pnp_demos):
    from testbed.errors import UserError

    ddpg = resolve("FetchPickAndPlace", "her_bc", 0, [f"demos={DEMOS}", "n_critics=5"], Budget(epochs=1), pnp_demos)
    with pytest.raises(UserError, match="td3_her and sac_her"):  # DDPG, her_bc's default learner, has one critic
        make_agent(ddpg)
    run = resolve("FetchPickAndPlace", "her_bc", 0, [f"demos={DEMOS}", "rule=td3", "n_critics=5", "min_over=2",
                                                     "n_cycles=1", "n_batches=4"], Budget(epochs=1),
                  pnp_demos / "her_bc_td3")
    agent = make_agent(run)
    assert type(agent.rule).__name__ == "TD3" and len(agent.nets.critic.qs) == 5
    rows = train(run)
    assert rows[0]["bc_loss"] > 0 and 0 <= rows[0]["q_filter_pass"] <= 1
