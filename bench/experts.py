"""Success of the scripted experts over 200 seeded episodes per task, and their collection speed.

    python bench/experts.py [--episodes 200]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from demos.experts import EXPERTS
from testbed.collect import Collector
from testbed.tasks import get_task


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--episodes", type=int, default=200)
    a = p.parse_args()
    for name, expert in EXPERTS.items():
        task = get_task(name)
        with Collector(task, n_envs=10, n_workers=1, seed=2026) as c:
            t0 = time.perf_counter()
            success = np.concatenate([c.rollout(expert).success[:, -1] for _ in range(a.episodes // 10)])
            rate = c.env_steps / (time.perf_counter() - t0)
        print(f"{name:18s} success {success.mean():.3f} over {len(success)} episodes, {rate:.0f} env steps/s")


if __name__ == "__main__":
    main()
