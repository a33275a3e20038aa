"""Real training runs with small budgets: what the model-free agents must (and may fail to) do."""

from pathlib import Path

import numpy as np
import pytest

from testbed.loop import from_run_dir, resolve, train
from testbed.types import Budget


def _train(task, agent, tmp_path: Path, budget: Budget, *overrides: str):
    run = resolve(task, agent, 0, list(overrides), budget, tmp_path / f"{task}__{agent}")
    return train(run)


def _reached(rows: list[dict], success: float, steps: int) -> bool:
    """The run stopped at its first epoch with test success >= success (Budget.success), within steps."""
    rates = [r["test_success_rate"] for r in rows]
    return rates[-1] >= success and max(rates[:-1], default=0.0) < success and rows[-1]["env_steps"] <= steps


def test_ddpg_her_solves_fetch_reach_within_5000_steps(tmp_path):
    rows = _train("FetchReach", "ddpg_her", tmp_path, Budget(env_steps=5000, success=0.9))
    assert _reached(rows, 0.9, 5000), [(r["env_steps"], r["test_success_rate"]) for r in rows]
    # resuming a run that met its --until has nothing left to do: no epoch is added
    assert train(from_run_dir(tmp_path / "FetchReach__ddpg_her"), resume=True) == rows


def test_ppo_improves_return_on_fetch_reach_dense(tmp_path):
    rows = _train("FetchReach-dense", "ppo", tmp_path, Budget(epochs=6))
    first, last = rows[0]["test_return"], max(r["test_return"] for r in rows[-2:])
    assert last > first + 2.0, (first, last)


def test_ddpg_and_ppo_run_and_log_on_sparse_push(tmp_path):
    # the seed thesis: neither learns FetchPush; here they only have to run and log
    for agent in ("ddpg", "ppo"):
        rows = _train("FetchPush", agent, tmp_path, Budget(epochs=1), "n_cycles=1")
        rate = rows[0]["test_success_rate"]
        assert len(rows) == 1 and 0 <= rate <= 1 and abs(10 * rate - round(10 * rate)) < 1e-9  # of 10 episodes
        losses = {k: v for k, v in rows[0].items() if k.endswith("loss")}
        assert losses and all(np.isfinite(v) for v in losses.values()), rows[0]  # it updated, and sanely
        assert (tmp_path / f"FetchPush__{agent}" / "metrics.csv").exists()


@pytest.mark.parametrize("agent", ["td3_her", "sac_her", "tqc_her"])
def test_td3_sac_and_tqc_her_solve_fetch_reach_within_5000_steps(agent, tmp_path):
    rows = _train("FetchReach", agent, tmp_path, Budget(env_steps=5000, success=0.9))
    assert "critic_loss" in rows[0]
    assert _reached(rows, 0.9, 5000), [(r["env_steps"], r["test_success_rate"]) for r in rows]


def test_ddpg_her_in_bf16_solves_fetch_reach_within_5000_steps(tmp_path):
    rows = _train("FetchReach", "ddpg_her", tmp_path, Budget(env_steps=5000, success=0.9), "precision=bf16")
    assert _reached(rows, 0.9, 5000), [(r["env_steps"], r["test_success_rate"]) for r in rows]


def test_emulated_workers_learn_fetch_reach(tmp_path):
    """Two baselines workers in one process (4 envs per cycle, batch 2 x 256) solve FetchReach as one does."""
    rows = _train("FetchReach", "ddpg_her", tmp_path, Budget(env_steps=6000, success=0.9), "settings=workers2")
    assert rows[0]["env_steps"] == 2000  # 10 cycles x 2 workers x 2 envs x 50 steps
    assert _reached(rows, 0.9, 6000), [(r["env_steps"], r["test_success_rate"]) for r in rows]
