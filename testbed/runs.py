"""Run directories: config.json, metrics.csv and checkpoint.pt, all written atomically.

runs/<task>__<agent>__<seed>__<timestamp>/
  config.json    resolved config, package versions, git commit
  metrics.csv    one row per epoch: epoch, env_steps, wall_s, test_success_rate, test_return,
                 train_success_rate, then train_return and the losses
  checkpoint.pt  everything needed to continue: agent, collector streams, RNGs, metric rows
"""

from __future__ import annotations

import csv
import io
import json
import os
import subprocess
import time
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

import torch

from testbed.errors import UserError

METRIC_COLUMNS = ["epoch", "env_steps", "wall_s", "test_success_rate", "test_return", "train_success_rate"]
"""The fixed leading columns; train_return and the agent's losses follow in name order."""
PACKAGES = ["manipulation-testbed", "torch", "mujoco", "gymnasium", "gymnasium-robotics", "numpy", "minari", "casadi"]


def default_run_dir(task: str, agent: str, seed: int, root: str | Path = "runs") -> Path:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return Path(root) / f"{task}__{agent}__{seed}__{stamp}"


def _atomic_write(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def provenance() -> dict[str, Any]:
    """Package versions and the git commit of the working tree (None outside a git checkout)."""
    versions = {}
    for p in PACKAGES:
        try:
            versions[p] = version(p)
        except PackageNotFoundError:
            versions[p] = None
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5,
            cwd=Path(__file__).resolve().parent,
        ).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        commit = None
    return {"versions": versions, "git_commit": commit}


def write_config(run_dir: Path, config: dict[str, Any]) -> None:
    _atomic_write(run_dir / "config.json", json.dumps({**config, **provenance()}, indent=2).encode())


def read_config(run_dir: Path) -> dict[str, Any]:
    path = run_dir / "config.json"
    if not path.exists():
        raise UserError(f"{run_dir} holds no run (no config.json)")
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise UserError(f"{path} is corrupt (not valid JSON)") from None


def write_metrics(run_dir: Path, rows: list[dict[str, Any]]) -> None:
    """Rewrite metrics.csv from every row so far (the checkpoint holds the same rows)."""
    extra = sorted({k for r in rows for k in r} - set(METRIC_COLUMNS))
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=METRIC_COLUMNS + extra, restval="")
    w.writeheader()
    w.writerows(rows)
    _atomic_write(run_dir / "metrics.csv", buf.getvalue().encode())


def read_metrics(run_dir: Path) -> list[dict[str, float]]:
    path = run_dir / "metrics.csv"
    if not path.exists():
        return []
    with open(path) as f:
        return [{k: float(v) for k, v in row.items() if v != ""} for row in csv.DictReader(f)]


def save_checkpoint(run_dir: Path, state: dict[str, Any]) -> None:
    tmp = run_dir / "checkpoint.pt.tmp"
    torch.save(state, tmp)
    os.replace(tmp, run_dir / "checkpoint.pt")


def load_checkpoint(path: Path) -> dict[str, Any]:
    """The checkpoint at `path` (a file or a run directory), or a UserError if missing or corrupt."""
    if path.is_dir():
        path = path / "checkpoint.pt"
    if not path.exists():
        raise UserError(f"no checkpoint at {path}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:  # torch raises many kinds for a damaged file
        raise UserError(f"checkpoint {path} is corrupt or unreadable ({type(e).__name__})") from None
    if not isinstance(state, dict) or "agent" not in state:
        raise UserError(f"checkpoint {path} is not a testbed checkpoint")
    return state
