"""A full disk at any write: one line, exit 2, what existed before intact, no temp file left (issue 29).
Each case writes into a small tmpfs mounted for it (CI runs as root; skipped where mounting is refused)."""

import contextlib
import shutil
import subprocess

import pytest

from tests.helpers import cli

TRAIN = ("train", "--task", "FetchReach", "--agent", "ddpg_her", "n_cycles=1", "n_batches=2", "n_test=2")


@contextlib.contextmanager
def tiny_disk(where, size):
    where.mkdir(parents=True, exist_ok=True)
    res = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)], capture_output=True,
                         text=True)
    if res.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({res.stderr.strip() or 'mount failed'}); it needs root")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], check=False)


def one_line(res, said):
    assert res.returncode == 2 and said in res.stderr, res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and "Traceback" not in res.stderr, res.stderr


def leftovers(root):
    return [p for p in root.rglob("*") if ".tmp" in p.name or ".testbed-staging-" in p.name]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    out = tmp_path_factory.mktemp("full") / "run"
    res = cli(*TRAIN, "--epochs", "1", "--out", str(out))
    assert res.returncode == 0, res.stderr
    return out


def test_a_new_run_on_a_full_disk(tmp_path):
    with tiny_disk(tmp_path / "disk", "600k") as disk:
        one_line(cli(*TRAIN, "--epochs", "1", "--out", str(disk / "run")), "No space left on device")
        assert not leftovers(disk)


def test_a_resume_that_fills_the_disk_keeps_the_checkpoint(trained, tmp_path):
    size = sum(p.stat().st_size for p in trained.iterdir()) + 300_000
    with tiny_disk(tmp_path / "disk", str(size)) as disk:
        run = disk / "run"
        shutil.copytree(trained, run)
        before = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file() and p.name != ".lock"}
        one_line(cli("train", "--resume", str(run), "--epochs", "3"), "No space left on device")
        assert not leftovers(disk)
        after = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file() and p.name != ".lock"}
        assert after["checkpoint.pt"] == before["checkpoint.pt"] and after["policy.pt"] == before["policy.pt"]
        res = cli("eval", str(run), "--episodes", "1")  # what is there still loads
        assert res.returncode == 0, res.stderr


def test_video_export_and_demos_on_a_full_disk(trained, tmp_path):
    with tiny_disk(tmp_path / "disk", "40k") as disk:
        one_line(cli("eval", str(trained), "--episodes", "2", "--video", str(disk / "v.gif")), "No space left")
        assert not (disk / "v.gif").exists()  # so a rerun elsewhere or later is not blocked by a cut file
        one_line(cli("export", str(trained), "--out", str(disk / "p.pt")), "No space left")
        one_line(cli("demos", "collect", "--task", "FetchReach", "--episodes", "20",
                     env={"MINARI_DATASETS_PATH": str(disk / "minari")}), "MB free, the dataset needs about")
        assert not leftovers(disk) and not (disk / "p.pt").exists()
