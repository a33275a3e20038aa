"""Checkpoints store ndarrays as raw tensor storage and give them back as the same ndarrays."""

import zipfile

import numpy as np
import torch

from testbed.runs import load_checkpoint, save_checkpoint


def test_a_checkpoint_gives_back_every_array_as_it_was(tmp_path):
    rng = np.random.default_rng(0)
    state = {"agent": {"replay": {"workers": [{"obs": rng.normal(size=(50, 3)).astype(np.float32),
                                              "mask": rng.random(7) < 0.5, "n_episodes": 4}]},
                       "rng": rng.bit_generator.state, "steps": np.int64(9), "ids": np.array(["a", "b"]),
                       "pair": (np.arange(3), [np.zeros(2, np.uint8)]), "w": torch.ones(2)},
             "strided": np.arange(12.0).reshape(3, 4)[:, ::2], "frozen": np.frombuffer(b"\x01\x02", np.uint8)}
    save_checkpoint(tmp_path, state)
    back = load_checkpoint(tmp_path)
    w, w0 = back["agent"]["replay"]["workers"][0], state["agent"]["replay"]["workers"][0]
    assert type(w["obs"]) is np.ndarray and w["obs"].dtype == np.float32 and np.array_equal(w["obs"], w0["obs"])
    assert w["mask"].dtype == bool and np.array_equal(w["mask"], w0["mask"])
    assert w["n_episodes"] == 4 and back["agent"]["steps"] == 9 and list(back["agent"]["ids"]) == ["a", "b"]
    assert back["agent"]["rng"] == rng.bit_generator.state
    assert isinstance(back["agent"]["pair"], tuple) and np.array_equal(back["agent"]["pair"][0], np.arange(3))
    assert back["agent"]["pair"][1][0].dtype == np.uint8 and torch.equal(back["agent"]["w"], torch.ones(2))
    assert np.array_equal(back["strided"], state["strided"]) and np.array_equal(back["frozen"], [1, 2])


def test_a_checkpoint_written_with_plain_ndarrays_still_loads(tmp_path):
    legacy = {"agent": {"obs": np.arange(6, dtype=np.float32)}}
    torch.save(legacy, tmp_path / "checkpoint.pt")
    assert np.array_equal(load_checkpoint(tmp_path)["agent"]["obs"], legacy["agent"]["obs"])


def test_a_replay_is_stored_as_raw_bytes_not_pickled(tmp_path):
    """torch.save pickles an ndarray ~30x slower than a tensor of the same bytes (bench/RESULTS.md, chapter
    4): the checkpoint holds the array as one tensor storage, its bytes as they are."""
    obs = np.random.default_rng(0).random((1000, 25), dtype=np.float32)
    save_checkpoint(tmp_path, {"agent": {"obs": obs}})
    with zipfile.ZipFile(tmp_path / "checkpoint.pt") as z:
        storages = [i for i in z.infolist() if "/data/" in i.filename]
        assert [i.file_size for i in storages] == [obs.nbytes]
        assert z.read(storages[0]) == obs.tobytes()
