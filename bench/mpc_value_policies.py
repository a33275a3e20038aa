"""An mpc_value run's checkpoint tested three ways: the HER actor alone, the plans without the critic, the plans.

    python bench/mpc_value_policies.py RUN_DIR [--episodes 20] [--seed 123]

Each policy acts deterministically on the same reset seeds (a stream of its own, not the run's test
stream). Prints per policy the success at the final step, and on tasks with an object the share of
episodes whose gripper came within 7 cm of it and the mean distance the object moved.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import numpy as np
import torch

from agents.mpc_value import MPCValueAgent
from testbed.collect import Collector
from testbed.errors import UserError
from testbed.loop import from_run_dir, load_agent, make_agent
from testbed.runs import load_checkpoint


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run_dir", type=Path)
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seed", type=int, default=123)
    args = p.parse_args()
    torch.set_num_threads(1)
    run = from_run_dir(args.run_dir)
    agent = make_agent(run)
    if not isinstance(agent, MPCValueAgent):
        raise UserError(f"{args.run_dir} is a run of {run.spec.name}, not mpc_value")
    load_agent(run, agent, load_checkpoint(args.run_dir / "checkpoint.pt"), "bench")
    full = agent.cfg
    grip, obj = run.task.gripper_slice, run.task.achieved_slice
    print(f"{args.run_dir}: epoch {agent.epoch}, {args.episodes} episodes per policy, reset seeds from {args.seed}")
    for name, plan, weight in (("actor alone", False, full.value_weight), ("plans, no critic", True, 0.0),
                               ("plans with the critic", True, full.value_weight)):
        agent.cfg = dataclasses.replace(full, value_weight=weight, value_ramp=0)
        collector = Collector(run.task, n_envs=2, n_workers=0, seed=args.seed)
        rng = np.random.default_rng(args.seed)
        success, near, moved = [], [], []
        while len(success) < args.episodes:
            seeds = rng.integers(0, 2**31 - 1, size=2)
            ep = collector.rollout(lambda o, plan=plan: agent.act_with(o, False, plan), stream="test", seeds=seeds)
            success += ep.success[:, -1].tolist()
            if grip is not None:
                d = np.linalg.norm(ep.obs[:, :, slice(*grip)] - ep.obs[:, :, slice(*obj)], axis=-1)
                near += (d.min(1) < 0.07).tolist()
                moved += np.linalg.norm(ep.obs[:, -1, slice(*obj)] - ep.obs[:, 0, slice(*obj)], axis=-1).tolist()
        n = args.episodes
        extra = (f", gripper within 7 cm of the object in {np.mean(near[:n]):.2f}, object moved "
                 f"{np.mean(moved[:n]) * 100:.1f} cm on average") if grip is not None else ""
        print(f"{name:22s}: success {np.mean(success[:n]):.2f}{extra}", flush=True)


if __name__ == "__main__":
    main()
