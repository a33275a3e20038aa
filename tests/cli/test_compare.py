"""`testbed compare` end to end on the smoke preset: report, plot, results; a rerun resumes."""

import csv

from tests.helpers import cli


def test_compare_smoke_writes_report_and_resumes(tmp_path):
    out = tmp_path / "report"
    res = cli("compare", "--preset", "smoke", "--out", str(out), timeout=600)
    assert res.returncode == 0, res.stderr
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
