"""PILCO on dm-control cart-pole swing-up: success per trial and wall time.

The claim (issue): PILCO solves dmc:cartpole-swingup within 15 trials (anchor: about 30 s of
experience). One trial = one 4 s episode (40 control steps of 0.1 s), so 15 trials = 60 s of experience
(7.5 trials = 30 s). Solved = the deterministic controller succeeds at the final step (pole within ~18
degrees of upright and nearly still, cart within 0.25 m of centre; testbed/dmc.py) in >= 80% of the 5 test episodes
after a trial; the swing-up takes about 2 s, so that means holding the pole up for about 2 s.

    python bench/pilco_cartpole.py [--trials 15] [--seed 0] [--out bench/out/pilco_cartpole] [field=value ...]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import torch

from testbed.loop import resolve, train
from testbed.types import Budget


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=15)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--task", default="dmc:cartpole-swingup")
    ap.add_argument("--out", type=Path, default=Path("bench/out/pilco_cartpole"))
    ap.add_argument("overrides", nargs="*", help="agent or train settings, field=value")
    args = ap.parse_args()
    torch.set_num_threads(1)
    run_dir = args.out / f"seed{args.seed}_{time.strftime('%Y%m%d-%H%M%S')}"
    overrides = ["n_envs=1", "n_workers=0", "n_test=5", *args.overrides]
    run = resolve(args.task, "pilco", args.seed, overrides, Budget(epochs=args.trials), run_dir)
    print(f"{args.task} seed {args.seed}, load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores", flush=True)
    start = time.perf_counter()
    first_solved = None

    def on_epoch(row: dict) -> None:
        nonlocal first_solved
        if first_solved is None and row["test_success_rate"] >= 0.8:
            first_solved = row["epoch"]
        exp_s = row["env_steps"] * 0.1
        print(f"trial {row['epoch']:2d}  experience {exp_s:5.1f} s  test success {row['test_success_rate']:.2f}  "
              f"test return {row['test_return']:5.1f}  train success {row['train_success_rate']:.0f}  "
              f"expected cost {row['expected_cost']:.2f}  gp {row['gp_s']:.0f} s  policy {row['policy_s']:.0f} s  "
              f"wall {time.perf_counter() - start:.0f} s  load {os.getloadavg()[0]:.1f}", flush=True)

    rows = train(run, on_epoch=on_epoch)
    summary = {"task": args.task, "seed": args.seed, "trials": len(rows), "first_solved_trial": first_solved,
               "wall_s": round(time.perf_counter() - start, 1), "load_avg": os.getloadavg()[0]}
    print(json.dumps(summary), flush=True)


if __name__ == "__main__":
    main()
