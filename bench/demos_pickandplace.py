"""FetchPickAndPlace (sparse): her_bc and ddpgfd with 100 scripted demos vs ddpg_her alone, same seeds.

Prints one row per epoch and agent, then env steps to test success 0.9 (or "not reached") per agent.
Usage: python bench/demos_pickandplace.py [--steps 50000] [--demos 100] [--seed 0] [--agents her_bc,ddpgfd,ddpg_her]
Writes runs under bench/out/pnp_demos/; the demo dataset goes to a private MINARI_DATASETS_PATH there.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

OUT = Path(__file__).resolve().parent / "out" / "pnp_demos"


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--steps", type=int, default=50_000)
    p.add_argument("--demos", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--agents", default="her_bc,ddpgfd,ddpg_her")
    p.add_argument("--cycles", type=int, default=10, help="n_cycles per epoch (10: 1,000 env steps an epoch)")
    args = p.parse_args()
    os.environ["MINARI_DATASETS_PATH"] = str(OUT / "minari")
    dataset = f"fetch-pick-and-place/scripted{args.demos}-v0"

    from demos.dataset import local_ids
    from testbed.loop import resolve, train
    from testbed.types import Budget

    if dataset not in local_ids():
        subprocess.run([sys.executable, "-m", "testbed.cli", "demos", "collect", "--task", "FetchPickAndPlace",
                        "--episodes", str(args.demos), "--id", dataset], check=True)
    first: dict[str, int | None] = {}
    for agent in args.agents.split(","):
        overrides = [f"n_cycles={args.cycles}"] + ([f"demos={dataset}"] if agent != "ddpg_her" else [])
        run_dir = OUT / f"{agent}_s{args.seed}_{int(time.time())}"
        run = resolve("FetchPickAndPlace", agent, args.seed, overrides, Budget(env_steps=args.steps), run_dir)
        first[agent] = None
        for row in train(run):
            print(f"{agent:9s} epoch {row['epoch']:3d} steps {row['env_steps']:6d} wall {row['wall_s']:7.0f}s "
                  f"test {row['test_success_rate']:.2f} train {row['train_success_rate']:.2f}", flush=True)
            if first[agent] is None and row["test_success_rate"] >= 0.9:
                first[agent] = int(row["env_steps"])
    for agent, steps in first.items():
        reached = steps if steps is not None else f"not reached in {args.steps}"
        print(f"{agent}: env steps to test success 0.9: {reached}")


if __name__ == "__main__":
    main()
