"""Pretrain by imitation, then fine-tune with RL: the dip after the switch and the env steps to 0.9.

    python bench/finetune.py [--task FetchPush] [--demos 100] [--noise 0] [--steps 50000] [--seed 0]
                             [--agents ddpg_her ddpg_her:critic_warmup=10,init_norm=update sac_her rlpd]
                             [--out bench/out/finetune]

1. collects `--demos` scripted demos (once, into the output folder's own Minari path); with `--noise STD` the
   executed actions carry that noise and bc clones the expert's own (DART);
2. trains `bc` on them (its final test success is the start the fine-tuned agents are measured against; a
   Gaussian head for sac_her and rlpd, whose actors are Gaussians; an MSE head for the others);
3. for every agent (AGENT or AGENT:field=value,...; agents separated by spaces) trains `--init-from` the bc
   run for `--steps` env steps (20 test episodes per epoch, 10 cycles per epoch: a test every 1,000 env steps,
   2,000 with ddpg_her's 2 emulated workers).
Prints per agent: the bc start, the test success of each epoch, the dip (start minus the lowest test success
after the switch; the target: <= 0.2; also start minus the lowest mean of 3 consecutive tests, since the lowest
of 25 readings of 20 episodes each sits ~0.2 under a steady policy's success by noise alone) and the env steps
to 0.9. Run again with the same arguments, it resumes a killed run and reprints a finished one. The
from-scratch figures to compare with are
the tuned runs of bench/RESULTS.md (chapter 1: FetchPush 0.9 at a median of 220k env steps).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path


def testbed(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "testbed.cli", *args], check=True)


GAUSSIAN = ("sac_her", "rlpd")
"""agents whose actor is a Gaussian: they start from a bc run with head=gaussian, the others from head=mse"""


def bc_start(out: Path, task: str, dataset: str, seed: int, head: str) -> tuple[Path, float]:
    """The bc run an agent fine-tunes from (trained once per seed and head) and its final test success."""
    from testbed import runs

    bc_dir = out / (f"bc_{dataset.split('/')[-1]}_s{seed}" + ("_gaussian" if head == "gaussian" else ""))
    if not (bc_dir / "checkpoint.pt").exists():
        testbed("train", "--task", task, "--agent", "bc", "--demos", dataset, "--seed", str(seed),
                "--epochs", "10", "--out", str(bc_dir), "n_test=20", f"head={head}")
    return bc_dir, runs.read_metrics(bc_dir)[-1]["test_success_rate"]


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--task", default="FetchPush")
    p.add_argument("--demos", type=int, default=100)
    p.add_argument("--noise", type=float, default=0.0)
    p.add_argument("--steps", type=int, default=50_000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--agents", nargs="+", default=["ddpg_her", "ddpg_her:critic_warmup=10", "sac_her", "rlpd"])
    p.add_argument("--out", type=Path, default=Path("bench/out/finetune"))
    args = p.parse_args()
    out = args.out.resolve()
    os.environ["MINARI_DATASETS_PATH"] = str(out / "minari")
    noisy = f"-noise{args.noise:g}".replace(".", "p") if args.noise else ""  # ids take no dots
    dataset = f"bench/{args.task.lower()}-scripted{args.demos}{noisy}-v0"

    from demos.dataset import local_ids
    from testbed import runs

    if dataset not in local_ids():
        testbed("demos", "collect", "--task", args.task, "--episodes", str(args.demos), "--id", dataset,
                "--noise", str(args.noise))
    for spec in args.agents:
        agent, _, extra = spec.partition(":")
        head = "gaussian" if agent in GAUSSIAN else "mse"
        bc_dir, start = bc_start(out, args.task, dataset, args.seed, head)
        print(f"bc ({head} head) on {args.demos} demos: final test success {start:.2f} (the start)", flush=True)
        name = spec.replace(":", "_").replace("=", "").replace(",", "_")
        run_dir = out / f"{name}_{args.task}{noisy}_s{args.seed}"
        given = [o for o in extra.split(",") if o]
        demos = ["--demos", dataset] if agent in ("rlpd", "her_bc", "ddpgfd") else []
        if not (run_dir / "config.json").exists():
            testbed("train", "--task", args.task, "--agent", agent, *demos, "--init-from", str(bc_dir),
                    "--seed", str(args.seed), "--steps", str(args.steps), "--out", str(run_dir),
                    "n_test=20", "n_cycles=10", *given)
        elif not runs.read_config(run_dir).get("finished"):  # a killed run goes on from its last checkpoint
            testbed("train", "--resume", str(run_dir))
        rows = runs.read_metrics(run_dir)
        curve = [r["test_success_rate"] for r in rows]
        first = next((int(r["env_steps"]) for r in rows if r["test_success_rate"] >= 0.9), None)
        print(f"{spec}: " + " ".join(f"{c:.2f}" for c in curve), flush=True)
        reached = str(first) if first is not None else f"not by {rows[-1]['env_steps']:.0f}"
        smooth = min(sum(curve[i:i + 3]) / 3 for i in range(max(1, len(curve) - 2)))
        print(f"  dip {start - min(curve):+.2f} below the bc start ({start - smooth:+.2f} for the lowest mean of 3 "
              f"consecutive tests); env steps to 0.9: {reached}; wall {rows[-1]['wall_s']:.0f} s", flush=True)


if __name__ == "__main__":
    main()
