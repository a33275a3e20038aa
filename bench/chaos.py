"""Kill anywhere (issue 29): a small grid (ddpg_her and ppo x 2 seeds on FetchReach) killed with SIGKILL at
random moments, the driver or one of its cells, and rerun after each kill; at the end every run's metrics
must equal those of an uninterrupted run of the same grid (every column but wall_s and cpu_s), with no
process left behind and no temp file.

    python bench/chaos.py [--kills 20] [--seed 0] [--out /tmp/chaos]
"""

from __future__ import annotations

import argparse
import csv
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

GRID = """summary = "chaos: a small grid killed anywhere"
tasks = ["FetchReach"]
agents = ["ddpg_her", "ppo"]
seeds = [0, 1]
steps = 2000
eval_every = 400
n_test = 2
[agent_overrides]
ddpg_her = ["n_cycles=2", "n_batches=5"]
ppo = ["n_cycles=1", "rollouts_per_cycle=2", "update_epochs=2"]
"""
TIMED = ("wall_s", "cpu_s")


def compare(grid: Path, out: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "testbed.cli", "compare", "--grid", str(grid), "--out", str(out)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def children(pid: int) -> list[int]:
    """The processes whose parent is pid (the driver's cells)."""
    out = []
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                if int((p / "stat").read_text().rsplit(")", 1)[1].split()[1]) == pid:
                    out.append(int(p.name))
            except (OSError, IndexError, ValueError):
                pass
    return out


def metrics(out: Path) -> dict[str, list[dict[str, str]]]:
    runs = {}
    for path in sorted(out.glob("runs/*/metrics.csv")):
        with open(path) as f:
            runs[path.parent.name] = [{k: v for k, v in r.items() if k not in TIMED} for r in csv.DictReader(f)]
    return runs


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--kills", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path("/tmp/chaos"))
    args = ap.parse_args()
    rng = random.Random(args.seed)
    shutil.rmtree(args.out, ignore_errors=True)
    args.out.mkdir(parents=True)
    grid = args.out / "grid.toml"
    grid.write_text(GRID)
    t0 = time.perf_counter()
    ref = compare(grid, args.out / "ref")
    assert ref.wait() == 0, ref.stderr.read()
    whole = time.perf_counter() - t0
    print(f"uninterrupted: {whole:.1f} s")
    chaos, kills = args.out / "chaos", []
    while len(kills) < args.kills:
        proc = compare(grid, chaos)
        time.sleep(rng.uniform(0.3, whole))
        if proc.poll() is not None:  # it finished before the kill: the grid is done; start it again from scratch
            shutil.rmtree(chaos)
            continue
        cells = children(proc.pid)
        victim = rng.choice([proc.pid, *cells]) if cells and rng.random() < 0.5 else proc.pid
        os.kill(victim, signal.SIGKILL)
        kills.append("driver" if victim == proc.pid else "cell")
        if victim != proc.pid:  # a cell died: the driver goes on, reports the failed cell and ends
            proc.wait(120)
        proc.wait(120)
        time.sleep(0.5)
    deadline = time.time() + 60  # cells of a killed driver get SIGTERM from the kernel: let them finish dying
    while time.time() < deadline and any(_mentions(p, str(chaos)) for p in Path("/proc").iterdir() if p.name.isdigit()):
        time.sleep(0.5)
    final = compare(grid, chaos)
    rc = final.wait()
    left = [p for p in Path("/proc").iterdir() if p.name.isdigit() and _mentions(p, str(chaos))]
    temps = [p for p in chaos.rglob("*") if ".tmp" in p.name]
    same = metrics(chaos) == metrics(args.out / "ref")
    print(f"kills: {len(kills)} ({kills.count('driver')} of the driver, {kills.count('cell')} of a cell); final rc "
          f"{rc}; results identical to the uninterrupted run: {same}; processes left: {len(left)}; temp files: "
          f"{len(temps)}; {time.perf_counter() - t0:.0f} s in all")
    sys.exit(0 if rc == 0 and same and not left and not temps else 1)


def _mentions(proc: Path, text: str) -> bool:
    try:
        return text in (proc / "cmdline").read_bytes().decode(errors="replace") and int(proc.name) != os.getpid()
    except OSError:
        return False


if __name__ == "__main__":
    main()
