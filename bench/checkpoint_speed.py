"""How long a run's checkpoint takes to write: ndarrays pickled (torch.save as it was) against raw storage.

    python bench/checkpoint_speed.py RUN_DIR [--repeats 2]

Loads RUN_DIR/checkpoint.pt, then writes it into a temporary folder beside it, alternately with plain
torch.save (numpy arrays pickled) and with testbed.runs.save_checkpoint (arrays as tensor storage), fsync
included in both. Prints the checkpoint's size and the median seconds of each.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

import torch

from testbed.runs import load_checkpoint, save_checkpoint


def pickled(run_dir: Path, state: dict) -> None:
    """The checkpoint as written before raw storage: torch.save of the state as it is, then fsync."""
    path = run_dir / "checkpoint.pt"
    torch.save(state, path)
    with open(path, "rb+") as f:
        os.fsync(f.fileno())


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("run_dir", type=Path)
    p.add_argument("--repeats", type=int, default=2)
    args = p.parse_args()
    state = load_checkpoint(args.run_dir)
    times: dict[str, list[float]] = {"pickled": [], "raw": []}
    with tempfile.TemporaryDirectory(dir=args.run_dir.parent) as tmp:
        for _ in range(args.repeats):
            for name, write in (("pickled", pickled), ("raw", save_checkpoint)):
                t = time.perf_counter()
                write(Path(tmp), state)
                times[name].append(time.perf_counter() - t)
                size = (Path(tmp) / "checkpoint.pt").stat().st_size
    old, new = statistics.median(times["pickled"]), statistics.median(times["raw"])
    print(f"{args.run_dir}: checkpoint {size / 2**30:.2f} GiB; pickled ndarrays {old:.2f} s, raw storage "
          f"{new:.2f} s ({old / new:.1f}x)")


if __name__ == "__main__":
    main()
