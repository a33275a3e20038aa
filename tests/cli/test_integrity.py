"""Runs stay whole under concurrent writers, kills, corrupt checkpoints and bad numbers (issue 13)."""

import csv
import json
import os
import signal
import time

import pytest

from tests.cli.test_bad_input import _assert_clean_error
from tests.helpers import cli, popen

B = ["--task", "FetchReach", "--agent", "ddpg_her", "n_cycles=1", "n_test=1"]


def _rows(run_dir):
    with open(run_dir / "metrics.csv") as f:
        return list(csv.DictReader(f))


def test_two_writers_of_one_folder_the_second_gets_one_line(tmp_path):
    out = tmp_path / "same"
    first = popen("train", *B, "--epochs", "8", "--seed", "1", "--out", str(out))
    deadline = time.time() + 120
    while not (out / "config.json").exists() and time.time() < deadline:
        time.sleep(0.1)
    second = cli("train", *B, "--epochs", "1", "--seed", "2", "--out", str(out))
    _assert_clean_error(second, str(out))
    resume = cli("train", "--resume", str(out))  # a resume while the first still trains: refused too
    assert first.wait(timeout=300) == 0
    if resume.returncode != 0:
        _assert_clean_error(resume, "another process")
    config = json.loads((out / "config.json").read_text())
    assert config["seed"] == 1 and len(_rows(out)) == 8
    assert not list(out.glob("*.tmp"))


def test_resume_without_its_checkpoint_keeps_the_epochs(tmp_path):
    out = tmp_path / "run"
    assert cli("train", *B, "--epochs", "2", "--out", str(out)).returncode == 0
    (out / "checkpoint.pt").unlink()
    before = (out / "metrics.csv").read_bytes()
    _assert_clean_error(cli("train", "--resume", str(out)), "checkpoint.pt is missing")
    assert (out / "metrics.csv").read_bytes() == before


def test_resume_extends_the_budget_in_config_and_refuses_seed_out_and_bad_budgets(tmp_path):
    out = tmp_path / "run"
    assert cli("train", *B, "--epochs", "1", "--out", str(out)).returncode == 0
    commit = json.loads((out / "config.json").read_text())["git_commit"]
    for args, needle in ((["--seed", "3"], "drop --seed"), (["--out", str(tmp_path / "x")], "drop --seed and --out"),
                         (["--epochs", "-1"], "--epochs must be >= 1"), (["--steps", "0"], "--steps must be >= 1"),
                         (["--until", "1.5"], "--until is a test success rate in (0, 1]")):
        _assert_clean_error(cli("train", "--resume", str(out), *args), needle)
    assert cli("train", "--resume", str(out), "--epochs", "2").returncode == 0
    config = json.loads((out / "config.json").read_text())
    assert config["budget"]["epochs"] == 2 and config["git_commit"] == commit and len(_rows(out)) == 2
    del config["budget"]["success"]  # a run recorded before --until existed
    (out / "config.json").write_text(json.dumps(config))
    assert cli("train", "--resume", str(out), "--until", "0.5").returncode == 0  # keeps the recorded epochs
    budget = json.loads((out / "config.json").read_text())["budget"]
    assert budget == {"epochs": 2, "env_steps": None, "success": 0.5, "eval_every": None} and len(_rows(out)) == 2


def test_a_corrupt_checkpoint_is_named_not_loaded(tmp_path):
    out = tmp_path / "run"
    assert cli("train", *B, "--epochs", "1", "--out", str(out)).returncode == 0
    data = bytearray((out / "checkpoint.pt").read_bytes())
    mid = len(data) // 2
    data[mid:mid + 64] = bytes(b ^ 0xFF for b in data[mid:mid + 64])
    (out / "checkpoint.pt").write_bytes(data)
    _assert_clean_error(cli("eval", str(out), "--episodes", "1"), "corrupt", "checkpoint.pt")
    _assert_clean_error(cli("train", "--resume", str(out), "--epochs", "2"), "corrupt")


def test_a_checkpoint_of_another_agent_is_refused_on_resume(tmp_path):
    reach, other = tmp_path / "ddpg", tmp_path / "td3"
    assert cli("train", *B, "--epochs", "1", "--out", str(reach)).returncode == 0
    res = cli("train", "--task", "FetchReach", "--agent", "td3_her", "n_cycles=1", "n_test=1", "--epochs", "1",
              "--out", str(other))
    assert res.returncode == 0, res.stderr
    (reach / "checkpoint.pt").write_bytes((other / "checkpoint.pt").read_bytes())
    _assert_clean_error(cli("train", "--resume", str(reach), "--epochs", "2"), "checkpoint is of agent 'td3_her'")
    store = tmp_path / "minari"  # the same folder as a demos expert: refused before anything is collected
    res = cli("demos", "collect", "--task", "FetchReach", "--expert", str(reach), "--episodes", "2",
              env={"MINARI_DATASETS_PATH": str(store)})
    _assert_clean_error(res, f"--expert {reach}: its checkpoint is of agent 'td3_her'")
    assert not any(store.glob("*/*/data"))


def test_a_dataset_corrupted_after_its_first_episode_is_named_not_used(tmp_path):
    env = {"MINARI_DATASETS_PATH": str(tmp_path / "minari")}
    assert cli("demos", "collect", "--task", "FetchReach", "--episodes", "4", env=env).returncode == 0
    (h5,) = (tmp_path / "minari").glob("fetch-reach/scripted-v0/data/*.hdf5")
    data = bytearray(h5.read_bytes())
    at = int(len(data) * 0.6)  # past the first episode's arrays
    data[at:at + 4096] = b"\xff" * 4096
    h5.write_bytes(data)
    needle = "dataset 'fetch-reach/scripted-v0' is corrupt: episode"
    _assert_clean_error(cli("demos", "verify", "fetch-reach/scripted-v0", env=env), needle)
    _assert_clean_error(cli("train", "--task", "FetchReach", "--agent", "bc", "--demos", "fetch-reach/scripted-v0",
                            "--epochs", "1", "--out", str(tmp_path / "bc"), env=env), needle)
    assert not (tmp_path / "bc").exists()
    left = tmp_path / "minari" / ".testbed-staging-999999999-x"  # a killed write's leftover (no such pid)
    left.mkdir()
    res = cli("demos", "check", env=env)
    assert res.returncode == 1 and needle in res.stdout and f"leftover: {left}" in res.stdout, res.stdout
    res = cli("demos", "check", "--clean", env=env)
    assert res.returncode == 1 and "deleted" in res.stdout and not left.exists()  # the corrupt dataset stays


@pytest.mark.parametrize("setting, needle", [
    ("lr_critic=inf", "lr_critic must be a finite number"), ("action_l2=nan", "action_l2 must be a finite"),
    ("her_k=nan", "her_k must be a finite"), ("lr_actor=0", "lr_actor must be in (0, 1], got 0"),
    ("lr_critic=3", "in (0, 1], got 3"), ("noise_eps=-1", "noise_eps must be >= 0"), ("device=cuda", "device"),
])
def test_non_finite_and_out_of_range_settings(setting, needle, tmp_path):
    _assert_clean_error(cli("train", *B, "--epochs", "1", "--out", str(tmp_path / "r"), setting), needle)
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("args", [["train", *B, "--seed", "-1"], ["train", *B, "--seed", str(2**64)],
                                  ["demos", "collect", "--task", "FetchReach", "--episodes", "1", "--seed", "-1"],
                                  ["demos", "collect", "--task", "FetchReach", "--episodes", "1", "--noise", "nan"]])
def test_seeds_and_noise_out_of_range(args, tmp_path):
    res = cli(*args, cwd=tmp_path)
    assert res.returncode == 2 and "Traceback" not in res.stderr, res.stderr


def test_sigterm_ends_a_run_cleanly_and_it_resumes(tmp_path):
    out = tmp_path / "run"
    proc = popen("train", *B, "--epochs", "30", "--out", str(out))
    deadline = time.time() + 120
    while not (out / "metrics.csv").exists() and time.time() < deadline:
        time.sleep(0.1)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "--resume" in err and "Traceback" not in err, err
    assert cli("train", "--resume", str(out), "--epochs", str(len(_rows(out)) + 1)).returncode == 0


def test_dataset_ids_minari_refuses_are_refused_before_collecting(tmp_path):
    env = {"MINARI_DATASETS_PATH": str(tmp_path / "store")}
    import os

    old = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    try:
        for bad in ("t/x-v0", "ab/c.d-v0", "Fetch/x-v0", "fetch-reach/noversion"):
            res = cli("demos", "collect", "--task", "FetchReach", "--episodes", "2", "--id", bad)
            _assert_clean_error(res, "must look like namespace/name-v0")
            assert "collecting" not in res.stdout  # refused before any episode
        assert not (tmp_path / "store").exists() or not any((tmp_path / "store").iterdir())
        # a killed write's staging folder is never listed as a dataset, and `demos list` names it
        assert cli("demos", "collect", "--task", "FetchReach", "--episodes", "2", "--id", "ok/x-v0").returncode == 0
        (tmp_path / "store" / ".testbed-staging-999999999-abcd" / "ok").mkdir(parents=True)
        res = cli("demos", "list")
        assert res.returncode == 0 and "ok/x-v0" in res.stdout and "leftover of a killed" in res.stdout
        assert cli("train", "--task", "FetchReach", "--agent", "bc", "--demos", "ok/x-v0", "--epochs", "1",
                   "--out", str(tmp_path / "bc")).returncode == 0
    finally:
        for k, v in old.items():
            os.environ.pop(k) if v is None else os.environ.__setitem__(k, v)


def _children(pid):
    import os

    kids = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as f:
                    if int(f.read().rsplit(")", 1)[1].split()[1]) == pid:
                        kids.append(int(d))
            except (OSError, IndexError, ValueError):
                pass
    return kids


def _cmdline(pid):
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read()
    except OSError:
        return b""


def _alive(pid):

    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def test_a_killed_compare_leaves_no_worker_training(tmp_path):
    out = tmp_path / "report"
    proc = popen("compare", "--preset", "smoke", "--out", str(out), "--jobs", "2", "n_cycles=20")
    deadline = time.time() + 180
    while not list(out.glob("runs/*/config.json")) and time.time() < deadline:
        time.sleep(0.2)
    workers = [k for k in _children(proc.pid) if _alive(k)]
    assert workers, "the grid's pool workers should be running"
    proc.kill()  # SIGKILL: the driver runs no cleanup of its own
    proc.wait(timeout=30)
    deadline = time.time() + 30
    while any(_alive(w) for w in workers) and time.time() < deadline:
        time.sleep(0.2)
    assert not any(_alive(w) for w in workers)


def test_a_killed_cell_stops_the_grid_with_one_line_that_says_so(tmp_path):
    """SIGKILL of one cell's process (as the out-of-memory killer would): the driver says which cells ran and
    how many are finished, not that every cell failed; the rerun finishes the grid."""
    out = tmp_path / "report"
    proc = popen("compare", "--preset", "smoke", "--out", str(out), "--jobs", "2", "n_cycles=20")
    deadline = time.time() + 180
    while not list(out.glob("runs/*/checkpoint.pt")) and time.time() < deadline:
        time.sleep(0.2)
    cells = [k for k in _children(proc.pid) if _alive(k) and b"resource_tracker" not in _cmdline(k)]
    assert cells, "the grid's pool workers should be running"
    os.kill(cells[0], signal.SIGKILL)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 2, err
    lines = [ln for ln in err.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1 and "Traceback" not in err, err
    assert "a cell's process died (killed by signal 9) while FetchReach/" in lines[0], lines[0]
    assert "cells failed" not in lines[0] and "BrokenProcessPool" not in lines[0], lines[0]


def test_outputs_are_checked_before_the_work(tmp_path):
    out = tmp_path / "run"
    assert cli("train", *B, "--epochs", "1", "--out", str(out)).returncode == 0
    for video, needle in ((tmp_path / "missing" / "v.gif", "does not exist"), (tmp_path / "v.avi", ".gif or .mp4")):
        res = cli("eval", str(out), "--video", str(video))
        _assert_clean_error(res, needle)
        assert "test success" not in res.stdout  # refused before evaluating
    _assert_clean_error(cli("train", *B, "--epochs", "1", "--out", str(tmp_path / ("x" * 300))), "too long")
    _assert_clean_error(cli("train", *B, "--epochs", "1", "buffer_size=1e12", cwd=tmp_path),  # no --out: runs/ here
                        "buffer_size must be in [1, 100,000,000]")
    import os

    locked = tmp_path / "ro"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        if not os.access(locked, os.W_OK):  # root writes anywhere: then read-only folders do not bind
            _assert_clean_error(cli("train", *B, "--epochs", "1", "--out", str(locked / "r")), "cannot write")
            _assert_clean_error(cli("eval", str(out), "--video", str(locked / "v.gif")), "not writable")
    finally:
        locked.chmod(0o700)


def test_a_store_that_is_a_file_is_refused_before_collecting(tmp_path):
    import os

    store = tmp_path / "store"
    store.write_text("not a folder")
    env = {**os.environ, "MINARI_DATASETS_PATH": str(store)}
    import subprocess
    import sys

    res = subprocess.run([sys.executable, "-m", "testbed.cli", "demos", "collect", "--task", "FetchReach",
                          "--episodes", "2"], capture_output=True, text=True, env=env, timeout=120)
    _assert_clean_error(res, "is a file")
    assert store.read_text() == "not a folder"


def test_run_folder_names_started_in_one_second_differ():
    from testbed.runs import default_run_dir

    assert len({default_run_dir("FetchReach", "ddpg_her", 0) for _ in range(50)}) == 50


def test_model_check_seed_and_hand_edited_config_types(tmp_path):
    _assert_clean_error(cli("model-check", "--task", "FetchReach", "--model", "mlp", "--seed", "-1",
                            "--out", str(tmp_path / "m")), "--seed")
    out = tmp_path / "run"
    assert cli("train", *B, "--epochs", "1", "--out", str(out)).returncode == 0
    config = json.loads((out / "config.json").read_text())
    config["agent_config"]["batch_size"] = "many"
    (out / "config.json").write_text(json.dumps(config))
    _assert_clean_error(cli("train", "--resume", str(out), "--epochs", "2"), "batch_size must be an int")
    config["agent_config"]["batch_size"] = 256
    config["budget"]["success"] = "most"
    (out / "config.json").write_text(json.dumps(config))
    _assert_clean_error(cli("train", "--resume", str(out)), "budget.success must be a number")
    config["budget"]["success"], config["agent_config"]["batch_size"] = None, "many"
    (out / "config.json").write_text(json.dumps(config))
    _assert_clean_error(cli("eval", str(out), "--episodes", "1"), "batch_size")


def test_a_checkpoint_of_another_seed_or_task_is_refused_by_resume_and_eval(tmp_path):
    """A seed-1 checkpoint copied into a seed-0 folder, or a FetchReach-dense one into a FetchReach folder:
    `--resume` and `eval` say so in one line and leave the folder as it was."""
    import shutil

    common = ("--agent", "ddpg_her", "--epochs", "1", "n_cycles=1", "n_test=1")
    for name, task, seed in (("a", "FetchReach", "0"), ("b", "FetchReach", "1"), ("c", "FetchReach-dense", "0")):
        res = cli("train", "--task", task, "--seed", seed, "--out", str(tmp_path / name), *common)
        assert res.returncode == 0, res.stderr
    for other, needle in (("b", "its checkpoint is of seed 1, but config.json says 0"),
                          ("c", "its checkpoint is of task 'FetchReach-dense', but config.json says 'FetchReach'")):
        target = tmp_path / f"a_{other}"
        shutil.copytree(tmp_path / "a", target)
        shutil.copy(tmp_path / other / "checkpoint.pt", target / "checkpoint.pt")
        before = (target / "metrics.csv").read_bytes()
        _assert_clean_error(cli("train", "--resume", str(target), "--epochs", "2"), needle)
        _assert_clean_error(cli("eval", str(target), "--episodes", "1"), needle)
        assert (target / "metrics.csv").read_bytes() == before


def test_a_damaged_last_row_of_metrics_is_one_line_and_resume_restores_it(tmp_path):
    out = tmp_path / "run"
    assert cli("train", *B, "--epochs", "1", "--out", str(out)).returncode == 0
    good = (out / "metrics.csv").read_text()
    with open(out / "metrics.csv", "a") as f:
        f.write("2,garbage\n")
    res = cli("train", "--resume", str(out), "--epochs", "1")  # the checkpoint holds the rows: rewritten
    assert res.returncode == 0, res.stderr
    assert (out / "metrics.csv").read_text() == good
    from testbed import runs
    from testbed.errors import UserError

    (out / "metrics.csv").write_text(good + "2,garbage\n")
    with pytest.raises(UserError, match="is damaged at line 3"):
        runs.read_metrics(out)
