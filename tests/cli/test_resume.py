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
    for key in ("test_success_rate", "critic_loss", "wall_s"):
        events = board.Scalars(key)
        assert [e.step for e in events] == [int(float(r["env_steps"])) for r in rows]
        np.testing.assert_allclose([e.value for e in events], [float(r[key]) for r in rows], rtol=1e-6)
