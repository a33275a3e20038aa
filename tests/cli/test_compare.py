"""`testbed compare` end to end on the smoke preset: report, plot, results; a rerun resumes."""

import csv

from tests.helpers import cli


def test_compare_smoke_writes_report_and_resumes(tmp_path):
    out = tmp_path / "report"
    res = cli("compare", "--preset", "smoke", "--out", str(out), timeout=600)
    assert res.returncode == 0, res.stderr
    counts = [line.split()[1:4:2] for line in res.stdout.splitlines() if line.startswith("cells:")]
    assert counts[-1][0] == "2/2" and all(int(running) <= 2 for _, running in counts), res.stdout  # 2 jobs
    md = (out / "report.md").read_text()
    assert "| ddpg_her |" in md and "| ppo |" in md and "steps to 0.9" in md
    assert (out / "success.png").stat().st_size > 5000
    with open(out / "results.csv") as f:
        rows = list(csv.DictReader(f))
    assert {r["agent"] for r in rows} == {"ddpg_her", "ppo"}
    before = (out / "runs" / "FetchReach__ddpg_her__0" / "metrics.csv").read_text()
    res = cli("compare", "--preset", "smoke", "--out", str(out), timeout=600)
    assert res.returncode == 0, res.stderr
    assert (out / "runs" / "FetchReach__ddpg_her__0" / "metrics.csv").read_text() == before


def test_compare_refuses_a_folder_of_another_kind(tmp_path):
    (tmp_path / "notes.txt").write_text("mine")
    res = cli("compare", "--preset", "smoke", "--out", str(tmp_path))
    assert res.returncode == 2 and "not a compare report" in res.stderr
    assert (tmp_path / "notes.txt").read_text() == "mine"


def test_command_line_and_file_grids_dry_run(tmp_path):
    res = cli("compare", "--tasks", "FetchPush,FetchPickAndPlace", "--agents", "ddpg_her,her_bc", "--seeds", "0-4",
              "--steps", "300000", "n_test=20", "--dry-run", "--out", str(tmp_path / "r"))
    assert res.returncode == 0, res.stderr
    assert "20 cells" in res.stdout and "CPU-hours" in res.stdout and not (tmp_path / "r").exists()
    grid = tmp_path / "mine.toml"
    grid.write_text('tasks = ["FetchReach"]\nagents = ["ddpg_her"]\nseeds = [0, 1, 2]\nepochs = 4\n')
    res = cli("compare", "--grid", str(grid), "--dry-run")
    assert res.returncode == 0 and "3 cells" in res.stdout, res.stderr
    listed = cli("compare", "--list").stdout
    assert all(name in listed for name in ("families:", "families-manipulation:", "thesis:", "smoke:"))


def test_thesis_dry_run_estimates_cpu_hours():
    res = cli("compare", "--preset", "thesis", "--dry-run")
    assert res.returncode == 0, res.stderr
    assert "108 cells" in res.stdout  # 12 tasks x 3 agents x 3 seeds


def test_bad_grids_get_one_line(tmp_path):
    from tests.cli.test_bad_input import _assert_clean_error

    bad = tmp_path / "bad.toml"
    bad.write_text("tasks = [FetchReach\n")
    _assert_clean_error(cli("compare", "--grid", str(bad)), "not valid TOML")
    bad.write_text('tasks = ["FetchReach"]\nagents = ["ddpg_her"]\nepochs = 1\ncolour = "red"\n')
    _assert_clean_error(cli("compare", "--grid", str(bad)), "unknown field(s) colour")
    bad.write_text('tasks = ["FetchReach"]\nagents = ["ddpg_her"]\n')
    _assert_clean_error(cli("compare", "--grid", str(bad)), "give a budget")
    _assert_clean_error(cli("compare", "--tasks", "FetchReach", "--agents", "ddpg_her", "--seeds", "3-1"), "backwards")
    _assert_clean_error(cli("compare", "--tasks", "FetchReach", "--agents", "dqn", "--dry-run"), "unknown agent")
    _assert_clean_error(cli("compare", "--grid", str(tmp_path / "missing.toml")), "cannot read")
    (tmp_path / "file").write_text("x")
    _assert_clean_error(cli("compare", "--preset", "smoke", "--out", str(tmp_path / "file")), "is a file")
