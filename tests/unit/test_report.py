"""The report's statistics columns and tables on a small grid of hand-written runs."""

import csv

import numpy as np
import pytest

from experiments.grid import cell_dir
from experiments.presets import make_grid
from experiments.report import hold_stopped, write_report
from testbed import runs
from testbed.errors import UserError
from testbed.types import Budget


def _fake_run(run_dir, success):
    run_dir.mkdir(parents=True)
    rows = [{"epoch": i + 1, "env_steps": 1000 * (i + 1), "wall_s": float(i), "test_success_rate": s,
             "test_return": -10.0, "train_success_rate": s} for i, s in enumerate(success)]
    runs.write_metrics(run_dir, rows)


def test_report_gives_iqm_intervals_seed_counts_and_improvement(tmp_path):
    grid = make_grid("t", {"tasks": ["FetchReach", "FetchPush"], "agents": ["ddpg_her", "her_bc"],
                           "seeds": "0-2", "epochs": 3, "improvement": ["her_bc", "ddpg_her"]})
    curves = {"ddpg_her": [[0.0, 0.5, 0.6], [0.0, 0.2, 0.3], [0.1, 0.9, 0.95]],
              "her_bc": [[0.5, 0.9, 1.0], [0.6, 0.95, 1.0], [0.4, 1.0, 1.0]]}
    for task in grid.tasks:
        for agent in grid.agents:
            for seed in grid.seeds:
                _fake_run(cell_dir(tmp_path, task, agent, seed), curves[agent][seed])
    _fake_run(cell_dir(tmp_path, "FetchPush", "her_bc", 9), [0.0, 0.0, 0.0])  # not a cell: ignored
    write_report(grid, tmp_path)
    with open(tmp_path / "results.csv") as f:
        rows = list(csv.DictReader(f))
    assert {"task", "agent", "seed", "final_test_success", "steps_to_0.9"} <= set(rows[0])  # columns users parse
    ddpg = [r for r in rows if r["agent"] == "ddpg_her" and r["task"] == "FetchReach"]
    assert all(r["n_seeds"] == "3.0" for r in ddpg)
    assert float(ddpg[0]["final_iqm"]) == pytest.approx(np.mean([0.6, 0.3, 0.95]))  # 3 seeds: no cut
    assert float(ddpg[0]["final_ci_lo"]) <= float(ddpg[0]["final_iqm"]) <= float(ddpg[0]["final_ci_hi"])
    assert ddpg[0]["steps_to_0.9_iqm"] == ""  # two seeds never reach 0.9: the IQM is 'never'
    her = next(r for r in rows if r["agent"] == "her_bc")
    assert float(her["steps_to_0.9_iqm"]) == pytest.approx(2000.0)
    md = (tmp_path / "report.md").read_text()
    assert "| her_bc | ddpg_her | 1.00 |" in md  # her_bc's final success beats every ddpg_her seed
    assert "not reached" in md and "Aggregate over tasks" in md and "(!)" not in md
    assert "it is the plain mean" in md  # 3 seeds: the IQM says so
    assert (tmp_path / "profiles.png").stat().st_size > 3000 and (tmp_path / "success.png").exists()


def test_report_warns_under_three_seeds(tmp_path):
    grid = make_grid("t", {"tasks": ["FetchReach"], "agents": ["ddpg_her"], "seeds": [0, 1], "epochs": 2})
    for seed in grid.seeds:
        _fake_run(cell_dir(tmp_path, "FetchReach", "ddpg_her", seed), [0.5, 1.0])
    write_report(grid, tmp_path)
    md = (tmp_path / "report.md").read_text()
    assert "| FetchReach | ddpg_her | 2 (!) |" in md and "fewer than 3 seeds" in md


def test_runs_stopped_by_until_hold_their_success_in_the_curves(tmp_path):
    """until = 1.0: a seed that stopped once solved counts at 1.0 to the end of the longest seed's run in the
    seed-mean curve; a seed that ran out its budget below it is not extended."""
    grid = make_grid("t", {"tasks": ["FetchReach"], "agents": ["ddpg_her"], "seeds": "0-2", "epochs": 4,
                           "until": 1.0})
    assert grid.budget().success == 1.0
    for seed, success in enumerate([[0.2, 1.0], [0.2, 0.6, 0.8, 1.0], [0.0, 0.4, 1.0]]):
        _fake_run(cell_dir(tmp_path, "FetchReach", "ddpg_her", seed), success)
    write_report(grid, tmp_path)
    md = (tmp_path / "report.md").read_text()
    assert "| ddpg_her | model-free | 1.00 (4) |" in md  # the mean curve: 1.0 at epoch 4, every seed held
    assert "stops at its first epoch with test success >= 1" in md
    runs_ = [[{"epoch": 1, "env_steps": 10, "test_success_rate": 0.5}],
             [{"epoch": e, "env_steps": 10 * e, "test_success_rate": 0.1} for e in (1, 2)]]
    assert hold_stopped(runs_, 1.0, Budget(epochs=2)) == runs_  # stopped below until (killed, or its budget)
    solved = [[{"epoch": 1, "env_steps": 600, "test_success_rate": 1.0}]] * 2  # every seed stopped in epoch 1
    held = hold_stopped(solved, 1.0, Budget(env_steps=3000))
    assert [(r["epoch"], r["env_steps"], r["test_success_rate"]) for r in held[0]] == [(1, 600, 1.0), (5, 3000, 1.0)]


@pytest.mark.parametrize("until", [0, 1.5, True, "high"])
def test_a_bad_until_is_one_line(until):
    with pytest.raises(UserError, match="until is a test success rate"):
        make_grid("t", {"tasks": ["FetchReach"], "agents": ["ddpg_her"], "epochs": 1, "until": until})


def test_report_names_cells_trained_with_grasped_starts(tmp_path):
    grid = make_grid("t", {"tasks": ["FetchPickAndPlace"], "agents": ["ddpg_her", "her_bc"], "seeds": [0],
                           "epochs": 2})
    for agent, share in (("ddpg_her", 0.5), ("her_bc", 0.0)):
        run_dir = cell_dir(tmp_path, "FetchPickAndPlace", agent, 0)
        _fake_run(run_dir, [0.5, 1.0])
        runs.write_config(run_dir, {"task": "FetchPickAndPlace", "agent": agent, "train": {"grasp_starts": share}})
    write_report(grid, tmp_path)
    md = (tmp_path / "report.md").read_text()
    assert "Training aid: ddpg_her on FetchPickAndPlace (grasp_starts=0.5)" in md and "her_bc on" not in md
