"""Run a grid's cells as Ray tasks: on a local Ray instance, or on a cluster joined with --address.

Where results live: every cell writes its run folder under `--out`, resolved to an absolute path on the
driver, so `--out` must name a folder every node sees at that same path (a shared filesystem: NFS, a
mounted bucket, or one machine). Nothing is shipped back through Ray; the driver reads the folders when
it writes the report, and checks each finished cell's folder is visible to it.

Fault tolerance: a cell whose worker process or node dies is retried by Ray (up to RETRIES times) and
resumes from its last checkpoint, as `testbed train --resume` does: no finished epoch is lost or repeated.
A cell that raises is not retried (the same error would recur); the other cells go on. A killed driver,
rerun with the same `--out`, skips finished cells and resumes partial ones.
"""

from __future__ import annotations

import os
import socket
from pathlib import Path
from typing import Any

from experiments.grid import POLL_S, _resolve, _run_cell, cell_dir, cells, one_line, raise_failures
from experiments.presets import Preset
from experiments.progress import Cell, GridProgress
from testbed.errors import UserError

RETRIES = 3
"""times Ray reruns a cell whose worker process or node died"""


def import_ray() -> Any:
    try:
        import ray
    except ImportError:
        raise UserError('--backend ray needs the ray package: pip install -e ".[ray]"') from None
    return ray


def check_address(address: str) -> None:
    """An --address that accepts no TCP connection is one line here, not a minute of Ray's retries."""
    if address == "auto":
        return
    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if not sep or not host or not port.isdigit():
        raise UserError(f"--address {address!r} is not HOST:PORT (e.g. 10.0.0.1:6379, the head node's "
                        "`ray start --head` address) or auto")
    try:
        socket.create_connection((host, int(port)), timeout=3).close()
    except OSError as e:
        raise UserError(f"--address {address}: no Ray cluster answers there ({e.strerror or e}); start one "
                        "with `ray start --head` on the head node, or leave --address out for a local one") from None


def cell_resources(preset: Preset, cell: Cell, jobs: int) -> dict[str, float]:
    """What one cell asks Ray for: one CPU (its runs use one torch thread), and a GPU if it asks device=cuda."""
    run = _resolve(preset, *cell, Path("unused"), jobs)
    return {"num_cpus": 1, "num_gpus": 1 if run.train_cfg.device == "cuda" else 0}


def _ray_cell(task: str, agent: str, seed: int, preset: Preset, run_dir: Path, jobs: int,
              env: dict[str, str]) -> Cell:
    os.environ.update(env)  # e.g. MINARI_DATASETS_PATH of the report's demos
    return _run_cell(task, agent, seed, preset, run_dir, jobs)


def run_grid_ray(preset: Preset, report_dir: Path, jobs: int, progress: GridProgress,
                 address: str | None = None) -> None:
    """Every cell as a Ray task; without address a local instance of `jobs` CPUs, else the cluster there."""
    ray = import_ray()
    if address:
        check_address(address)
    todo = progress.longest_first(cells(preset))
    resources = {c: cell_resources(preset, c, max(jobs, 2)) for c in todo}
    started_here = not ray.is_initialized()
    if started_here:
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(num_cpus=jobs, include_dashboard=False, log_to_driver=False)
    report_dir = report_dir.resolve()
    env = {k: v for k, v in os.environ.items() if k in ("MINARI_DATASETS_PATH", "MUJOCO_GL")}
    remote = ray.remote(_ray_cell)
    pending: dict[Any, Cell] = {}
    try:
        for c in todo:
            task = remote.options(**resources[c], max_retries=RETRIES, retry_exceptions=False, name=cell_name(c))
            pending[task.remote(*c, preset, cell_dir(report_dir, *c), max(jobs, 2), env)] = c
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=POLL_S)
            for ref in ready:
                c = pending.pop(ref)
                try:
                    ray.get(ref)
                    if not (cell_dir(report_dir, *c) / "metrics.csv").exists():
                        raise UserError(f"{cell_name(c)} finished but its folder is not under {report_dir} here: "
                                        "--out must be a folder every node sees at the same path")
                    progress.update(done=c)
                except ray.exceptions.RayError as e:
                    progress.update(failed=(c, one_line(e.as_instanceof_cause() if hasattr(e, "as_instanceof_cause")
                                                        else e)))
            progress.update(running={c for c in pending.values() if started(report_dir, c)})
    except BaseException:  # Ctrl-C, SIGTERM: stop the cells now; each resumes on a rerun
        for ref in pending:
            ray.cancel(ref, force=True)
        raise
    finally:
        if started_here:
            ray.shutdown()
    raise_failures(progress)


def cell_name(c: Cell) -> str:
    return f"{c[0]}__{c[1]}__{c[2]}"


def started(report_dir: Path, c: Cell) -> bool:
    """A cell is running once its run folder holds config.json (written as training starts)."""
    return (cell_dir(report_dir, *c) / "config.json").exists()
