"""Demonstration datasets end to end: collect with the CLI, load with minari, replay exactly, bad input."""

import os
import subprocess
import sys

import minari
import numpy as np
import pytest

from demos import dataset as ds
from testbed.errors import UserError
from testbed.tasks import get_task
from tests.helpers import cli


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    path = tmp_path_factory.mktemp("minari")
    mp = pytest.MonkeyPatch()
    mp.setenv("MINARI_DATASETS_PATH", str(path))
    res = cli("demos", "collect", "--task", "FetchPickAndPlace", "--episodes", "6", "--noise", "0.05")
    assert res.returncode == 0, res.stderr
    yield path
    mp.undo()


def test_collected_dataset_is_a_real_minari_dataset(store):
    assert "fetch-pick-and-place/scripted-v0" in minari.list_local_datasets()
    data = minari.load_dataset("fetch-pick-and-place/scripted-v0")
    assert data.total_episodes == 6 and data.total_steps == 300
    ep = next(data.iterate_episodes())
    assert set(ep.observations) == {"observation", "achieved_goal", "desired_goal"}
    assert ep.infos["state"].shape[0] == 51
    assert data.storage.metadata["testbed_task"] == "FetchPickAndPlace"
    episodes = ds.to_episodes(data, get_task("FetchPickAndPlace"))
    assert episodes.obs.shape == (6, 51, 25) and (episodes.seeds >= 0).all()


def test_noisy_demos_keep_the_experts_own_actions_and_bc_clones_them(store):
    from agents.bc import BCAgent, BCConfig
    from demos.experts import scripted_expert

    task = get_task("FetchPickAndPlace")
    eps = ds.to_episodes(minari.load_dataset("fetch-pick-and-place/scripted-v0"), task)
    assert eps.labels is not None and eps.labels.shape == eps.actions.shape == (6, 50, 4)
    expert = scripted_expert("FetchPickAndPlace")
    for b in range(6):  # the labels are what the (stateless) expert does in the states the noisy actions led to
        clean = np.clip(expert({"observation": eps.obs[b, :-1], "achieved_goal": eps.achieved[b, :-1],
                                "desired_goal": eps.desired[b]}), -1, 1)
        np.testing.assert_allclose(eps.labels[b], clean, atol=1e-5)
    executed_noise = (eps.actions - eps.labels)[np.abs(eps.labels) < 0.9]  # away from the clip at +-1
    assert 0.03 < executed_noise.std() < 0.07  # --noise 0.05 was executed, not stored in the labels
    for targets, want in (("expert", eps.labels), ("executed", eps.actions)):
        agent = BCAgent(task, BCConfig(demos="fetch-pick-and-place/scripted-v0", targets=targets, val_frac=0.5))
        cloned = np.concatenate([agent.data[1].numpy(), agent.data[3].numpy()])
        assert sorted(map(tuple, cloned.round(5))) == sorted(map(tuple, want.reshape(-1, 4).round(5)))
    shown = cli("demos", "show", "fetch-pick-and-place/scripted-v0").stdout
    assert "action noise 0.05" in shown and "the expert's own actions kept" in shown, shown


def test_verify_replays_exactly_and_catches_tampering(store):
    res = cli("demos", "verify", "fetch-pick-and-place/scripted-v0")
    assert res.returncode == 0 and "6/6 episodes replay exactly" in res.stdout, res.stdout + res.stderr
    data = minari.load_dataset("fetch-pick-and-place/scripted-v0")
    good, total, failing = ds.verify(data, get_task("FetchPickAndPlace"))
    assert good == total == 6
    # a dataset claiming another reset seed does not replay (written by another process: this one
    # holds minari's read handle)
    path = next((store / "fetch-pick-and-place").rglob("main_data.hdf5"))
    code = f"import h5py; f = h5py.File({str(path)!r}, 'r+'); f['episode_0'].attrs['seed'] = 12345; f.close()"
    env = {**os.environ, "HDF5_USE_FILE_LOCKING": "FALSE"}
    assert subprocess.run([sys.executable, "-c", code], env=env).returncode == 0
    res = cli("demos", "verify", "fetch-pick-and-place/scripted-v0")
    assert res.returncode == 1 and "5/6 episodes replay exactly; not: episode 0" in res.stdout, res.stdout + res.stderr


def test_bad_dataset_input(store):
    res = cli("demos", "collect", "--task", "FetchPickAndPlace", "--episodes", "2",
              "--id", "fetch-pick-and-place/scripted-v0")
    assert res.returncode == 2 and "never overwritten" in res.stderr and "scripted-v1" in res.stderr
    res = cli("demos", "show", "fetch-push/none-v0")
    assert res.returncode == 2 and "no local dataset" in res.stderr
    with pytest.raises(UserError, match="is for FetchPickAndPlace-v4, not FetchPush-v4"):
        ds.to_episodes(minari.load_dataset("fetch-pick-and-place/scripted-v0"), get_task("FetchPush"))
    res = cli("demos", "collect", "--task", "HandManipulateEgg", "--episodes", "2")
    assert res.returncode == 2 and "no scripted expert" in res.stderr


def test_corrupt_dataset_is_one_clear_line(store, tmp_path):
    res = cli("demos", "collect", "--task", "FetchReach", "--episodes", "2", "--id", "fetch-reach/broken-v0")
    assert res.returncode == 0, res.stderr
    path = next((store / "fetch-reach").rglob("main_data.hdf5"))
    path.write_bytes(b"garbage" * 100)
    res = cli("demos", "show", "fetch-reach/broken-v0")
    assert res.returncode == 2 and "corrupt" in res.stderr and "Traceback" not in res.stderr


def test_a_dataset_with_an_empty_metadata_file_is_named_by_check(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "store"))
    res = cli("demos", "collect", "--task", "FetchReach", "--episodes", "2", "--id", "fetch-reach/empty-v0")
    assert res.returncode == 0, res.stderr
    assert cli("demos", "check").returncode == 0
    next((tmp_path / "store").rglob("metadata.json")).write_bytes(b"")
    res = cli("demos", "check")
    assert res.returncode == 1 and "unreadable: fetch-reach/empty-v0" in res.stdout, res.stdout + res.stderr
    assert "1 dataset in" in res.stdout and "1 problem" in res.stdout
    for name in ("holed-v0", "whole-v0"):  # a deleted episode group is named; check goes on to the next dataset
        assert cli("demos", "collect", "--task", "FetchReach", "--episodes", "3", "--id", f"fetch-reach/{name}"
                   ).returncode == 0
    code = (f"import h5py; f = h5py.File({str(next((tmp_path / 'store').glob('fetch-reach/holed-v0/data/*.hdf5')))!r}"
            ", 'a'); del f['episode_1']; f.close()")
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0
    res = cli("demos", "check")
    assert res.returncode == 1 and "Traceback" not in res.stderr, res.stderr
    assert "'fetch-reach/holed-v0' is corrupt: episode 1 cannot be read" in res.stdout, res.stdout
    assert "ok: fetch-reach/whole-v0 (3 episodes" in res.stdout and "3 datasets" in res.stdout, res.stdout


def test_the_plain_minari_recipe_replays_every_push_demo(tmp_path, monkeypatch):
    """What a Minari user writes: recover_environment() once, then per episode reset(seed=its seed) and the
    stored actions as they are (float32): all 40 FetchPush demos replay to 1e-5 (recorded in float64, 38 did);
    with the solver's warm start cleared after the reset too (the README's extra line), bit for bit."""
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    res = cli("demos", "collect", "--task", "FetchPush", "--episodes", "40")
    assert res.returncode == 0, res.stderr
    data = minari.load_dataset("fetch-push/scripted-v0")
    env = data.recover_environment()
    seeds = [int(m["seed"]) for m in data.storage.get_episode_metadata(range(data.total_episodes))]
    for clear, atol in ((False, 1e-5), (True, 0.0)):
        exact = 0
        for seed, ep in zip(seeds, data.iterate_episodes()):
            obs, _ = env.reset(seed=seed)
            if clear:
                env.unwrapped.data.qacc_warmstart[:] = 0.0
            first = obs["observation"].astype(np.float32)
            ok = np.allclose(first, ep.observations["observation"][0], rtol=0, atol=atol)
            for t, a in enumerate(ep.actions):
                obs, *_ = env.step(a)
                ok = ok and np.allclose(obs["observation"].astype(np.float32), ep.observations["observation"][t + 1],
                                        rtol=0, atol=atol)
            exact += ok
        assert exact == data.total_episodes == 40, (clear, exact)
