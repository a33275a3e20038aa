"""Run directories: config.json, metrics.csv and checkpoint.pt, all written atomically.

runs/<task>__<agent>__<seed>__<timestamp>/
  config.json    resolved config, package versions, git commit; `resumes` lists resumes with other settings
  metrics.csv    one row per test (every epoch, or every eval_every env steps): epoch, env_steps, wall_s,
                 cpu_s (CPU seconds of the process and its env workers: robust to a busy machine),
                 test_success_rate, test_return, train_success_rate, then train_return and the losses
  checkpoint.pt  everything needed to continue: agent, collector streams, RNGs, metric rows
"""

from __future__ import annotations

import contextlib
import csv
import fcntl
import io
import json
import os
import secrets
import subprocess
import time
import zipfile
from collections.abc import Iterator
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

import numpy as np
import torch

from testbed.errors import UserError, why
from testbed.stopping import pid_alive

METRIC_COLUMNS = ["epoch", "env_steps", "wall_s", "cpu_s", "test_success_rate", "test_return", "train_success_rate"]
"""The fixed leading columns; train_return and the agent's losses follow in name order."""
PACKAGES = ["manipulation-testbed", "torch", "mujoco", "gymnasium", "gymnasium-robotics", "numpy", "minari", "casadi"]


def default_run_dir(task: str, agent: str, seed: int, root: str | Path = "runs") -> Path:
    """runs/<task>__<agent>__<seed>__<timestamp>-<8 hex>: two runs started in the same second differ."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return Path(root) / f"{task}__{agent}__{seed}__{stamp}-{secrets.token_hex(4)}"


LOCK = ".lock"
"""The file in a run folder whose exclusive lock its one writer holds (it names the writer's pid)."""


@contextlib.contextmanager
def hold(run_dir: Path, what: str = "run folder") -> Iterator[None]:
    """Hold run_dir's exclusive lock for the block; a second writer gets a UserError at once.

    The lock is the kernel's (flock), so it dies with its process; the temp files of atomic writes a killed
    writer left in run_dir are removed once the lock is held (drop_stale_temps)."""
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        fd = os.open(run_dir / LOCK, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as e:
        raise UserError(f"cannot write the {what} {run_dir}: {e.strerror}") from None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
            raise UserError(f"{what} {run_dir} is being written by another process (pid {holder}); "
                            "wait for it to finish or stop it") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, str(os.getpid()).encode(), 0)
        drop_stale_temps(run_dir)
        yield
    finally:
        os.close(fd)  # releases the lock


def drop_stale_temps(folder: Path) -> None:
    """Remove the temp files atomic() left in folder for processes that are gone: a SIGKILL runs no finally
    block, so a write it cut short leaves its `<name>.<pid>.tmp` behind. A live process's temp file stays."""
    for tmp in folder.glob("*.*.tmp"):
        pid = tmp.name.rsplit(".", 2)[1]
        if pid.isdigit() and not pid_alive(int(pid)):
            with contextlib.suppress(OSError):  # one that cannot be removed stays; the run goes on
                tmp.unlink()


@contextlib.contextmanager
def atomic(path: Path) -> Iterator[Path]:
    """A temporary file beside `path` for the block to write; when the block ends it is synced to disk and
    replaces `path` in one step. On any failure (a full disk, a kill) it is removed and `path` keeps what
    it held. A write the system refuses is a UserError naming the file (torch.save reports a full disk as a
    RuntimeError: save_torch turns it into an OSError)."""
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")  # per process: two writers never share one
    try:
        yield tmp
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except OSError as e:
        kept = "it keeps what it held" if path.exists() else "nothing was written"
        raise UserError(f"cannot write {path}: {e.strerror or e}; {kept}") from None
    finally:
        tmp.unlink(missing_ok=True)


def save_torch(obj: Any, path: Path) -> None:
    """torch.save(obj) to path, atomically. torch reports a failed write (a full disk) as a RuntimeError
    ("iostream error", "unexpected pos"); serialising a dict of tensors fails no other way, so it is an
    OSError here, and a UserError naming the file from atomic()."""
    with atomic(path) as tmp:
        try:
            torch.save(obj, tmp)
        except RuntimeError as e:
            import errno
            import shutil

            full = shutil.disk_usage(tmp.parent).free < 1 << 20
            raise OSError(errno.ENOSPC if full else errno.EIO, "No space left on device" if full else
                          f"the write failed ({str(e).splitlines()[0][:80]})") from None


def _atomic_write(path: Path, data: bytes) -> None:
    with atomic(path) as tmp:
        tmp.write_bytes(data)


SPEED_ISA = ("avx2", "avx512f", "avx512_bf16", "amx_bf16")
"""the instruction sets that set how fast torch's products run, as /proc/cpuinfo names them"""


def machine() -> dict[str, Any]:
    """The machine a run trains on, so CPU-hours from different machines are not compared unawares: the CPU's
    model name, its cores, and which of SPEED_ISA it has (from /proc/cpuinfo; empty where there is none)."""
    model, flags = "", set()
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name" and not model:
                model = value.strip()
            elif key.strip() == "flags" and not flags:
                flags = set(value.split())
    return {"cpu": model, "cores": os.cpu_count(), "isa": [f for f in SPEED_ISA if f in flags]}


def provenance() -> dict[str, Any]:
    """Package versions, the git commit of the working tree (None outside a git checkout) and the machine."""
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
    return {"versions": versions, "git_commit": commit, "machine": machine()}


def write_config(run_dir: Path, config: dict[str, Any]) -> None:
    _atomic_write(run_dir / "config.json", json.dumps({**config, **provenance()}, indent=2).encode())


def update_config(run_dir: Path, **fields: Any) -> None:
    """Replace some top-level fields of config.json (e.g. the budget a resume extends), atomically."""
    _atomic_write(run_dir / "config.json", json.dumps({**read_config(run_dir), **fields}, indent=2).encode())


def segments(config: dict[str, Any]) -> list[dict[str, Any]]:
    """The run settings a run trained with, one table per stretch: as it started, then after each resume
    that changed them (config.json's `resumes`)."""
    now = dict(config.get("train", {}))
    out = [dict(now)]
    for entry in config.get("resumes", []):
        now.update({k: v for k, (_, v) in entry["changed"].items()})
        out.append(dict(now))
    return out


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
    """metrics.csv's rows as numbers; a row that is cut short or not numbers is a UserError naming it."""
    path = run_dir / "metrics.csv"
    if not path.exists():
        return []
    rows = []
    try:
        with open(path, newline="") as f:
            for i, row in enumerate(csv.DictReader(f), start=2):
                if None in row or None in row.values():  # more or fewer fields than the header
                    raise ValueError(i)
                rows.append({k: float(v) for k, v in row.items() if v != ""})
    except (ValueError, csv.Error, UnicodeDecodeError) as e:
        line = e.args[0] if e.args and isinstance(e.args[0], int) else len(rows) + 2
        raise UserError(f"{path} is damaged at line {line} (not a row of numbers); restore it from the run's "
                        "checkpoint with `testbed train --resume`, or start a new run") from None
    return rows


RAW_DTYPES = frozenset(np.dtype(t) for t in
                       ("float16", "float32", "float64", "int8", "int16", "int32", "int64", "uint8", "bool"))
"""numpy dtypes a checkpoint stores as raw tensor storage: torch.save pickles an ndarray ~30x slower than a
tensor of the same bytes (500 MB: 14 s against 0.4 s), and replays are ndarrays of up to GBs"""
ARRAY_TAG = "__ndarray__"


def to_storage(obj: Any) -> Any:
    """`obj` with its ndarrays as raw tensor storage, for torch.save (see _tensors)."""
    return _tensors(obj)


def from_storage(obj: Any) -> Any:
    """The inverse of to_storage, for what torch.load read."""
    return _arrays(obj)


def _tensors(obj: Any) -> Any:
    """`obj` with every ndarray of a RAW_DTYPES dtype inside dicts, lists and tuples as {ARRAY_TAG: tensor}
    (zero-copy views)."""
    if isinstance(obj, np.ndarray) and obj.dtype in RAW_DTYPES and all(s >= 0 for s in obj.strides):
        return {ARRAY_TAG: torch.from_numpy(obj if obj.flags.writeable else obj.copy())}
    if isinstance(obj, dict):
        return {k: _tensors(v) for k, v in obj.items()}
    if type(obj) in (list, tuple):
        return type(obj)(_tensors(v) for v in obj)
    return obj


def _arrays(obj: Any) -> Any:
    """The inverse of _tensors: each {ARRAY_TAG: tensor} back to its ndarray."""
    if isinstance(obj, dict):
        if len(obj) == 1 and ARRAY_TAG in obj:
            return obj[ARRAY_TAG].numpy()
        return {k: _arrays(v) for k, v in obj.items()}
    if type(obj) in (list, tuple):
        return type(obj)(_arrays(v) for v in obj)
    return obj


def save_checkpoint(run_dir: Path, state: dict[str, Any]) -> None:
    """state -> run_dir/checkpoint.pt, atomically (a kill mid-write leaves the previous checkpoint)."""
    save_torch(_tensors(state), run_dir / "checkpoint.pt")


def load_checkpoint(path: Path) -> dict[str, Any]:
    """The checkpoint at `path` (a file or a run directory), or a UserError if missing or corrupt."""
    if path.is_dir():
        path = path / "checkpoint.pt"
    if not path.exists():
        raise UserError(f"no checkpoint at {path}")
    try:  # torch.load does not check the archive's CRCs: a flipped byte would load as a wrong weight
        bad = zipfile.ZipFile(path).testzip()
    except (zipfile.BadZipFile, OSError, EOFError, ValueError):
        bad = "the archive"
    if bad is not None:
        raise UserError(f"checkpoint {path} is corrupt ({bad} fails its checksum); resume from a copy or retrain")
    try:
        state = _arrays(torch.load(path, map_location="cpu", weights_only=False))
    except Exception as e:  # torch raises many kinds for a damaged file
        raise UserError(f"checkpoint {path} is corrupt or unreadable ({why(e)})") from None
    if not isinstance(state, dict) or "agent" not in state:
        raise UserError(f"checkpoint {path} is not a testbed checkpoint")
    return state
