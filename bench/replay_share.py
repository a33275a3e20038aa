"""How much of an off-policy update is replay sampling: what moving the replay to a device could save at most.

    python bench/replay_share.py [--agent ddpg_her] [--task FetchPush] [--episodes 2000] [--updates 200]
                                 [--device cpu] [field=value ...]

Fills the agent's replay (its tuned settings for the task, then the field=value overrides) with `--episodes`
episodes per emulated worker (random-action rollouts, stored again and again: the cost of sampling depends
on the replay's size, not on what it holds), then times, interleaved, `--updates` HER samples alone
(agent.sample_batch) and as many whole updates (agent.update: sampling, the batch's move to the device, the
critic and actor steps). Prints the median ms of each and the sampling share of an update.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from testbed.collect import Collector
from testbed.loop import make_agent, resolve
from testbed.types import Budget


def fill(agent, task, episodes: int, workers: int) -> int:
    """Store `episodes` random-action episodes in each worker's replay; returns the transitions stored in all."""
    with Collector(task, n_envs=10, n_workers=0, seed=0) as c:
        base = [c.rollout(lambda o: np.random.uniform(-1, 1, (10, task.act_dim)).astype(np.float32))
                for _ in range(5)]  # 50 distinct episodes
    stored = 0
    for w in range(workers):
        for i in range(episodes // 10):
            agent.observe(base[i % len(base)], w)
            stored += 10 * task.horizon
    return stored


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--agent", default="ddpg_her")
    p.add_argument("--task", default="FetchPush")
    p.add_argument("--episodes", type=int, default=2000, help="episodes per emulated worker's replay")
    p.add_argument("--updates", type=int, default=200)
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    p.add_argument("overrides", nargs="*")
    args = p.parse_args()
    run = resolve(args.task, args.agent, 0, [f"device={args.device}", *args.overrides], Budget(epochs=1),
                  Path("unused"))
    torch.set_num_threads(run.train_cfg.torch_threads)
    agent = make_agent(run)
    workers = getattr(run.agent_cfg, "workers", 1)
    stored = fill(agent, run.task, args.episodes, workers)
    for _ in range(10):  # warm-up
        agent.update()
    sample, update = [], []
    for _ in range(args.updates):
        t = time.perf_counter()
        agent.sample_batch()
        sample.append(time.perf_counter() - t)
        t = time.perf_counter()
        agent.update()  # .item() on the losses waits for the device
        update.append(time.perf_counter() - t)
    s, u = 1000 * statistics.median(sample), 1000 * statistics.median(update)
    cfg = run.agent_cfg
    print(f"{args.agent} on {args.task} ({run.settings}; {workers} worker(s) x batch {cfg.batch_size}, "
          f"n_step {cfg.n_step}, priority {cfg.replay_priority}), {stored:,} transitions stored, "
          f"device {agent.device}, torch {run.train_cfg.torch_threads} thread(s)")
    print(f"sampling {s:.2f} ms, whole update {u:.2f} ms: sampling is {100 * s / u:.0f}% of an update")


if __name__ == "__main__":
    main()
