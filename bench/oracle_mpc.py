"""mpc_oracle (CEM on the MuJoCo simulator itself) test success on FetchPush and FetchPickAndPlace.

The oracle learns nothing, so one epoch of one rollout suffices; the figure is the test success over
--episodes test episodes. Usage: python bench/oracle_mpc.py [--tasks FetchPush,FetchPickAndPlace]
[--episodes 10] [--population 64] [--horizon 10] [--iterations 3]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

OUT = Path(__file__).resolve().parent / "out" / "oracle"


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--tasks", default="FetchPush,FetchPickAndPlace")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--population", type=int, default=64)
    p.add_argument("--horizon", type=int, default=10)
    p.add_argument("--iterations", type=int, default=3)
    args = p.parse_args()

    from testbed.train import resolve, train
    from testbed.types import Budget

    for task in args.tasks.split(","):
        overrides = [f"population={args.population}", f"horizon={args.horizon}", f"iterations={args.iterations}",
                     "rollouts_per_epoch=1", f"n_test={args.episodes}", "n_envs=2", "n_workers=0",
                     "planner_settings=elites=8"]
        run = resolve(task, "mpc_oracle", 0, overrides, Budget(epochs=1), OUT / f"{task}_{int(time.time())}")
        t0 = time.perf_counter()
        row = train(run)[-1]
        print(f"{task}: mpc_oracle test success {row['test_success_rate']:.2f} over {args.episodes} episodes "
              f"(population {args.population}, horizon {args.horizon}, {args.iterations} iterations), "
              f"{time.perf_counter() - t0:.0f} s", flush=True)


if __name__ == "__main__":
    main()
