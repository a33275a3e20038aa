"""BC test success per Fetch task with 25, 100 and 500 scripted demonstrations.

    python bench/bc_demos.py [--epochs 10] [--tasks FetchReach FetchPush FetchPickAndPlace]

Datasets are collected into a temporary MINARI_DATASETS_PATH; each BC run follows the shared protocol
(10 test episodes after every epoch, early stopping on the validation loss).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

SIZES = (25, 100, 500)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--epochs", type=int, default=10)
    p.add_argument("--tasks", nargs="+", default=["FetchReach", "FetchPush", "FetchPickAndPlace"])
    a = p.parse_args()
    tmp = Path(tempfile.mkdtemp())
    os.environ["MINARI_DATASETS_PATH"] = str(tmp / "minari")
    from demos.dataset import default_id
    from testbed.loop import resolve, train
    from testbed.tasks import get_task
    from testbed.types import Budget

    print("| task | demos | max test success (epoch) | final test success | epochs |")
    print("|---|---|---|---|---|")
    for name in a.tasks:
        for n in SIZES:
            dataset_id = default_id(get_task(name), "scripted").replace("-v0", f"-n{n}-v0")
            subprocess.run([sys.executable, "-m", "testbed.cli", "demos", "collect", "--task", name,
                            "--episodes", str(n), "--id", dataset_id, "--seed", str(n)], check=True,
                           stdout=subprocess.DEVNULL)
            run = resolve(name, "bc", 0, [f"demos={dataset_id}"], Budget(epochs=a.epochs), tmp / f"{name}-{n}")
            rows = train(run)
            s = [r["test_success_rate"] for r in rows]
            best = max(range(len(s)), key=lambda i: s[i])
            print(f"| {name} | {n} | {s[best]:.2f} ({best + 1}) | {s[-1]:.2f} | {len(rows)} |", flush=True)


if __name__ == "__main__":
    main()
