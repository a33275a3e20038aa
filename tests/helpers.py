"""Helpers shared by the tests: run the real CLI in a subprocess."""

import contextlib
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent


def cli(*args: str, cwd: Path | None = None, timeout: float = 300,
        env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    """The real CLI in a subprocess; `env` adds to (or overrides) this process's environment."""
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "COLUMNS": "200", **(env or {})}
    return subprocess.run([sys.executable, "-m", "testbed.cli", *args], capture_output=True, text=True,
                          cwd=cwd or REPO, timeout=timeout, env=env)


def popen(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "testbed.cli", *args], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, cwd=REPO)


@contextlib.contextmanager
def scripted_demos(root: Path, task: str, episodes: int = 100):
    """A private MINARI_DATASETS_PATH under root holding `episodes` scripted demos of `task`, for the block."""
    mp = pytest.MonkeyPatch()
    mp.setenv("MINARI_DATASETS_PATH", str(root / "minari"))
    try:
        res = cli("demos", "collect", "--task", task, "--episodes", str(episodes))
        assert res.returncode == 0, res.stderr
        yield root
    finally:
        mp.undo()
