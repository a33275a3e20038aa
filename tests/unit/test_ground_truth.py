"""The ground-truth model reproduces the env's own steps exactly, from the simulator state."""

import numpy as np
import pytest
import torch

from testbed.errors import UserError
from testbed.protocols import FitStats
from testbed.tasks import TASKS
from world_models.ground_truth import MujocoModel, MujocoModelConfig, state_of
from world_models.rollout import rollout


def _env_truth(task, seeds=(0, 1, 2), k=5, warmup=3):
    """From seeded resets plus a few random steps: start states (B, S), actions (B, k, A) (some outside
    [-1, 1], which the env clips), and the env's own states (B, k, S) and achieved goals (B, k, G)."""
    env = task.make_env()
    rng = np.random.default_rng(0)
    starts, actions, states, achieved = [], [], [], []
    for s in seeds:
        env.reset(seed=s)
        for _ in range(warmup):
            env.step(rng.uniform(-1, 1, task.act_dim))
        starts.append(state_of(env))
        acts = rng.uniform(-1.2, 1.2, (k, task.act_dim))
        traj, ach = [], []
        for a in acts:
            obs, *_ = env.step(a)
            traj.append(state_of(env))
            ach.append(obs["achieved_goal"])
        actions.append(acts)
        states.append(traj)
        achieved.append(ach)
    env.close()
    return tuple(torch.tensor(np.array(v)) for v in (starts, actions, states, achieved))


@pytest.mark.parametrize("name", ["FetchReach", "FetchPush", "HandManipulateBlock"])
def test_model_steps_equal_the_env_steps(name):
    task = TASKS[name]
    model = MujocoModel(task, MujocoModelConfig(nthread=2, chunks_per_thread=2))
    starts, actions, states, achieved = _env_truth(task)
    pred = rollout(model, starts, actions)
    assert pred.shape == (3, 6, model.state_dim) and pred.dtype == torch.float64
    torch.testing.assert_close(pred[:, 1:], states, atol=1e-9, rtol=0)
    torch.testing.assert_close(model.achieved(pred[:, 1:]), achieved, atol=1e-9, rtol=0)
    torch.testing.assert_close(model.achieved(starts[:1]), model.achieved(starts)[:1])
    assert model.fit(None) == FitStats(0, 0.0, 0.0, 0.0)
    model.close()


def test_pick_and_place_deviates_by_the_one_substep_lag_only():
    """PickAndPlace reads the gripper pose one substep stale (no mj_forward after its step): the model
    uses the current pose, documented as a small, bounded deviation rather than an exact replay."""
    task = TASKS["FetchPickAndPlace"]
    model = MujocoModel(task, MujocoModelConfig(nthread=1))
    starts, actions, states, achieved = _env_truth(task, seeds=(0,), k=3)
    pred = rollout(model, starts, actions)
    qpos = slice(1, 1 + model.model.nq)
    err = (pred[:, 1:, qpos] - states[..., qpos]).abs().amax((0, 2))  # per step
    assert 0 < err[0] < 2e-3 and err.max() < 2e-2  # about the gripper's travel in one 2 ms substep, compounding
    model.close()


def test_unsupported_tasks_and_bad_shapes_are_refused():
    dmc = [t for t in TASKS.values() if t.family not in ("fetch", "hand")]
    if dmc:
        with pytest.raises(UserError, match="supports the Fetch and Hand manipulation tasks"):
            MujocoModel(dmc[0])
    with pytest.raises(UserError, match="not 'HandReach'"):
        MujocoModel(TASKS["HandReach"])
    model = MujocoModel(TASKS["FetchReach"], MujocoModelConfig(nthread=1))
    with pytest.raises(ValueError, match="step expects states"):
        model.step(torch.zeros(2, 5, dtype=torch.float64), torch.zeros(2, 4))
    model.close()
