"""Demonstrations of mixed quality: bc and her_bc on 10 / 25 / 100 scripted demos and on 100 noisy ones.

    python bench/demo_quality.py [--task FetchPickAndPlace] [--seeds 0] [--steps 10000] [--noise 0.3]
                                 [--out bench/out/demo_quality]

Datasets (collected once into the output folder's own Minari path): the scripted expert with 10, 25 and
100 episodes, and 100 episodes with Gaussian noise of std `--noise` on its actions, every episode kept
(failures too). On each: bc for 10 epochs, and her_bc (the reference recipe, 10 cycles per epoch) for
`--steps` env steps; 20 test episodes after every epoch. Prints one row per dataset and agent: the
dataset's own success rate, best and final test success, and the env steps to 0.9 (her_bc). Finished
runs are kept and read back, so a killed bench picks up where it stopped.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path


def testbed(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "testbed.cli", *args], check=True, stdout=subprocess.DEVNULL)


def datasets(task: str, noise: float) -> dict[str, list[str]]:
    """Dataset id -> the `demos collect` arguments that make it."""
    base = f"bench/{task.lower()}"
    out = {f"{base}-scripted{n}-v0": ["--episodes", str(n)] for n in (10, 25, 100)}
    out[f"{base}-noise{int(noise * 100)}-100-v0"] = ["--episodes", "100", "--noise", str(noise)]
    return out


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--task", default="FetchPickAndPlace")
    p.add_argument("--seeds", default="0", help="comma-separated seeds")
    p.add_argument("--steps", type=int, default=10_000)
    p.add_argument("--noise", type=float, default=0.3)
    p.add_argument("--out", type=Path, default=Path("bench/out/demo_quality"))
    args = p.parse_args()
    out = args.out.resolve()
    os.environ["MINARI_DATASETS_PATH"] = str(out / "minari")

    from demos.dataset import load, local_ids, to_episodes
    from testbed import runs
    from testbed.tasks import get_task

    task = get_task(args.task)
    print("| dataset | its success | agent | seed | best test success | final | env steps to 0.9 | wall s |")
    print("|---|---|---|---|---|---|---|---|", flush=True)
    for dataset, collect in datasets(args.task, args.noise).items():
        if dataset not in local_ids():
            testbed("demos", "collect", "--task", args.task, "--id", dataset, *collect)
        own = float(to_episodes(load(dataset), task).success[:, -1].mean())
        for seed in (int(s) for s in args.seeds.split(",")):
            # the noisy dataset keeps the expert's own actions too; this bench measures cloning the noisy ones
            executed = ["targets=executed"] if "noise" in dataset else []
            for agent, budget in (("bc", ["--epochs", "10", *executed]),
                                  ("her_bc", ["--steps", str(args.steps), "settings=reference", "n_cycles=10"])):
                run_dir = out / f"{agent}_{dataset.split('/')[1]}_s{seed}"
                if not (run_dir / "metrics.csv").exists():
                    testbed("train", "--task", args.task, "--agent", agent, "--demos", dataset, "--seed", str(seed),
                            "--out", str(run_dir), *budget, "n_test=20")
                rows = runs.read_metrics(run_dir)
                curve = [r["test_success_rate"] for r in rows]
                first = next((int(r["env_steps"]) for r in rows if r["test_success_rate"] >= 0.9), None)
                reached = "-" if agent == "bc" else (f"{first:,}" if first is not None else "not reached")
                print(f"| {dataset} | {own:.2f} | {agent} | {seed} | {max(curve):.2f} | {curve[-1]:.2f} | {reached} | "
                      f"{rows[-1]['wall_s']:.0f} |", flush=True)


if __name__ == "__main__":
    main()
