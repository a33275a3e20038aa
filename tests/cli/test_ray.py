"""`testbed compare --backend ray` against a real local Ray instance (2 CPUs, started by the command)."""

import csv
import os
import signal
import subprocess
import sys
import time

from tests.cli.test_bad_input import _assert_clean_error
from tests.helpers import REPO, cli

EPOCHS = 6


def _ray_worker_running(cell: str) -> int | None:
    """The pid of the Ray worker executing `cell` (Ray titles it ray::<task name>), if any."""
    res = subprocess.run(["pgrep", "-f", f"ray::{cell}"], capture_output=True, text=True)
    pids = [int(p) for p in res.stdout.split()]
    return pids[0] if pids else None


def _epochs(run_dir) -> list[int]:
    with open(run_dir / "metrics.csv") as f:
        return [int(r["epoch"]) for r in csv.DictReader(f)]


def test_a_three_seed_grid_through_ray_survives_a_killed_worker(tmp_path):
    """Three FetchReach seeds as Ray tasks; one cell's worker is SIGKILLed after its first epochs: Ray reruns
    the cell, which resumes from its checkpoint, so every cell ends with epochs 1..N, each once."""
    out = tmp_path / "report"
    proc = subprocess.Popen([sys.executable, "-m", "testbed.cli", "compare", "--backend", "ray", "--tasks",
                             "FetchReach", "--agents", "ddpg_her", "--seeds", "0-2", "--steps", str(EPOCHS * 400),
                             "n_cycles=4", "n_test=2", "--out", str(out), "--jobs", "2"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO,
                            env={**os.environ, "COLUMNS": "200"})
    killed, deadline = None, time.time() + 300
    while killed is None and time.time() < deadline and proc.poll() is None:
        for metrics in out.glob("runs/*/metrics.csv"):
            cell = metrics.parent.name
            if 1 <= len(metrics.read_text().splitlines()) - 1 < EPOCHS - 2 and (pid := _ray_worker_running(cell)):
                os.kill(pid, signal.SIGKILL)
                killed = cell
                break
        time.sleep(0.2)
    stdout, stderr = proc.communicate(timeout=600)
    assert killed, f"no cell was caught mid-run: {stdout}{stderr}"
    assert proc.returncode == 0, stderr
    assert "cells: 3/3 done, 0 running, 0 failed, 0 queued" in stdout
    for seed in range(3):
        assert _epochs(out / "runs" / f"FetchReach__ddpg_her__{seed}") == list(range(1, EPOCHS + 1))
    with open(out / "results.csv") as f:
        rows = list(csv.DictReader(f))
    assert sorted(int(r["seed"]) for r in rows) == [0, 1, 2]
    assert "IQM" in (out / "report.md").read_text()


def test_ray_bad_input_gets_one_line(tmp_path):
    base = ("compare", "--tasks", "FetchReach", "--agents", "ddpg_her", "--steps", "1000", "--out", str(tmp_path / "r"))
    _assert_clean_error(cli(*base, "--backend", "slurm"), "unknown backend 'slurm'; valid backends: local, ray")
    _assert_clean_error(cli(*base, "--backend", "ray", "--address", "127.0.0.1:1"), "no Ray cluster answers")
    _assert_clean_error(cli(*base, "--backend", "ray", "--address", "head-node"), "is not HOST:PORT")
    _assert_clean_error(cli(*base, "--address", "127.0.0.1:6379"), "give it with --backend ray")
    assert not (tmp_path / "r").exists()
