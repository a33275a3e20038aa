"""World-model speed: the ensemble's planning cost, and the ground-truth model against the raw physics.

    python bench/model_speed.py [--threads 2] [--repeats 5] [--skip-ensemble] [--skip-mujoco]

ensemble: one CEM plan (population 500, horizon 15, 5 iterations) is 5 calls of the cost closure on
(500, 15, A) sequences, i.e. 15 model steps of B = 500 x particles rows each, plus the reward. Printed
per (hidden, layers, particles) on FetchPush's sizes (D 25, A 4), 7 members / 5 elites, ts1: the best
single step and a whole plan, as wall time and as process CPU time (on a VM whose host steals time
the CPU time is the better estimate of a quiet machine; with torch threads > 1 it sums the threads).
mujoco: env steps/s of MujocoModel.step over 200 visited states and random actions, against the raw
physics doing the same work (the same states with the controls the model applies, mocap target and
ctrl, set in): a plain loop of mj_setState + mj_step x n_substeps on one MjData (1 thread), and
mujoco.rollout (Rollout(nthread), one env step = n_substeps steps, the states' warm starts).
Timings are the best of --repeats (the machine is shared); the load average is printed with them.
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable

import mujoco
import numpy as np
import torch
from mujoco import rollout as mj_rollout

from testbed.collect import STATE_SPEC
from testbed.protocols import Transitions
from testbed.tasks import TASKS
from world_models.cost import make_cost
from world_models.ensemble import EnsembleConfig, EnsembleModel
from world_models.ground_truth import MujocoModel, MujocoModelConfig, state_of

POP, H, ITERS = 500, 15, 5


def best_time(fn: Callable[[], object], repeats: int) -> tuple[float, float]:
    """The smallest wall time and the smallest process CPU time of `repeats` calls (after a warm-up).
    On a VM whose host steals time, CPU time excludes what was stolen; with several threads busy it
    sums them."""
    fn()
    wall, cpu = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    return min(wall), min(cpu)


def ensemble_table(repeats: int) -> None:
    task = TASKS["FetchPush"]
    rng = np.random.default_rng(0)
    n = 256
    data = Transitions(rng.normal(size=(n, task.obs_dim)), rng.uniform(-1, 1, (n, task.act_dim)),
                       rng.normal(size=(n, task.obs_dim)))
    obs, goal = rng.normal(size=task.obs_dim), rng.normal(size=3)
    seqs = torch.rand(POP, H, task.act_dim) * 2 - 1
    print(f"ensemble, one CEM plan = {ITERS} x cost(({POP}, {H}, {task.act_dim})), torch threads "
          f"{torch.get_num_threads()}, load {os.getloadavg()[0]:.1f}")
    print(f"{'hidden':>6} {'layers':>6} {'particles':>9} {'B rows':>7} {'step ms':>8} {'cpu ms':>7} {'GFLOP/s':>8} "
          f"{'plan ms':>8} {'cpu ms':>7}  plan <= 50 ms (wall / cpu)")
    for hidden, layers in [(200, 4), (200, 3), (128, 3), (64, 3), (64, 2), (32, 2)]:
        model = EnsembleModel(task, EnsembleConfig(hidden=hidden, layers=layers, max_epochs=1), seed=0)
        model.fit(data)
        for particles in (1, 5, 20):
            b = POP * particles
            x, a = torch.randn(b, task.obs_dim), torch.rand(b, task.act_dim)
            step_w, step_c = best_time(lambda: model.step(x, a), repeats)  # noqa: B023
            cost = make_cost(model, task, obs, goal, particles=particles, shaping="dense",
                             generator=torch.Generator().manual_seed(0))
            plan_w, plan_c = (ITERS * t for t in best_time(lambda: cost(seqs), max(1, repeats // 2)))  # noqa: B023
            flops = 2 * b * (hidden * (task.obs_dim + task.act_dim) + (layers - 1) * hidden**2
                             + hidden * 2 * task.obs_dim)
            ok = "/".join("yes" if t <= 0.05 else "no" for t in (plan_w, plan_c))
            print(f"{hidden:>6} {layers:>6} {particles:>9} {b:>7} {1e3 * step_w:>8.2f} {1e3 * step_c:>7.2f} "
                  f"{flops / min(step_w, step_c) / 1e9:>8.1f} {1e3 * plan_w:>8.1f} {1e3 * plan_c:>7.1f}  {ok}")


def visited_states(task_name: str, n: int = 200) -> tuple[object, np.ndarray]:
    task = TASKS[task_name]
    env = task.make_env()
    rng = np.random.default_rng(0)
    states = []
    for ep in range(n // 50):
        env.reset(seed=ep)
        for _ in range(50):
            env.step(rng.uniform(-1, 1, task.act_dim))
            states.append(state_of(env))
    return env.unwrapped, np.array(states)


def mujoco_table(threads: int, repeats: int) -> None:
    print(f"\nground truth vs raw physics (best of {repeats}), load {os.getloadavg()[0]:.1f}")
    for name in ("FetchReach", "FetchPush", "HandManipulateBlock"):
        env, visited = visited_states(name)
        m, ns, b = env.model, env.n_substeps, len(visited)
        model = MujocoModel(TASKS[name], MujocoModelConfig(nthread=threads))
        one = MujocoModel(TASKS[name], MujocoModelConfig(nthread=1))
        act_np = np.random.default_rng(1).uniform(-1, 1, (b, TASKS[name].act_dim))
        st, act = torch.from_numpy(visited), torch.from_numpy(act_np)
        # the raw physics gets the very controls the model applies (mocap target, ctrl), so both do the same work
        d, views = one._scratch()
        states = np.empty_like(visited)
        for i in range(b):
            mujoco.mj_setState(m, d, visited[i], STATE_SPEC)
            one._apply(d, views, act_np[i])
            mujoco.mj_getState(m, d, states[i], STATE_SPEC)

        def raw_loop() -> None:
            for s in states:  # noqa: B023
                mujoco.mj_setState(m, d, s, STATE_SPEC)  # noqa: B023
                mujoco.mj_step(m, d, nstep=ns)  # noqa: B023

        full, user = int(mujoco.mjtState.mjSTATE_FULLPHYSICS), int(mujoco.mjtState.mjSTATE_USER)
        init = np.empty((b, mujoco.mj_stateSize(m, full)))
        ctrl = np.empty((b, 1, mujoco.mj_stateSize(m, user)))
        warm = np.empty((b, m.nv))
        for i, s in enumerate(states):
            mujoco.mj_setState(m, d, s, STATE_SPEC)
            mujoco.mj_getState(m, d, init[i], full)
            mujoco.mj_getState(m, d, ctrl[i, 0], user)
            warm[i] = d.qacc_warmstart
        ctrl = np.repeat(ctrl, ns, axis=1)
        pool = mj_rollout.Rollout(nthread=threads)
        datas = [mujoco.MjData(m) for _ in range(threads)]
        out = np.empty((b, ns, init.shape[1]))
        sens = np.empty((b, ns, m.nsensordata))

        def rollout_call() -> None:
            pool.rollout(m, datas, init, ctrl, control_spec=user, nstep=ns, initial_warmstart=warm,  # noqa: B023
                         state=out, sensordata=sens)  # noqa: B023

        rates = {}
        for label, fn in (("raw loop 1 thread", raw_loop), (f"rollout {threads} threads", rollout_call),
                          ("model 1 thread", lambda: one.step(st, act)),  # noqa: B023
                          (f"model {threads} threads", lambda: model.step(st, act))):  # noqa: B023
            wall, cpu = best_time(fn, repeats)
            rates[label] = (b / wall, b / cpu)
        print(f"{name}: env steps/s wall (per CPU-second)")
        for label, (w, c) in rates.items():
            print(f"    {label:<20} {w:>7,.0f} ({c:,.0f})")
        par = rates[f"model {threads} threads"][0] / rates[f"rollout {threads} threads"][0]
        single = rates["model 1 thread"][1] / rates["raw loop 1 thread"][1]
        print(f"    model / rollout, {threads} threads, wall: {par:.0%}; "
              f"model / raw loop, 1 thread, per CPU-second: {single:.0%}")
        pool.close()
        model.close()
        one.close()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--threads", type=int, default=2, help="torch threads and simulator threads")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--skip-ensemble", action="store_true")
    p.add_argument("--skip-mujoco", action="store_true")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    if not args.skip_ensemble:
        ensemble_table(args.repeats)
    if not args.skip_mujoco:
        mujoco_table(args.threads, args.repeats)


if __name__ == "__main__":
    main()
