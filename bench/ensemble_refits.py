"""Replay an off-policy model-based run's refit sequence on its own replay: how well the ensemble, warm-started
from fit to fit as the agent refits it, predicts the gripper's next position.

    python bench/ensemble_refits.py RUN_DIR [--episodes 2,50,100,200,350,500] [--settings members=5,...]

RUN_DIR is a `testbed train` folder of an agent with a replay and a FetchPush-like task (e.g. mpc_value).
Prints, after each fit on the first N episodes, the mean one-step error of the predicted gripper position on
2,000 random transitions of the whole replay, and the fit's train loss.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from testbed.config import build, split_overrides
from testbed.loop import from_run_dir, load_agent, make_agent
from testbed.runs import load_checkpoint
from world_models.common import episode_transitions
from world_models.ensemble import EnsembleConfig
from world_models.registry import make_model


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("run_dir", type=Path)
    p.add_argument("--episodes", default="2,50,100,200,350,500")
    p.add_argument("--settings", default="members=5,elites=3,max_epochs=25", help="mpc_value's model_settings")
    args = p.parse_args()
    torch.set_num_threads(1)
    run = from_run_dir(args.run_dir)
    agent = make_agent(run)
    load_agent(run, agent, load_checkpoint(args.run_dir / "checkpoint.pt"), str(args.run_dir))
    obs, _, _, act = agent.replay.all_episodes()
    every = episode_transitions(obs, act)
    probe = np.random.default_rng(0).integers(0, len(every.obs), 2000)
    given = split_overrides([p for p in args.settings.split(",") if p], {"model": EnsembleConfig})["model"]
    model = make_model("ensemble", run.task, build(EnsembleConfig, given, "model ensemble"), 0)
    for n in (int(e) for e in args.episodes.split(",")):
        stats = model.fit(episode_transitions(obs[:n], act[:n]))
        mean, _ = model.predict(torch.tensor(every.obs[probe]), torch.tensor(every.action[probe]))
        pred = every.obs[probe] + mean.mean(0).numpy()
        err = np.linalg.norm(pred[:, :3] - every.next_obs[probe, :3], axis=-1).mean()
        print(f"{n} episodes: gripper error {1000 * err:.1f} mm, train loss {stats.train_loss:.2f}", flush=True)


if __name__ == "__main__":
    main()
