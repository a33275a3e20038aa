"""A resume that trains with other settings says so in config.json, and the report counts CPU by it."""

from experiments.results import counts_all_cpu
from testbed import runs
from testbed.loop import resolve, train
from testbed.types import Budget


def _run(tmp_path, workers, epochs):
    return resolve("FetchReach", "ddpg_her", 0, ["n_cycles=1", "n_batches=2", "n_test=1", f"n_workers={workers}"],
                   Budget(epochs=epochs), tmp_path / "run")


def test_a_resume_with_other_workers_is_recorded_once_and_the_cpu_counts_every_process(tmp_path):
    train(_run(tmp_path, 1, 1))
    config = runs.read_config(tmp_path / "run")
    assert config["cpu_s_counts_workers"] and "resumes" not in config and counts_all_cpu(config)
    train(_run(tmp_path, 1, 2), resume=True)  # the same settings: nothing to record
    assert "resumes" not in runs.read_config(tmp_path / "run")
    train(_run(tmp_path, 0, 3), resume=True)
    train(_run(tmp_path, 0, 4), resume=True)  # already in-process: no second entry
    config = runs.read_config(tmp_path / "run")
    assert config["train"]["n_workers"] == 1  # what it started with
    assert [(r["env_steps"], r["changed"]) for r in config["resumes"]] == [(200, {"n_workers": [1, 0]})]
    assert [int(r["epoch"]) for r in runs.read_metrics(tmp_path / "run")] == [1, 2, 3, 4]
    # a run setting the testbed gained after the run began is not a change of the run's settings
    config = runs.read_config(tmp_path / "run")
    del config["train"]["video_every"]
    runs.update_config(tmp_path / "run", train=config["train"])
    train(_run(tmp_path, 0, 5), resume=True)
    assert len(runs.read_config(tmp_path / "run")["resumes"]) == 1


def test_older_runs_count_their_cpu_only_if_in_process_throughout():
    from experiments.results import _cpus

    assert _cpus({"train": {"n_workers": 0, "torch_threads": 1},
                  "resumes": [{"changed": {"n_workers": [0, 2]}}]}) == 3  # the stretch with workers
    started = {"train": {"n_workers": 1}}
    assert not counts_all_cpu(started)
    assert not counts_all_cpu({**started, "resumes": [{"changed": {"n_workers": [1, 0]}}]})
    assert counts_all_cpu({"train": {"n_workers": 0}})
    assert not counts_all_cpu({"train": {"n_workers": 0}, "resumes": [{"changed": {"n_workers": [0, 2]}}]})


def test_the_metrics_cpu_counts_the_env_workers(tmp_path):
    """With every env in two worker processes, the run's cpu_s is more than the CPU this process spent on the
    whole call: the workers' stepping is in it (the main process's own timer alone could not exceed it). It
    holds while the workers' CPU within the run outweighs what this process spends outside the run's timer
    (building the agent, spawning, the last save): here ~2x."""
    import time

    run = resolve("FetchPush", "ppo", 0, ["n_workers=2", "n_envs=2", "torch_threads=1", "n_cycles=2"],
                  Budget(env_steps=2000),
                  tmp_path / "run")
    before = time.process_time()
    rows = train(run)
    assert rows[-1]["cpu_s"] > time.process_time() - before
