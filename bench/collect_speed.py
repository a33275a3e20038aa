"""Collection speed vs the raw physics, on the same machine in one run.

    python bench/collect_speed.py [--task FetchPush] [--seconds 8]

raw physics: the time spent inside mj_step x n_substeps while a real env steps with random actions
(states as the env visits them), one process per core, as env steps/s summed over cores (the floor);
env.step: one gymnasium env in one process; collector: testbed.collect.Collector with random actions.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import time

import mujoco
import numpy as np

from testbed.collect import Collector
from testbed.tasks import get_task


def _physics_rate(env_id: str, seconds: float, out: mp.Queue) -> None:
    from testbed.tasks import make_gym_env

    env = make_gym_env(env_id)
    inner = env.unwrapped
    spent = [0.0]

    def timed_step(action: np.ndarray) -> None:
        t = time.perf_counter()
        mujoco.mj_step(inner.model, inner.data, nstep=inner.n_substeps)
        spent[0] += time.perf_counter() - t

    inner._mujoco_step = timed_step
    n, _ = _random_steps(env, seconds)
    out.put(n / spent[0])


def _random_steps(env: object, seconds: float) -> tuple[int, float]:
    """Step env with random actions for `seconds`; (steps, elapsed seconds)."""
    env.reset(seed=0)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        n += 1
        if term or trunc:
            env.reset()
    return n, time.perf_counter() - t0


def physics_floor(env_id: str, seconds: float, procs: int) -> float:
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    ps = [ctx.Process(target=_physics_rate, args=(env_id, seconds, q)) for _ in range(procs)]
    for p in ps:
        p.start()
    rates = [q.get() for _ in ps]
    for p in ps:
        p.join()
    return float(sum(rates))


def env_rate(env_id: str, seconds: float) -> float:
    from testbed.tasks import make_gym_env

    n, elapsed = _random_steps(make_gym_env(env_id), seconds)
    return n / elapsed


def collector_rate(task_name: str, n_envs: int, n_workers: int, seconds: float) -> float:
    task = get_task(task_name)
    rng = np.random.default_rng(0)

    def policy(o):
        return rng.uniform(-1, 1, (o["observation"].shape[0], task.act_dim))

    with Collector(task, n_envs, n_workers) as c:
        c.rollout(policy)
        start, t0 = c.env_steps, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            c.rollout(policy)
        return (c.env_steps - start) / (time.perf_counter() - t0)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--task", default="FetchPush")
    p.add_argument("--seconds", type=float, default=8.0)
    a = p.parse_args()
    task = get_task(a.task)
    cores = os.cpu_count() or 1
    floor1 = physics_floor(task.env_id, a.seconds, 1)
    floor = physics_floor(task.env_id, a.seconds, cores)
    single = env_rate(task.env_id, a.seconds)
    print(f"{task.name} on {cores} cores")
    print(f"raw physics, 1 process:           {floor1:7.0f} env steps/s")
    print(f"raw physics, {cores} processes (floor): {floor:7.0f} env steps/s")
    print(f"gymnasium env.step, 1 process:    {single:7.0f} env steps/s")
    for n_envs, n_workers in [(2, 1), (4, 1), (8, 1)]:
        r = collector_rate(task.name, n_envs, n_workers, a.seconds)
        print(f"collector n_envs={n_envs} n_workers={n_workers}:    {r:7.0f} env steps/s  "
              f"= {r / floor:.2f} x physics floor, {r / single:.2f} x one env")


if __name__ == "__main__":
    main()
