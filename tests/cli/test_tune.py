"""`testbed tune`: bad spaces refused before anything is written; a real study on FetchReach, killed and
rerun, finishes with the killed trial repeated and a best.toml that `settings=` applies."""

import csv
import signal
import subprocess
import sys
import time

import pytest

from tests.helpers import REPO, cli

TUNE = ("tune", "--task", "FetchReach", "--agent", "ddpg_her")


@pytest.mark.parametrize("space, said", [
    ("[lr_actr]\nlow = 1e-4\nhigh = 1e-3\n", "is not a setting of this run; valid:"),
    ("[batch_size]\nlow = 0\nhigh = 512\n", "[batch_size] 0:"),  # a value the run itself refuses
    ("[lr_actor\n", "is not valid TOML"),
])
def test_bad_spaces_get_one_line_and_write_nothing(tmp_path, space, said):
    (tmp_path / "space.toml").write_text(space)
    out = tmp_path / "study"
    res = cli(*TUNE, "--space", str(tmp_path / "space.toml"), "--out", str(out))
    assert res.returncode == 2 and said in res.stderr, res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and not out.exists()


@pytest.mark.parametrize("args, said", [
    (("--objective", "steps:1.5"), "valid are final"),
    (("--trials", "0"), "--trials must be >= 1"),
    (("--backend", "slurm"), "unknown --backend 'slurm'"),
    (("lr_actor",), "extra arguments are field=value"),
])
def test_bad_options_get_one_line(tmp_path, args, said):
    (tmp_path / "space.toml").write_text("[batch_size]\nchoices = [128, 256]\n")
    res = cli(*TUNE, "--space", str(tmp_path / "space.toml"), "--out", str(tmp_path / "study"), *args)
    assert res.returncode == 2 and said in res.stderr, res.stderr
    assert not (tmp_path / "study").exists()


def test_a_killed_study_goes_on_and_its_best_set_trains(tmp_path):
    space = tmp_path / "space.toml"
    space.write_text("[lr_actor]\nlow = 1e-4\nhigh = 3e-3\nlog = true\n[batch_size]\nchoices = [128, 256]\n")
    out = tmp_path / "study"
    args = (*TUNE, "--space", str(space), "--trials", "3", "--steps", "3000", "--out", str(out),
            "--objective", "steps:0.6", "n_test=5", "n_batches=20")
    proc = subprocess.Popen([sys.executable, "-m", "testbed.cli", *args], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 240
    while time.time() < deadline and not (out / "trials" / "0001" / "checkpoint.pt").exists():
        time.sleep(0.5)  # kill it inside its second trial, after an epoch of it is checkpointed
    proc.send_signal(signal.SIGTERM)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "rerun the same `testbed tune`" in stderr, (stdout, stderr)
    with open(out / "trials.csv") as f:
        assert [r["state"] for r in csv.DictReader(f)] == ["complete"], (stdout, stderr)
    epochs_before = (out / "trials" / "0001" / "metrics.csv").read_text().count("\n")

    other = cli(*TUNE, "--space", str(space), "--trials", "3", "--steps", "4000", "--out", str(out))
    assert other.returncode == 2 and "holds another study (it differs in objective, overrides, steps)" in other.stderr

    res = cli(*args, timeout=400)
    assert res.returncode == 0, res.stderr
    with open(out / "trials.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["state"] for r in rows] == ["complete", "fail", "complete", "complete"], rows
    assert rows[1]["note"] == "killed; repeated as trial 2" and rows[2]["lr_actor"] == rows[1]["lr_actor"]
    assert not (out / "trials" / "0001").exists()  # its folder went on as trial 2's, from its checkpoint
    assert (out / "trials" / "0002" / "metrics.csv").read_text().count("\n") >= epochs_before
    best = min(rows, key=lambda r: float(r["score"] or "inf"))
    text = (out / "best.toml").read_text()
    assert '[best."FetchReach"]' in text and f"batch_size = {best['batch_size']}" in text and "n_test = 5" in text
    run = tmp_path / "run"
    res = cli("train", "--task", "FetchReach", "--agent", "ddpg_her", "--steps", "1000", "--out", str(run),
              f"settings={out / 'best.toml'}")
    assert res.returncode == 0, res.stderr
    assert f"batch_size={best['batch_size']}" in (run / "config.json").read_text()
