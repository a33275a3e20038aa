"""Time one plan of the sampling planners on a PETS-sized model cost, and one IPOPT MPC solve.

    python bench/plan_speed.py [--threads 2] [--repeats 10] [--particles 1 5] [--dtype float32 bfloat16]
                               [--propagation ts1 tsinf] [--device cpu] [--skip-casadi]

model cost: a FetchPush rollout (D=25, A=4) of the testbed's EnsembleModel at PETS' size: 5 members
(all elites) of 4 hidden layers of 200 SiLU units (inputs D + A = 29, outputs mean and log-variance,
2 x D) step P x particles states through the 15 horizon steps with TS1 propagation (rows dealt evenly
over the members, one sample each; --propagation tsinf keeps each row on one member, PETS' TS-infinity),
and the cost is the squared distance of the predicted achieved goal to a goal, summed over steps,
averaged over particles. --dtype bfloat16 runs the layers after the first
in bfloat16 (EnsembleConfig.plan_dtype). --device cuda fits and rolls the model out on the GPU (the planners
sample on the CPU, as in the mpc agents: each cost call moves its samples there and the costs back).
trivial cost: sum of squared actions, so the figure is the planner's own overhead.
model alone: the model cost called iterations x on one (P, H, A) batch without a planner.
casadi: a FetchReach-sized MPC (D=10, A=4, H=10, a residual 2 x 64 tanh MLP), warm-started solves.
"""

from __future__ import annotations

import argparse
import itertools
import statistics
import time

import casadi as ca
import numpy as np
import torch

from planners import CasadiConfig, CasadiMPC, CEMConfig, ICEMConfig, MPPIConfig, RandomConfig, make_planner
from testbed.protocols import Transitions
from testbed.tasks import get_task
from world_models.ensemble import PLAN_DTYPES, PROPAGATIONS, EnsembleConfig, EnsembleModel

D, A, H, POP, ITERS, MEMBERS, HIDDEN, LAYERS = 25, 4, 15, 500, 5, 5, 200, 4


def ensemble_cost(particles: int, dtype: str, propagation: str = "ts1", seed: int = 0, device: str = "cpu"):
    """A TrajectoryCost (P, H, A) -> (P,) that rolls a PETS-sized EnsembleModel of FetchPush forward.

    The model is the testbed's own (5 members, all elites, 4 x 200 SiLU, `propagation`, `plan_dtype`
    = dtype), fitted for one epoch on random FetchPush-shaped data: only its size matters for speed."""
    task = get_task("FetchPush")
    cfg = EnsembleConfig(members=MEMBERS, elites=MEMBERS, hidden=HIDDEN, layers=LAYERS, max_epochs=1,
                         plan_dtype=dtype, propagation=propagation)
    model = EnsembleModel(task, cfg, seed=seed)
    model.to_device(device)
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(2000, D)).astype(np.float32)
    act = rng.uniform(-1, 1, size=(2000, A)).astype(np.float32)
    model.fit(Transitions(obs, act, obs + 0.01 * rng.normal(size=obs.shape).astype(np.float32)))
    obs0 = torch.as_tensor(obs[0], device=device)
    goal = model.achieved(obs0) + 0.1
    gen = torch.Generator().manual_seed(seed)

    def cost(seqs: torch.Tensor) -> torch.Tensor:
        p = seqs.shape[0]
        acts = seqs.to(device).repeat_interleave(particles, 0)
        x = obs0.expand(p * particles, D)
        total = torch.zeros(p * particles, device=device)
        for h in range(H):
            x = model.step(x, acts[:, h], gen)
            total += (model.achieved(x) - goal).square().sum(-1)
        return total.view(p, particles).mean(1).cpu()

    return cost


def time_plan(planner, cost, repeats: int) -> float:
    """Median ms of planner.plan(cost), after one warm-up call."""
    planner.plan(cost)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        planner.plan(cost)
        times.append(time.perf_counter() - t)
    return 1000 * statistics.median(times)


def time_model(cost, calls: int, repeats: int) -> float:
    seqs = torch.rand(POP, H, A) * 2 - 1
    with torch.no_grad():
        cost(seqs)
        times = []
        for _ in range(repeats):
            t = time.perf_counter()
            for _ in range(calls):
                cost(seqs)
            times.append(time.perf_counter() - t)
    return 1000 * statistics.median(times)


def casadi_solve_ms(repeats: int) -> tuple[float, float, int, int]:
    """Median and max ms of warm-started solves along a closed loop, median iterations, failures."""
    rng = np.random.default_rng(0)
    d, a = 10, 4
    w1, b1 = rng.normal(size=(64, d + a)) / np.sqrt(d + a), 0.1 * rng.normal(size=64)
    w2, b2 = rng.normal(size=(64, 64)) / 8, 0.1 * rng.normal(size=64)
    w3 = 0.1 * rng.normal(size=(d, 64)) / 8

    def f(x, u):
        h = ca.tanh(ca.mtimes(w2, ca.tanh(ca.mtimes(w1, ca.vertcat(x, u)) + b1)) + b2)
        return x + ca.mtimes(w3, h)

    planner = CasadiMPC(CasadiConfig(horizon=10), a, obs_dim=d, goal_dim=3, dynamics=f,
                        stage_cost=lambda x, u, g: ca.sumsqr(x[:3] - g) + 0.01 * ca.sumsqr(u),
                        terminal_cost=lambda x, g: 10 * ca.sumsqr(x[:3] - g))
    x0 = 0.1 * rng.normal(size=d)
    goal = x0[:3] + 0.1
    times, iters = [], []
    for _ in range(repeats + 1):
        plan = planner.solve(x0, goal)
        times.append(planner.last.seconds)
        iters.append(planner.last.iterations)
        x0 = planner.rollout(x0, plan)[1]
    times = times[1:]  # the first solve is cold
    return 1000 * statistics.median(times), 1000 * max(times), int(statistics.median(iters)), planner.failures


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--particles", type=int, nargs="+", default=[1, 5])
    p.add_argument("--dtype", nargs="+", default=["float32", "bfloat16"], choices=list(PLAN_DTYPES))
    p.add_argument("--propagation", nargs="+", default=["ts1"], choices=list(PROPAGATIONS))
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    p.add_argument("--skip-casadi", action="store_true")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {args.threads} threads, model on {args.device}; P={POP}, H={H}, "
          f"iterations={ITERS}")
    planners = {
        "cem": CEMConfig(horizon=H, population=POP, elites=50, iterations=ITERS),
        "icem": ICEMConfig(horizon=H, population=POP, elites=50, iterations=ITERS),
        "mppi": MPPIConfig(horizon=H, population=POP, iterations=ITERS),
        "random": RandomConfig(horizon=H, population=POP, iterations=ITERS),
    }
    trivial = lambda seqs: (seqs**2).sum((1, 2))  # noqa: E731
    for name, cfg in planners.items():
        ms = time_plan(make_planner(name, cfg, A, 0), trivial, args.repeats)
        print(f"{name:6s} trivial cost (planner overhead): {ms:7.2f} ms/plan")
    for prop, dtype, particles in itertools.product(args.propagation, args.dtype, args.particles):
        cost = ensemble_cost(particles, dtype, prop, device=args.device)
        model = time_model(cost, ITERS, args.repeats)
        print(f"{prop}, {dtype}, particles={particles} ({POP * particles} rows per step): model alone x{ITERS}: "
              f"{model:7.1f} ms")
        for name, cfg in planners.items():
            ms = time_plan(make_planner(name, cfg, A, 0), cost, args.repeats)
            print(f"  {name:6s} model cost: {ms:7.1f} ms/plan")
    if not args.skip_casadi:
        med, worst, iters, failures = casadi_solve_ms(args.repeats)
        print(f"casadi FetchReach-sized MPC (D=10, A=4, H=10, 2x64 tanh): median {med:.1f} ms/solve, "
              f"max {worst:.1f} ms, {iters} IPOPT iterations, {failures} failures")


if __name__ == "__main__":
    main()
