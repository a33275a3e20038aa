"""Kill a training run mid-epoch, resume it: epochs continue, nothing lost or repeated."""

import csv
import signal
import time

import numpy as np
import pytest

from tests.helpers import cli, popen


def _epochs(run_dir):
    path = run_dir / "metrics.csv"
    if not path.exists():
        return []
    with open(path) as f:
        return [int(r["epoch"]) for r in csv.DictReader(f)]


@pytest.mark.parametrize("sig", [signal.SIGKILL])
def test_kill_and_resume_loses_and_repeats_nothing(tmp_path, sig):
    out = tmp_path / "run"
    args = ["train", "--task", "FetchReach", "--agent", "ddpg_her", "--epochs", "6", "--out", str(out),
            "n_cycles=2", "n_batches=20"]
    proc = popen(*args)
    deadline = time.time() + 240
    while len(_epochs(out)) < 2 and time.time() < deadline:
        time.sleep(0.2)
    time.sleep(0.5)  # somewhere inside the next epoch
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    if sig == signal.SIGINT:  # Ctrl-C: one line, no traceback
        assert proc.returncode == 130 and "--resume" in err and "Traceback" not in err, err
    done = _epochs(out)
    assert 2 <= len(done) < 6, done
    res = cli("train", "--resume", str(out))
    assert res.returncode == 0, res.stderr
    assert _epochs(out) == [1, 2, 3, 4, 5, 6]
    with open(out / "metrics.csv") as f:
        steps = [int(float(r["env_steps"])) for r in csv.DictReader(f)]
    assert steps == [200 * e for e in range(1, 7)]


def test_tensorboard_scalars_equal_metrics_csv_and_survive_a_resume(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out = tmp_path / "run"
    args = ["--task", "FetchReach", "--agent", "ddpg_her", "n_cycles=1", "n_test=1", "tensorboard=true"]
    assert cli("train", *args, "--epochs", "2", "--out", str(out)).returncode == 0
    res = cli("train", "--resume", str(out), "--epochs", "3")
    assert res.returncode == 0, res.stderr
    board = EventAccumulator(str(out / "tb"))
    board.Reload()
    with open(out / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    for key, tag in (("test_success_rate", "test/success_rate"), ("critic_loss", "loss/critic_loss"),
                     ("wall_s", "time/wall_s")):
        events = board.Scalars(tag)
        assert [e.step for e in events] == [int(float(r["env_steps"])) for r in rows]
        np.testing.assert_allclose([e.value for e in events], [float(r[key]) for r in rows], rtol=1e-6)


def _catches_sigterm(pid):
    """Whether process pid has a SIGTERM handler installed (its SigCgt mask in /proc)."""
    try:
        with open(f"/proc/{pid}/status") as f:
            mask = next(int(line.split()[1], 16) for line in f if line.startswith("SigCgt:"))
    except (OSError, StopIteration):
        return False
    return bool(mask >> (signal.SIGTERM - 1) & 1)


def test_sigterm_at_any_point_of_start_up_is_exit_130_and_leaves_a_resumable_folder(tmp_path):
    """SIGTERM from the moment the CLI's handler is in place (before its imports; nothing is written before
    it) to the first checkpoint (issue 29: once in 15 tries one was lost): exit 130 every time, and whatever
    folder is left either holds no run or resumes to the end."""
    import subprocess
    import sys

    from tests.helpers import REPO

    codes = []  # the budget (100 epochs) outlasts every delay: no run ends before its signal
    for i, delay in enumerate((0.0, 0.05, 0.15, 0.3, 0.5, 0.8, 1.2, 1.8, 2.5, "config", "checkpoint")):
        out = tmp_path / f"r{i}"
        proc = subprocess.Popen([sys.executable, "-m", "testbed.cli", "train", "--task", "FetchReach", "--agent",
                                 "ddpg_her", "--epochs", "100", "--out", str(out), "n_cycles=1", "n_batches=2",
                                 "n_test=1"], cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        while not _catches_sigterm(proc.pid) and proc.poll() is None:
            time.sleep(0.001)
        assert not out.exists()  # the handler is in place before anything is written
        if isinstance(delay, float):
            time.sleep(delay)
        else:
            marker = out / ("config.json" if delay == "config" else "checkpoint.pt")
            while not marker.exists() and proc.poll() is None:
                time.sleep(0.002)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
        codes.append((delay, proc.returncode, err.strip().splitlines()[-1:]))
        assert "Traceback" not in err, err
        assert not [p for p in out.rglob("*.tmp")] if out.exists() else True
    assert [c for c in codes if c[1] != 130] == [], codes
    for i in (9, 10):  # killed after config.json, and after the first checkpoint: both go on to the end
        res = cli("train", "--resume", str(tmp_path / f"r{i}"), "--epochs", "2")
        assert res.returncode == 0 and _epochs(tmp_path / f"r{i}") == [1, 2], res.stderr
