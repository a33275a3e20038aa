"""PILCO really learns: dm-control cart-pole balance from one random trial, through the real training loop."""

from pathlib import Path

import torch

from testbed.loop import resolve, train
from testbed.types import Budget


def test_pilco_learns_cartpole_balance_in_two_trials(tmp_path: Path):
    torch.set_num_threads(1)
    # small settings for a shared machine: 20 basis functions, a 20-step planning horizon, 30 L-BFGS steps
    overrides = ["n_envs=1", "n_workers=0", "n_test=3", "n_basis=20", "plan_horizon=20", "policy_iters=30"]
    run = resolve("dmc:cartpole-balance", "pilco", 0, overrides, Budget(epochs=2), tmp_path / "balance")
    rows = train(run)
    assert [r["env_steps"] for r in rows] == [40, 80]
    # the random first trial drops the pole (return ~20 of 40, no success at its end); after the second
    # trial the controller holds the pole upright for the whole 4 s test episodes (dm-control's reward
    # near 1 at every step) and ends with the cart within 0.25 m of the centre in most of them
    assert rows[0]["train_success_rate"] == 0.0 and rows[0]["train_return"] < 30.0, rows[0]
    assert rows[-1]["test_return"] > 36.0, rows
    assert rows[-1]["test_success_rate"] >= 0.6, rows
    assert rows[-1]["expected_cost"] < rows[0]["expected_cost_before"]
