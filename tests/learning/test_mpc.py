"""Model-based agents: real training runs on FetchReach with small budgets."""

import re

import numpy as np
import pytest
import torch

import world_models.ensemble
from agents.mpc_value import MPCValueAgent
from agents.offpolicy import OffPolicyAgent
from testbed.collect import Collector
from testbed.errors import UserError
from testbed.loop import make_agent, resolve, train
from testbed.tasks import TASKS
from testbed.types import Budget
from world_models.common import NotFittedError, episode_transitions
from world_models.ensemble import EnsembleConfig
from world_models.registry import make_model


def _train(agent: str, tmp_path, steps: int, *overrides: str, until: float | None = None) -> list[dict]:
    run = resolve("FetchReach", agent, 0, ["n_test=5", *overrides], Budget(env_steps=steps, success=until),
                  tmp_path / agent)
    return train(run)


def test_mpc_ensemble_reaches_0_8_on_fetch_reach_within_1000_steps(tmp_path):
    rows = _train("mpc_ensemble", tmp_path, 300)  # 1 random + 2 planned rollouts of 2 envs
    assert rows[-1]["env_steps"] <= 1000
    assert max(r["test_success_rate"] for r in rows) >= 0.8, rows
    assert rows[-1]["model_val_mse"] < 1e-3  # the gripper's motion is nearly linear in the action
    assert rows[-1]["model_val_mse_goal"] < 1e-3  # FetchReach's achieved goal is the gripper


def test_mpc_mlp_with_the_casadi_planner_reaches_fetch_reach_goals(tmp_path):
    rows = _train("mpc_mlp", tmp_path, 300, "planner=casadi", "planner.horizon=5", until=0.8)
    assert max(r["test_success_rate"] for r in rows) >= 0.8, rows
    assert "planner_failures" in rows[-1]


def test_mpc_oracle_plans_on_the_simulator_to_fetch_reach_goals(tmp_path):
    small = ["planner.horizon=5", "planner.population=16", "planner.iterations=2"]
    run = resolve("FetchReach", "mpc_oracle", 0, ["n_test=2", *small, "rollouts_per_epoch=1"], Budget(epochs=1),
                  tmp_path / "oracle")
    assert run.agent_cfg.planner == "icem" and run.agent_cfg.random_rollouts == 0
    rows = train(run)
    assert rows[-1]["train_success_rate"] >= 0.5 and rows[-1]["test_success_rate"] == 1.0, rows


@pytest.mark.parametrize("overrides, needle", [
    (["planner.horizon=0"], "planner.horizon must be in [1, 1,000], got 0"),
    (["planner.population=0"], "planner.population must be in"),
    (["planner=lbfgs"], "planner must be one of"),
    (["planner.elites=1000"], "planner.elites must be between 1 and population"),
    (["model.members=0"], "model.members must be in [1, 64], got 0"),
    (["risk=-1"], "risk"),
])
def test_bad_planner_and_model_settings_are_one_line_errors(tmp_path, overrides, needle):
    with pytest.raises((UserError, ValueError), match=re.escape(needle)):
        run = resolve("FetchReach", "mpc_ensemble", 0, overrides, Budget(epochs=1), tmp_path / "r")
        train(run)
    assert not (tmp_path / "r").exists()


def test_casadi_planner_needs_the_mlp_model(tmp_path):
    with pytest.raises(UserError, match="casadi needs the mlp"):
        train(resolve("FetchReach", "mpc_ensemble", 0, ["planner=casadi"], Budget(epochs=1), tmp_path / "r"))


def test_mpc_value_reaches_fetch_reach_goals_within_2000_steps(tmp_path):
    """Plans on the learned ensemble scored with the HER critic's value at the horizon, actor proposals."""
    rows = _train("mpc_value", tmp_path, 2000, "n_test=10", until=0.8)
    assert max(r["test_success_rate"] for r in rows) >= 0.8, rows
    fits = [r["model_val_mse"] for r in rows if "model_val_mse" in r]  # epochs with a refit (every 25 cycles)
    assert fits and fits[-1] < 1e-3 and rows[-1]["env_steps"] <= 2000
    assert 0.0 <= rows[-1]["test_success_actor"] <= 1.0  # side_test: the actor alone, beside the plans


def test_mpc_value_tests_with_the_actor_alone_when_asked(tmp_path):
    """test_policy=actor: deterministic actions are the actor's even once the model counts as fitted
    (an unfitted model would raise if it were planned on); exploring still plans."""
    run = resolve("FetchReach", "mpc_value", 0, ["test_policy=actor"], Budget(epochs=1), tmp_path / "r")
    agent = make_agent(run)
    ep = Collector(run.task, n_envs=2, n_workers=0, seed=0).rollout(lambda o: np.zeros((2, run.task.act_dim)))
    obs = {"observation": ep.obs[:, 5], "achieved_goal": ep.achieved[:, 5], "desired_goal": ep.desired[:, 5]}
    agent.fitted = True
    np.testing.assert_array_equal(agent.act(obs, explore=False), OffPolicyAgent.act(agent, obs, explore=False))
    with pytest.raises(NotFittedError):
        agent.act(obs, explore=True)


def test_mpc_value_test_search_keeps_deterministic_plans_near_the_actor(tmp_path):
    """test_search: a deterministic plan scores only the actor's rollouts beside samples that start within
    test_search of its warm start (zeros on an episode's first plan), and iCEM refits its spread to the
    cheapest of those, so with a tiny std the plan stays between zero and the actor's action, at the scale of
    that action (an untrained actor's: a few hundredths); without it the plans search as widely as training
    plans (iCEM's std 0.5); exploring keeps the training planners."""
    def actions(search: list[str]) -> tuple[np.ndarray, np.ndarray, MPCValueAgent]:
        run = resolve("FetchReach", "mpc_value", 0, [*search, "model.max_epochs=2"], Budget(epochs=1),
                      tmp_path / str(len(search)))
        agent = make_agent(run)
        rng = np.random.default_rng(0)
        ep = Collector(run.task, n_envs=4, n_workers=0, seed=0).rollout(lambda o: rng.uniform(-1, 1, (4, 4)))
        agent.model.fit(episode_transitions(ep.obs, ep.actions))
        agent.fitted = True
        obs = {"observation": ep.obs[:, 7], "achieved_goal": ep.achieved[:, 7], "desired_goal": ep.desired[:, 7]}
        return agent.act(obs, explore=False), OffPolicyAgent.act(agent, obs, explore=False), agent

    plan, actor, agent = actions(["test_search=0.000001", "test_proposals=1"])
    scale = np.linalg.norm(actor, axis=1)  # (4,)
    assert (np.linalg.norm(plan - actor, axis=1) <= 1.5 * scale).all(), (plan, actor)
    assert [p.cfg.init_std for p in agent.planners[True]] == [1e-6] * 4 and agent.planners[False] == []
    agent.act({"observation": np.zeros((4, 10)), "achieved_goal": np.zeros((4, 3)), "desired_goal": np.zeros((4, 3))},
              explore=True)
    assert [p.cfg.init_std for p in agent.planners[False]] == [0.5] * 4  # exploring: the training planners
    plan, actor, agent = actions([])
    assert (np.linalg.norm(plan - actor, axis=1) > 3 * np.linalg.norm(actor, axis=1)).any(), (plan, actor)
    assert agent.planners[True] == [] and len(agent.planners[False]) == 4


def test_mpc_value_refuses_what_it_cannot_plan_with(tmp_path):
    for bad, needle in ((["rule=sac"], "rule must be one of ddpg, td3"),
                        (["model=gp"], "model must be one of ensemble, mlp"),
                        (["workers=2"], "workers must be 1"), (["proposals=0"], "proposals"),
                        (["test_policy=critic"], "test_policy must be one of plan, actor"),
                        (["side_test=-1"], "side_test"), (["test_search=-0.1"], "test_search"),
                        (["test_proposals=0"], "test_proposals")):
        with pytest.raises((UserError, ValueError), match=needle):
            resolve("FetchReach", "mpc_value", 0, bad, Budget(epochs=1), tmp_path / "r")


def test_mpc_value_ramps_the_critic_in(tmp_path):
    """value_ramp: the critic's weight rises from 0 to value_weight over the first env steps of training."""
    run = resolve("FetchReach", "mpc_value", 0, ["value_ramp=1000", "value_weight=2"], Budget(epochs=1), tmp_path / "r")
    agent = make_agent(run)
    scales = []
    for cycles in (0, 5, 20):  # 2 envs x 50 steps per cycle: 0, 500, 2,000 env steps
        agent.cycles = cycles
        scales.append(agent.value_scale(2))
    assert scales == [0.0, 1.0, 2.0]
    with pytest.raises((UserError, ValueError), match="value_ramp"):
        resolve("FetchReach", "mpc_value", 0, ["value_ramp=-1"], Budget(epochs=1), tmp_path / "s")


def test_bfloat16_planning_falls_back_to_float32_on_a_cpu_without_bf16_matmuls(monkeypatch, capsys):
    """The model's device decides: a CPU without bf16 matmuls plans in float32 (said once), a GPU in bfloat16."""
    monkeypatch.setattr(world_models.ensemble, "native_bf16", lambda: False)
    model = make_model("ensemble", TASKS["FetchReach"], EnsembleConfig(plan_dtype="bfloat16"), 0)
    assert model.cfg.plan_dtype == "bfloat16" and model._elites()[0][1].dtype == torch.float32
    model._elite_params = None
    model._elites()
    assert capsys.readouterr().err.count("planning in float32") == 1
    model.device, model._elite_params = torch.device("cuda"), None  # what to_device("cuda") sets; no GPU here
    assert model._elites()[0][1].dtype == torch.bfloat16
    monkeypatch.setattr(world_models.ensemble, "native_bf16", lambda: True)
    model = make_model("ensemble", TASKS["FetchReach"], EnsembleConfig(plan_dtype="bfloat16"), 0)
    assert model._elites()[0][1].dtype == torch.bfloat16 and capsys.readouterr().err == ""
