"""How durations and tables read in logs, progress lines and piped output."""

import os
import sys
from typing import Any


def format_duration(seconds: float) -> str:
    """12 s, 7 min, 3.4 h."""
    if seconds < 60:
        return f"{seconds:.0f} s"
    return f"{seconds / 60:.0f} min" if seconds < 5400 else f"{seconds / 3600:.1f} h"


def make_console() -> Any:
    """A rich Console; when stdout is a file or a pipe (and COLUMNS is not set) one wide enough that tables
    print whole instead of being cut at rich's default 80 columns (`testbed tasks | grep Hand`)."""
    from rich.console import Console

    piped = not sys.stdout.isatty() and "COLUMNS" not in os.environ
    return Console(width=PIPED_WIDTH if piped else None)


PIPED_WIDTH = 1000
"""the columns a console has when stdout is not a terminal"""
