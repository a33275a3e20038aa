"""`testbed compare` end to end on the smoke preset: report, plot, results; a rerun resumes."""

import csv
import json

from tests.helpers import cli


def test_compare_smoke_writes_report_and_resumes(tmp_path):
    out = tmp_path / "report"
    res = cli("compare", "--preset", "smoke", "--out", str(out), timeout=600)
    assert res.returncode == 0, res.stderr
    counts = [line.split()[1:4:2] for line in res.stdout.splitlines() if line.startswith("cells:")]
    assert counts[-1][0] == "2/2" and all(int(running) <= 2 for _, running in counts), res.stdout  # 2 jobs
    md = (out / "report.md").read_text()
    assert "| FetchReach | ddpg_her | model-free |" in md and "| FetchReach | ppo |" in md and "env steps to 0.9" in md
    assert (out / "success.png").stat().st_size > 5000
    with open(out / "results.csv") as f:
        rows = list(csv.DictReader(f))
    assert {r["agent"] for r in rows} == {"ddpg_her", "ppo"} and {r["finished"] for r in rows} == {"True"}
    before = (out / "runs" / "FetchReach__ddpg_her__0" / "metrics.csv").read_text()
    res = cli("compare", "--preset", "smoke", "--out", str(out), timeout=600)
    assert res.returncode == 0, res.stderr
    assert (out / "runs" / "FetchReach__ddpg_her__0" / "metrics.csv").read_text() == before
    for ckpt in out.glob("runs/*/checkpoint.pt"):  # as on a fresh clone of committed cells: done without them
        ckpt.unlink()
    res = cli("compare", "--preset", "smoke", "--out", str(out), timeout=600)
    assert res.returncode == 0, res.stderr
    assert (out / "runs" / "FetchReach__ddpg_her__0" / "metrics.csv").read_text() == before
    # a lost machine: an unfinished cell came back with its epochs but without its checkpoint; it starts again
    # (and ends as it would have: the same metrics), where `train --resume` would refuse to lose the epochs
    cell = out / "runs" / "FetchReach__ddpg_her__0"
    config = json.loads((cell / "config.json").read_text())
    (cell / "config.json").write_text(json.dumps({**config, "finished": False}))
    (cell / "metrics.csv").write_text("\n".join(before.splitlines()[:2]) + "\n")
    res = cli("compare", "--preset", "smoke", "--out", str(out), timeout=600)
    assert res.returncode == 0, res.stderr
    assert "FetchReach/ddpg_her/seed 0 starts again: its folder holds 1 epoch but no checkpoint" in res.stdout
    timed = ("wall_s", "cpu_s")
    rows = [{k: v for k, v in r.items() if k not in timed} for r in csv.DictReader((cell / "metrics.csv").open())]
    assert rows == [{k: v for k, v in r.items() if k not in timed} for r in csv.DictReader(before.splitlines())]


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
    grid.write_text('tasks = ["FetchReach"]\nagents = ["ddpg_her"]\nseeds = [0, 1, 2]\nsteps = 4000\n')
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
    bad.write_text('tasks = ["FetchReach"]\nagents = ["ddpg_her"]\nsteps = 1\ncolour = "red"\n')
    _assert_clean_error(cli("compare", "--grid", str(bad)), "unknown field(s) colour")
    bad.write_text('tasks = ["FetchReach"]\nagents = ["ddpg_her"]\n')
    _assert_clean_error(cli("compare", "--grid", str(bad)), "give a budget")
    _assert_clean_error(cli("compare", "--tasks", "FetchReach", "--agents", "ddpg_her", "--seeds", "3-1"), "backwards")
    _assert_clean_error(cli("compare", "--tasks", "FetchReach", "--agents", "dqn", "--dry-run"), "unknown agent")
    _assert_clean_error(cli("compare", "--grid", str(tmp_path / "missing.toml")), "cannot read")
    (tmp_path / "file").write_text("x")
    _assert_clean_error(cli("compare", "--preset", "smoke", "--out", str(tmp_path / "file")), "is a file")


def test_rows_with_sets_aids_and_pretraining_run_under_one_protocol(tmp_path):
    """bc, bc then ddpg_her, and ddpg_her@baselines in one grid: every RL row tests at the same env steps with
    the same episodes; the fine-tuned row starts from its own bc run; `testbed report` rewrites the same report."""
    grid = tmp_path / "rows.toml"
    grid.write_text('tasks = ["FetchReach"]\n'
                    'agents = ["bc", "bc>ddpg_her+n_cycles=2", "ddpg_her@baselines+n_cycles=2"]\n'
                    'seeds = [0]\nsteps = 400\nn_test = 2\ndemo_episodes = 10\norder = "listed"\n')
    out = tmp_path / "report"
    res = cli("compare", "--grid", str(grid), "--out", str(out), timeout=600)
    assert res.returncode == 0, res.stderr
    runs_dir = out / "runs"
    tuned, plain = runs_dir / "FetchReach__bc_then_ddpg_her_with_n_cycles=2__0", \
        runs_dir / "FetchReach__ddpg_her@baselines_with_n_cycles=2__0"
    pre = runs_dir / "FetchReach__bc_then_ddpg_her_with_n_cycles=2__0__pretrain"
    configs = {p: json.loads((p / "config.json").read_text()) for p in (tuned, plain, pre)}
    assert configs[tuned]["init_from"] == str(pre) and configs[pre]["agent"] == "bc"
    assert all(c["finished"] and c["train"]["n_test"] == 2 for c in configs.values())
    steps = [[r["env_steps"] for r in csv.DictReader(open(p / "metrics.csv"))] for p in (tuned, plain)]
    assert steps[0] == steps[1] == ["200", "400"]  # the same test points: the lcm of the rows' 200-step epochs
    md = (out / "report.md").read_text()
    assert "| FetchReach | bc>ddpg_her+n_cycles=2 | rl+demos |" in md and "after bc pretraining" in md
    assert ("| ddpg_her@baselines+n_cycles=2 | ddpg_her | baselines | init=xavier, n_cycles=2, n_test=2, "
            "norm_goals=her, same_params=True |") in md
    before = {f: (out / f).read_bytes() for f in ("report.md", "results.csv")}
    res = cli("report", str(out))
    assert res.returncode == 0, res.stderr
    assert {f: (out / f).read_bytes() for f in before} == before
    from tests.cli.test_bad_input import _assert_clean_error

    _assert_clean_error(cli("report", str(tmp_path)), "is not a compare report")
    _assert_clean_error(cli("compare", "--tasks", "FetchReach", "--agents", "ddpg_her@fast", "--steps", "100",
                            "--dry-run"), "has no settings set 'fast'")
    _assert_clean_error(cli("compare", "--tasks", "FetchReach", "--agents", "ddpg_her", "--epochs", "3"),
                        "give --steps N instead of --epochs")


def test_a_second_driver_on_one_folder_gets_one_line(tmp_path):
    import signal
    import time

    from tests.helpers import popen

    out = tmp_path / "report"
    first = popen("compare", "--preset", "smoke", "--out", str(out))
    deadline = time.time() + 120
    while not (out / "runs").exists() and time.time() < deadline:  # the first driver's cells have started
        time.sleep(0.2)
    res = cli("compare", "--preset", "smoke", "--out", str(out))
    first.send_signal(signal.SIGTERM)
    _, err = first.communicate(timeout=60)
    assert res.returncode == 2 and "is being written by another process" in res.stderr, res.stderr
    assert first.returncode == 130 and "rerun the same `testbed compare`" in err, err
