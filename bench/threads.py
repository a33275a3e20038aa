"""How many torch threads a training run should use when it shares the 2 cores (issue 27, item 5).

    python bench/threads.py [--cycles 10] [--epochs 3] [--settings tuned] [--task FetchPush]

Trains the tuned ddpg_her on FetchPush for a few short epochs (`n_cycles` cycles each) once per case: 1 or 2
torch threads, OpenMP's default wait policy or OMP_WAIT_POLICY=PASSIVE, alone or beside one busy process (a
Python loop that never sleeps, the stand-in for another training run or a grid cell). Each run is a real
`testbed train` in a subprocess; the figure is the wall and CPU seconds of its epochs after the first (read
from metrics.csv, so start-up and the first epoch's warm-up stay out). Run it on an otherwise idle machine:
anything else running is a second load the table does not name.
"""

from __future__ import annotations

import argparse
import csv
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

BUSY = "while True: pass"


@dataclass(frozen=True)
class Case:
    threads: int
    passive: bool
    busy: bool

    @property
    def name(self) -> str:
        wait = ", OMP_WAIT_POLICY=PASSIVE" if self.passive else ""
        load = "beside a busy process" if self.busy else "alone"
        return f"{self.threads} thread{'s' if self.threads > 1 else ''}{wait}, {load}"


CASES = [Case(t, p, b) for b in (False, True) for t, p in ((1, False), (2, False), (2, True))]


def epoch_seconds(metrics: Path) -> tuple[float, float]:
    """Mean (wall, cpu) seconds of the epochs after the first, from a run's metrics.csv."""
    rows = list(csv.DictReader(metrics.open()))
    if len(rows) < 2:
        raise SystemExit(f"{metrics}: {len(rows)} epoch(s); give --epochs 2 or more")
    first, last = rows[0], rows[-1]
    n = len(rows) - 1
    return ((float(last["wall_s"]) - float(first["wall_s"])) / n,
            (float(last["cpu_s"]) - float(first["cpu_s"])) / n)


def run_case(case: Case, args: argparse.Namespace, tmp: Path) -> tuple[float, float]:
    out = tmp / f"t{case.threads}{'p' if case.passive else ''}{'b' if case.busy else ''}"
    env = dict(os.environ, **({"OMP_WAIT_POLICY": "PASSIVE"} if case.passive else {}))
    busy = subprocess.Popen([sys.executable, "-c", BUSY]) if case.busy else None
    try:
        cmd = [str(Path(sys.executable).parent / "testbed"), "train", "--task", args.task, "--agent", "ddpg_her",
               "--seed", "0", "--epochs", str(args.epochs), "--out", str(out), f"settings={args.settings}",
               f"n_cycles={args.cycles}", f"torch_threads={case.threads}", f"n_workers={args.n_workers}", "n_test=2"]
        subprocess.run(cmd, env=env, check=True, stdout=subprocess.DEVNULL)
    finally:
        if busy is not None:
            busy.kill()
            busy.wait()
    return epoch_seconds(out / "metrics.csv")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--task", default="FetchPush")
    p.add_argument("--settings", default="tuned")
    p.add_argument("--cycles", type=int, default=10)
    p.add_argument("--epochs", type=int, default=3)
    p.add_argument("--n-workers", type=int, default=0, help="env worker processes (0: envs in-process, as a grid "
                   "cell runs them; 1: the `train` default, one worker beside the main process)")
    args = p.parse_args()
    started = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    print(f"ddpg_her settings={args.settings} on {args.task}, epochs of {args.cycles} cycles, {os.cpu_count()} "
          f"cores, n_workers={args.n_workers}, {started}; seconds per epoch after the first")
    print("| case | wall s | CPU s | wall / 1 thread under the same load |")
    print("|---|---:|---:|---:|")
    with tempfile.TemporaryDirectory() as tmp:
        one: dict[bool, float] = {}
        for case in CASES:
            wall, cpu = run_case(case, args, Path(tmp))
            one.setdefault(case.busy, wall)  # the first case of each load is 1 thread
            print(f"| {case.name} | {wall:.1f} | {cpu:.1f} | {wall / one[case.busy]:.2f} |", flush=True)


if __name__ == "__main__":
    main()
