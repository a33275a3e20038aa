"""How durations read in logs and progress lines."""


def format_duration(seconds: float) -> str:
    """12 s, 7 min, 3.4 h."""
    if seconds < 60:
        return f"{seconds:.0f} s"
    return f"{seconds / 60:.0f} min" if seconds < 5400 else f"{seconds / 3600:.1f} h"
