"""Kill anywhere (issue 29): a small grid (ddpg_her and ppo x 2 seeds on FetchReach) killed with SIGKILL at
random moments, the driver or one of its cells, and rerun after each kill; at the end every run's metrics
must equal those of an uninterrupted run of the same grid (every column but wall_s and cpu_s), with no
process left behind and no temp file. Then the same for `testbed demos collect` (the command or its collector
worker killed): after each kill the dataset is absent or whole and replays exactly. The drills live in
tests/chaos.py, which the suite's tests/cli/test_chaos.py runs too.

    python bench/chaos.py [--kills 20] [--collect-kills 6] [--seed 0] [--out /tmp/chaos]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # the repository root, for tests.chaos

from tests.chaos import collect_drill, grid_drill  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--kills", type=int, default=20, help="kills of the grid")
    ap.add_argument("--collect-kills", type=int, default=6, help="kills of `demos collect` (0: skip it)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the kill moments and victims")
    ap.add_argument("--out", type=Path, default=Path("/tmp/chaos"))
    args = ap.parse_args()
    drills = [("grid", grid_drill(args.out / "grid", args.kills, args.seed))]
    if args.collect_kills:
        drills.append(("demos collect", collect_drill(args.out / "demos", args.collect_kills, args.seed)))
    for what, drill in drills:
        print(drill.summary(what))
    sys.exit(1 if any(drill.problems for _, drill in drills) else 0)


if __name__ == "__main__":
    main()
