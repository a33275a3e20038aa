"""Clips of what was scored: eval --video and video_every replay the test episodes from their reset seeds and
actions; best.pt beside policy.pt; TensorBoard tags grouped, with hparams and the clips."""

import json

import numpy as np

from testbed.collect import Collector
from testbed.tasks import get_task
from testbed.video import replay, scored
from tests.helpers import cli


def test_a_replay_is_the_episode_that_was_scored():
    """Random (stochastic) actions on FetchPush: the replay from seeds and actions ends as the episode did."""
    task = get_task("FetchPush")
    rng = np.random.default_rng(0)
    with Collector(task, n_envs=2, n_workers=0, seed=3) as c:
        batches = [c.rollout(lambda o: rng.uniform(-1, 1, (2, task.act_dim)), stream="test") for _ in range(2)]
    chosen = scored(batches, 3)
    frames, success = replay(task, chosen)
    assert frames.shape[0] == 3 * (task.horizon + 1) and frames.dtype == np.uint8 and frames.std() > 0
    assert success == [float(ep.success[i, -1]) for ep, i in chosen]
    moved = [float(np.linalg.norm(ep.achieved[i, -1] - ep.achieved[i, 0])) for ep, i in chosen]
    assert max(moved) > 0  # random pushes move the block somewhere: the replay has something to match


def test_video_every_best_checkpoint_and_grouped_tensorboard(tmp_path):
    out = tmp_path / "run"
    res = cli("train", "--task", "FetchReach", "--agent", "ddpg_her", "--epochs", "2", "--out", str(out),
              "n_cycles=2", "n_batches=5", "n_test=2", "video_every=2", "tensorboard=true")
    assert res.returncode == 0, res.stderr
    clips = sorted((out / "videos").glob("*.gif"))
    assert [c.name for c in clips] == ["steps_000000400.gif"] and clips[0].stat().st_size > 1000
    about = json.loads(clips[0].with_suffix(".json").read_text())
    assert about["env_steps"] == 400 and len(about["reset_seeds"]) == 2
    assert about["success"] == about["replayed_success"]
    assert (out / "best.pt").exists() and (out / "policy.pt").exists()
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(out / "tb"), size_guidance={"images": 0, "scalars": 0}).Reload()
    tags = events.Tags()
    assert {"test/success_rate", "test/return", "train/success_rate", "time/wall_s"} <= set(tags["scalars"])
    assert any(t.startswith("loss/") for t in tags["scalars"]) and tags["images"] == ["test/episodes"]
    assert [e.step for e in events.Scalars("test/success_rate")] == [200, 400]
    res = cli("train", "--task", "FetchReach", "--agent", "ddpg_her", "--epochs", "1", "--out", str(tmp_path / "x"),
              "video_every=-1")
    assert res.returncode == 2 and "video_every" in res.stderr and not (tmp_path / "x").exists()
