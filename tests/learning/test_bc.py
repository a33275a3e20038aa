"""Behaviour cloning on 100 scripted FetchReach demonstrations reaches test success >= 0.9."""

import pytest

from tests.helpers import cli


@pytest.mark.parametrize("head", ["mse", "gaussian"])
def test_bc_on_scripted_reach_demos(tmp_path, monkeypatch, head):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    res = cli("demos", "collect", "--task", "FetchReach", "--episodes", "100")
    assert res.returncode == 0, res.stderr
    out = tmp_path / "bc"
    res = cli("train", "--task", "FetchReach", "--agent", "bc", "--demos", "fetch-reach/scripted-v0",
              "--epochs", "3", "--out", str(out), "passes=5", f"head={head}")
    assert res.returncode == 0, res.stderr
    import csv

    with open(out / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    assert max(float(r["test_success_rate"]) for r in rows) >= 0.9
    assert float(rows[-1]["val_loss"]) < float(rows[0]["bc_loss"])  # it learned: held-out loss below the first epoch
    if head == "mse":  # demos collected without noise keep no other actions: targets=executed would change nothing
        res = cli("train", "--task", "FetchReach", "--agent", "bc", "--demos", "fetch-reach/scripted-v0",
                  "--epochs", "1", "--out", str(tmp_path / "executed"), "targets=executed")
        assert res.returncode == 2 and "nothing to choose" in res.stderr and "Traceback" not in res.stderr, res.stderr
        assert not (tmp_path / "executed").exists()


@pytest.mark.parametrize("args, needle", [
    ([], "needs a dataset"),
    (["--demos", "fetch-reach/none-v0"], "no local dataset"),
])
def test_bc_bad_dataset(tmp_path, monkeypatch, args, needle):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    res = cli("train", "--task", "FetchReach", "--agent", "bc", "--epochs", "1", "--out", str(tmp_path / "r"), *args)
    assert res.returncode == 2 and needle in res.stderr and "Traceback" not in res.stderr, res.stderr
