"""FetchPush sparse: mpc_ensemble (PETS) vs ddpg_her test success at equal env steps, same seed.

Usage: python bench/push_mpc_vs_ddpg_her.py [--steps 2000] [--seed 0] [--n-test 10]
Prints both curves against env steps and the steps each needs to its best success.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

OUT = Path(__file__).resolve().parent / "out" / "push_mpc"


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--n-test", type=int, default=10)
    args = p.parse_args()

    from testbed.train import resolve, train
    from testbed.types import Budget

    runs = {"mpc_ensemble": [f"n_test={args.n_test}"], "ddpg_her": [f"n_test={args.n_test}", "n_cycles=10"]}
    for agent, overrides in runs.items():
        run = resolve("FetchPush", agent, args.seed, overrides, Budget(env_steps=args.steps),
                      OUT / f"{agent}_s{args.seed}_{int(time.time())}")
        for row in train(run):
            print(f"{agent:12s} steps {row['env_steps']:6d} wall {row['wall_s']:6.0f}s "
                  f"test {row['test_success_rate']:.2f}", flush=True)


if __name__ == "__main__":
    main()
