"""FetchReach: testbed ddpg_her vs Stable-Baselines3 SAC+HER, side by side in one run.

Both are tested with 10 deterministic episodes after every 1,000 env steps; we report the env steps and
the wall seconds at which test success first reaches 0.95: for the testbed its run clock (test episodes
included), for SB3 its training time only (test episodes excluded), which favours SB3.

    python bench/fetchreach_vs_sb3.py [--seed 0] [--sb3-steps 10000]

Needs `pip install -e ".[bench]"` (stable-baselines3 2.9.2).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

TARGET = 0.95


def testbed_ddpg_her(seed: int, steps: int) -> dict:
    from testbed.loop import resolve, train
    from testbed.types import Budget

    with tempfile.TemporaryDirectory() as tmp:
        run = resolve("FetchReach", "ddpg_her", seed, [], Budget(env_steps=steps), Path(tmp) / "run")
        t0 = time.perf_counter()
        rows = train(run)
        total = time.perf_counter() - t0
    hit = next((r for r in rows if r["test_success_rate"] >= TARGET), None)
    return {"curve": [(r["env_steps"], r["test_success_rate"], r["wall_s"]) for r in rows], "total_s": total,
            "steps_to_target": hit and hit["env_steps"], "wall_to_target_incl_test": hit and hit["wall_s"]}


def sb3_sac_her(seed: int, steps: int) -> dict:
    import gymnasium as gym
    from stable_baselines3 import SAC, HerReplayBuffer
    from stable_baselines3.common.callbacks import BaseCallback

    from testbed.tasks import make_gym_env

    torch.set_num_threads(1)
    env = make_gym_env("FetchReach-v4")
    test_env = make_gym_env("FetchReach-v4")
    curve: list[tuple[int, float, float]] = []

    class Eval(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.train_s, self.mark = 0.0, time.perf_counter()

        def _on_step(self) -> bool:
            if self.num_timesteps % 1000 == 0:
                self.train_s += time.perf_counter() - self.mark
                succ = []
                for i in range(10):
                    obs, _ = test_env.reset(seed=10_000 + len(curve) * 10 + i)
                    info = {}
                    for _ in range(50):
                        a, _ = self.model.predict(obs, deterministic=True)
                        obs, _, _, _, info = test_env.step(a)
                    succ.append(info["is_success"])
                curve.append((self.num_timesteps, float(np.mean(succ)), self.train_s))
                self.mark = time.perf_counter()
            return True

    model = SAC("MultiInputPolicy", env, replay_buffer_class=HerReplayBuffer,
                replay_buffer_kwargs={"n_sampled_goal": 4, "goal_selection_strategy": "future"},
                policy_kwargs={"net_arch": [256, 256, 256]}, batch_size=256, seed=seed, verbose=0)
    t0 = time.perf_counter()
    model.learn(steps, callback=Eval())
    total = time.perf_counter() - t0
    hit = next((c for c in curve if c[1] >= TARGET), None)
    gym.Env.close(env)
    return {"curve": curve, "total_s": total, "steps_to_target": hit and hit[0], "train_wall_to_target": hit and hit[2]}


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=5000)
    p.add_argument("--sb3-steps", type=int, default=10000)
    a = p.parse_args()
    ours = testbed_ddpg_her(a.seed, a.steps)
    theirs = sb3_sac_her(a.seed, a.sb3_steps)
    print(json.dumps({"testbed_ddpg_her": ours, "sb3_sac_her": theirs}, indent=1))
    if ours["steps_to_target"] and theirs["steps_to_target"]:
        print(f"steps to {TARGET}: testbed {ours['steps_to_target']} vs SB3 {theirs['steps_to_target']}; "
              f"wall to {TARGET}: testbed {ours['wall_to_target_incl_test']:.1f} s (incl. test episodes) vs SB3 "
              f"{theirs['train_wall_to_target']:.1f} s (train only); ratio SB3/testbed "
              f"{theirs['train_wall_to_target'] / ours['wall_to_target_incl_test']:.1f}x")


if __name__ == "__main__":
    main()
