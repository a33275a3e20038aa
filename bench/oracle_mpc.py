"""mpc_oracle (iCEM on the MuJoCo simulator itself) test success on FetchPush and FetchPickAndPlace.

The oracle learns nothing, so one epoch of one rollout suffices; the figure is the test success over
--episodes test episodes. Usage: python bench/oracle_mpc.py [--tasks FetchPush,FetchPickAndPlace]
[--episodes 10] [--population 32] [--horizon 10] [--iterations 3] [--shaping reach]
[--planner icem] [--elites 8]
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
    p.add_argument("--population", type=int, default=32)
    p.add_argument("--horizon", type=int, default=10)
    p.add_argument("--iterations", type=int, default=3)
    p.add_argument("--shaping", default="reach")
    p.add_argument("--planner", default="icem")
    p.add_argument("--elites", type=int, default=8)
    args = p.parse_args()

    from testbed.loop import resolve, train
    from testbed.types import Budget

    for task in args.tasks.split(","):
        overrides = [f"planner.population={args.population}", f"planner.horizon={args.horizon}",
                     f"planner.iterations={args.iterations}",
                     f"shaping={args.shaping}", "rollouts_per_epoch=1", f"n_test={args.episodes}", "n_envs=2",
                     "n_workers=0", f"planner={args.planner}", f"planner.elites={args.elites}"]
        run = resolve(task, "mpc_oracle", 0, overrides, Budget(epochs=1), OUT / f"{task}_{int(time.time())}")
        t0 = time.perf_counter()
        row = train(run)[-1]
        print(f"{task}: mpc_oracle test success {row['test_success_rate']:.2f} over {args.episodes} episodes "
              f"({args.planner}, population {args.population}, horizon {args.horizon}, {args.iterations} iterations, "
              f"{args.shaping} shaping), "
              f"{time.perf_counter() - t0:.0f} s", flush=True)


if __name__ == "__main__":
    main()
