"""An mpc_value run's checkpoint tested several ways on the same reset seeds: the HER actor alone, the plans
without the critic, the plans, or plans with any settings changed at test time.

    python bench/mpc_value_policies.py RUN_DIR [--checkpoint FILE] [--episodes 20] [--seed 123]
        [--variant "NAME: field=value field=value ..."]...

A variant names the agent's own settings (`testbed agents --settings mpc_value`: shaping, value_weight,
proposals, particles, planner.horizon, ...) and `policy=actor` or `policy=plan`; without --variant the three
named above are tested. Each policy acts deterministically on the same reset seeds (a stream of its own, not
the run's test stream). Prints per policy the success at the final step with its binomial standard error, and
on tasks with an object the share of episodes whose gripper came within 7 cm of it and the mean distance the
object moved.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from agents.mpc_value import MPCValueAgent, MPCValueConfig
from testbed.collect import Collector
from testbed.config import build, part, split_overrides, to_dict
from testbed.errors import UserError
from testbed.loop import from_run_dir, load_agent, make_agent
from testbed.runs import load_checkpoint

DEFAULT_VARIANTS = ("actor alone: policy=actor", "plans, no critic: value_weight=0",
                    "plans with the critic: policy=plan")


def parse_variant(text: str, full: MPCValueConfig) -> tuple[str, MPCValueConfig, bool]:
    """"NAME: field=value ..." -> (NAME, the run's config with those fields changed, whether it plans)."""
    name, colon, spec = text.partition(":")
    if not colon:
        raise UserError(f"--variant {text!r} is not of the form 'NAME: field=value ...'")
    pairs = spec.split()
    policy = [p.split("=", 1)[1] for p in pairs if p.startswith("policy=")]
    if any(p not in ("actor", "plan") for p in policy):
        raise UserError(f"--variant {name!r}: policy must be actor or plan, got {policy[-1]!r}")
    changes = split_overrides([p for p in pairs if not p.startswith("policy=")], {"it": MPCValueConfig})["it"]
    for key in ("planner_settings", "model_settings"):
        if key in changes:
            changes[key] = {**getattr(full, key), **changes[key]}
    cfg = build(MPCValueConfig, {**to_dict(full), "value_ramp": 0, **changes}, f"--variant {name.strip()!r}")
    return name.strip(), cfg, (policy[-1] if policy else "plan") == "plan"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run_dir", type=Path)
    p.add_argument("--checkpoint", type=Path, help="default: RUN_DIR/checkpoint.pt")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seed", type=int, default=123)
    p.add_argument("--variant", action="append", help="'NAME: field=value ...' (repeatable)")
    args = p.parse_args()
    torch.set_num_threads(1)
    run = from_run_dir(args.run_dir)
    agent = make_agent(run)
    if not isinstance(agent, MPCValueAgent):
        raise UserError(f"{args.run_dir} is a run of {run.spec.name}, not mpc_value")
    load_agent(run, agent, load_checkpoint(args.checkpoint or args.run_dir / "checkpoint.pt"), "bench")
    full = agent.cfg
    variants = [parse_variant(v, full) for v in args.variant or DEFAULT_VARIANTS]
    grip, obj = run.task.gripper_slice, run.task.achieved_slice
    print(f"{args.run_dir}: epoch {agent.epoch}, {args.episodes} episodes per policy, reset seeds from {args.seed}")
    for name, cfg, plan in variants:
        agent.cfg, agent.planner_cfg, agent.planners = cfg, part(cfg, "planner_settings"), {False: [], True: []}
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
        rate = float(np.mean(success[:n]))
        extra = (f", gripper within 7 cm of the object in {np.mean(near[:n]):.2f}, object moved "
                 f"{np.mean(moved[:n]) * 100:.1f} cm on average") if grip is not None else ""
        print(f"{name:28s}: success {rate:.2f} +- {np.sqrt(rate * (1 - rate) / n):.2f}{extra}", flush=True)


if __name__ == "__main__":
    main()
