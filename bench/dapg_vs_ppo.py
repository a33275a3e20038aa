"""DAPG vs PPO on the dense Fetch tasks at equal env steps and the same seeds.

    python bench/dapg_vs_ppo.py [--tasks FetchReach-dense FetchPush-dense FetchPickAndPlace-dense]
                                [--steps 20000] [--seeds 0 1] [--demos 100] [--n-test 10]

Scripted demonstrations are written into a temporary MINARI_DATASETS_PATH. Both agents run the shared protocol
with 1,000 env steps per epoch (ppo n_cycles=2; dapg rollouts=10, whose epoch 1 is the BC pretraining at 0 env
steps), n_envs 2, envs stepped in-process; every epoch is followed by n_test test episodes. Prints test success
per epoch side by side, then a table of the final and best test success (means over seeds).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

TASKS = ["FetchReach-dense", "FetchPush-dense", "FetchPickAndPlace-dense"]


def write_demos(task_name: str, episodes: int) -> str:
    """A scripted dataset of `episodes` episodes for the task; returns its id."""
    from demos import dataset as ds
    from demos.experts import scripted_expert
    from testbed.collect import Collector
    from testbed.tasks import get_task
    from testbed.types import Episodes

    task = get_task(task_name)
    dataset_id = ds.default_id(task, "scripted")
    n_batches = -(-episodes // 10)
    with Collector(task, n_envs=10, n_workers=0, seed=12345) as c:
        eps = [c.rollout(scripted_expert(task_name)) for _ in range(n_batches)]
    last = episodes - 10 * (n_batches - 1)
    eps[-1] = Episodes(*(None if f is None else f[:last] for f in eps[-1]))
    ds.write(dataset_id, task, eps, "scripted", 0.0)
    return dataset_id


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--tasks", nargs="+", default=TASKS)
    p.add_argument("--steps", type=int, default=20000)
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    p.add_argument("--demos", type=int, default=100)
    p.add_argument("--n-test", type=int, default=10)
    a = p.parse_args()
    tmp = Path(tempfile.mkdtemp())
    os.environ["MINARI_DATASETS_PATH"] = str(tmp / "minari")
    torch.set_num_threads(1)
    from testbed.loop import resolve, train
    from testbed.types import Budget

    common = ["n_workers=0", f"n_test={a.n_test}"]
    summary = []
    for task in a.tasks:
        demos = write_demos(task, a.demos)
        per_agent: dict[str, list[dict[int, tuple[float, float]]]] = {"dapg": [], "ppo": []}
        walls = {"dapg": 0.0, "ppo": 0.0}
        for seed in a.seeds:
            for agent, extra in (("dapg", [f"demos={demos}", "rollouts=10"]), ("ppo", ["n_cycles=2"])):
                t0 = time.perf_counter()
                run = resolve(task, agent, seed, common + extra, Budget(env_steps=a.steps),
                              tmp / f"{task}__{agent}__{seed}")
                rows = train(run)
                walls[agent] += time.perf_counter() - t0
                per_agent[agent].append({int(r["env_steps"]): (r["test_success_rate"], r["test_return"]) for r in rows})
        steps = sorted(set().union(*per_agent["dapg"], *per_agent["ppo"]))
        print(f"\n{task}: test success (test return), means over seeds {a.seeds}; {a.demos} demos for dapg")
        print("| env steps | dapg | ppo |")
        print("|---|---|---|")
        for s in steps:
            cells = [np.mean([h[s] for h in per_agent[k] if s in h], axis=0) if any(s in h for h in per_agent[k])
                     else None for k in ("dapg", "ppo")]
            print(f"| {s} | " + " | ".join("" if c is None else f"{c[0]:.2f} ({c[1]:.1f})" for c in cells) + " |")
        for agent in ("dapg", "ppo"):
            hist = per_agent[agent]
            final = np.mean([h[max(h)] for h in hist], axis=0)
            best = np.mean([max(v[0] for v in h.values()) for h in hist])
            summary.append((task, agent, final[0], best, final[1], walls[agent] / len(a.seeds)))
    print(f"\nFinal table: {a.steps} env steps, seeds {a.seeds}, n_test {a.n_test}")
    print("| task | agent | final test success | best test success | final test return | wall s per run |")
    print("|---|---|---|---|---|---|")
    for task, agent, final, best, ret, wall in summary:
        print(f"| {task} | {agent} | {final:.2f} | {best:.2f} | {ret:.2f} | {wall:.0f} |")


if __name__ == "__main__":
    main()
