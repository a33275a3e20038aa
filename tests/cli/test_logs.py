"""A run written to a file or a pipe can be followed: one plain line per test with progress, rate and ETA."""

import re

from tests.helpers import cli


def test_piped_train_prints_a_line_per_test_with_an_eta(tmp_path):
    res = cli("train", "--task", "FetchReach", "--agent", "ddpg_her", "--steps", "600", "--eval-every", "400",
              "--out", str(tmp_path / "r"), "n_cycles=2", "n_test=2")
    assert res.returncode == 0, res.stderr
    lines = [ln for ln in res.stdout.splitlines() if ln.startswith("epoch ")]
    # 200-step epochs tested at 400 (the first multiple of 400) and at the budget's end, 600
    assert [re.search(r"env steps ([\d,]+)/600", ln).group(1) for ln in lines] == ["400", "600"], res.stdout
    assert all(re.search(r"test success \d\.\d\d  \d+ steps/s  ETA ", ln) for ln in lines), res.stdout
    assert "\x1b[" not in res.stdout  # no terminal control codes in a log file


def test_an_epoch_past_the_budget_says_so_not_1000_of_100(tmp_path):
    res = cli("train", "--task", "FetchReach", "--agent", "ddpg_her", "--steps", "100", "--out", str(tmp_path / "r"),
              "n_batches=2", "n_test=1")
    assert res.returncode == 0, res.stderr
    assert "env steps 1,000 (budget 100: this epoch ends it)" in res.stdout and "/100 " not in res.stdout, res.stdout
