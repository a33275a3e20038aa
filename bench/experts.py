"""Success of the scripted experts over 200 seeded episodes per task, and their collection speed.

    python bench/experts.py [--episodes 200] [--tasks FetchSlide] [--workers 0]
    python bench/experts.py --calibrate-slide     # re-measure the FetchSlide strike constants in demos/experts.py
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from demos import experts
from demos.experts import EXPERTS
from testbed.collect import Collector
from testbed.tasks import get_task, make_gym_env

CAL_COMMANDS = np.round(np.arange(0.3, 1.001, 0.1), 2)
CAL_DIRECTIONS = np.radians(np.arange(-85, 86, 10))  # 5 deg off the axes: an exactly axial strike is a face push


def strike_once(env, seed: int, phi: float, command: float) -> tuple[float, float, float]:
    """One strike at `command` toward a goal moved 0.9 m out at angle phi; (strike angle, travel angle, travel m).

    The goal is moved in the simulator (calibration only); after the strike the gripper holds still until the
    puck stops, so the travel is one strike's.
    """
    obs, _ = env.reset(seed=seed)
    p0 = obs["observation"][3:5].copy()
    env.goal = np.r_[p0 + 0.9 * np.array([np.cos(phi), np.sin(phi)]), obs["desired_goal"][2]]
    obs = env._get_obs()
    w = experts._aim(np.array([[np.cos(phi), np.sin(phi)]]))[0]
    hit, released = None, False
    for t in range(80):
        o = obs["observation"]
        speed = np.linalg.norm(o[14:16] + o[20:22]) / experts.DT
        hit = t if hit is None and speed > experts.V_REST else hit
        released = released or (hit is not None and t > hit + 1 and np.linalg.norm(o[3:5] - o[:2]) > 0.06)
        if released and speed < 0.002:
            break
        action = experts.slide({k: v[None] for k, v in obs.items()}, command=command)[0]
        obs, *_ = env.step(np.where(released, 0.0, action))
    travel = obs["observation"][3:5] - p0
    return float(np.arctan2(w[1], w[0])), float(np.arctan2(travel[1], travel[0])), float(np.linalg.norm(travel))


def calibrate_slide() -> None:
    """Travel per strike command, the deflection of corner strikes, and the travel's dependence on the angle."""
    env = make_gym_env("FetchSlide-v4").unwrapped
    rows = np.array([[c, *strike_once(env, (i + j) % 7, phi, c)]
                     for i, c in enumerate(CAL_COMMANDS) for j, phi in enumerate(CAL_DIRECTIONS)])
    command, psi, out, travel = rows.T
    mean = {c: travel[command == c].mean() for c in CAL_COMMANDS}
    for c in CAL_COMMANDS:
        print(f"command {c:.1f}: travel {mean[c]:.3f} m (sd {travel[command == c].std():.3f})")
    dev = np.angle(np.exp(1j * (out - psi)))  # travel angle minus strike angle, wrapped
    amp = (dev @ np.sin(4 * psi)) / (np.sin(4 * psi) ** 2).sum()
    resid = np.degrees(np.std(dev - amp * np.sin(4 * psi)))
    print(f"deflection = {np.degrees(amp):.1f} deg x sin(4 psi) (residual sd {resid:.1f} deg)")
    rel = travel / np.array([mean[c] for c in command])
    x = np.sin(2 * psi) ** 2
    a, b = np.linalg.lstsq(np.c_[np.ones_like(x), x], rel, rcond=None)[0]
    print(f"travel gain = {a:.2f} + {b:.2f} sin^2(2 psi) (residual sd {np.std(rel - a - b * x):.3f})")


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--episodes", type=int, default=200)
    p.add_argument("--tasks", nargs="*", default=list(EXPERTS))
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--calibrate-slide", action="store_true")
    a = p.parse_args()
    if a.calibrate_slide:
        calibrate_slide()
        return
    for name in a.tasks:
        task = get_task(name)
        with Collector(task, n_envs=10, n_workers=a.workers, seed=2026) as c:
            t0 = time.perf_counter()
            success = np.concatenate([c.rollout(EXPERTS[name]).success[:, -1] for _ in range(a.episodes // 10)])
            rate = c.env_steps / (time.perf_counter() - t0)
        print(f"{name:18s} success {success.mean():.3f} over {len(success)} episodes, {rate:.0f} env steps/s")


if __name__ == "__main__":
    main()
