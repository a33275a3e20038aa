"""FetchPush sparse: mpc_ensemble (PETS) vs ddpg_her test success at equal env steps, same seed, one run.

Usage: python bench/push_mpc_vs_ddpg_her.py [--steps 2000] [--seed 0] [--n-test 10] [--shaping reach]
    [--rollouts-per-epoch 3] [--risk 0] [--agents mpc_ensemble,ddpg_her]
Prints both curves against env steps, then for each success level the first env step each agent
reached it at (the sample-efficiency ratio is ddpg_her's steps over mpc_ensemble's).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

OUT = Path(__file__).resolve().parent / "out" / "push_mpc"


def first_reach(curve: list[tuple[int, float]], level: float) -> int | None:
    """The first env step at which test success >= level, or None."""
    return next((steps for steps, success in curve if success >= level), None)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--n-test", type=int, default=10)
    p.add_argument("--shaping", default="reach")
    p.add_argument("--rollouts-per-epoch", type=int, default=3)
    p.add_argument("--risk", type=float, default=0.0)
    p.add_argument("--agents", default="mpc_ensemble,ddpg_her")
    args = p.parse_args()

    from testbed.loop import resolve, train
    from testbed.types import Budget

    runs = {"mpc_ensemble": [f"n_test={args.n_test}", f"shaping={args.shaping}",
                             f"rollouts_per_epoch={args.rollouts_per_epoch}", f"risk={args.risk}"],
            "ddpg_her": [f"n_test={args.n_test}", "n_cycles=10"]}
    runs = {a: runs[a] for a in args.agents.split(",")}
    curves: dict[str, list[tuple[int, float]]] = {}
    for agent, overrides in runs.items():
        run = resolve("FetchPush", agent, args.seed, overrides, Budget(env_steps=args.steps),
                      OUT / f"{agent}_s{args.seed}_{int(time.time())}")
        rows = train(run, on_epoch=lambda row, a=agent: print(
            f"{a:12s} steps {row['env_steps']:6d} wall {row['wall_s']:6.0f}s test {row['test_success_rate']:.2f}",
            flush=True))
        curves[agent] = [(int(r["env_steps"]), float(r["test_success_rate"])) for r in rows]
    for level in (0.2, 0.3, 0.5, 0.7, 0.9):
        got = {agent: first_reach(curve, level) for agent, curve in curves.items()}
        print(f"test success >= {level}: " + ", ".join(f"{a} {s if s is not None else '-'}" for a, s in got.items()))


if __name__ == "__main__":
    main()
