"""Splice the benchmark's leaderboard (bench/manipulation/leaderboard.md, written by `testbed report`) into the
top of README.md and bench/RESULTS.md, between their leaderboard markers.

    testbed report bench/manipulation && python bench/leaderboard.py
"""

from __future__ import annotations

import os
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
START, END = "<!-- leaderboard:start -->", "<!-- leaderboard:end -->"


def splice(path: Path, board: str, source: str) -> None:
    """Replace what lies between the markers in `path` with the board (the markers must be there)."""
    text = path.read_text()
    if START not in text or END not in text:
        sys.exit(f"error: {path} has no {START} ... {END} markers")
    block = f"{START}\n{board.strip()}\n\n{source}\n{END}"
    path.write_text(re.sub(re.escape(START) + ".*?" + re.escape(END), lambda _: block, text, flags=re.S))


def main() -> None:
    folder = (Path(sys.argv[1]) if len(sys.argv) > 1 else ROOT / "bench" / "manipulation").resolve()
    board = (folder / "leaderboard.md").read_text()
    rel = folder.relative_to(ROOT)
    for path in (ROOT / "README.md", ROOT / "bench" / "RESULTS.md"):
        report = os.path.relpath(folder / "report.md", path.parent)
        splice(path, board, f"Generated from `{rel}` by `testbed report {rel} && python bench/leaderboard.py` "
               "(IQM [95% stratified-bootstrap interval] over seeds; final success: the mean of the last 3 "
               "evaluations; env steps to 0.9: the first evaluation at which it and the next two average >= 0.9; "
               f"CPU-hours: the runs' own CPU time). The full report, with the protocol and every row's settings: "
               f"[{rel}/report.md]({report}).")


if __name__ == "__main__":
    main()
