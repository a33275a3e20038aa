"""How the command line stops on SIGTERM (or Ctrl-C): at once while nothing is being written, by unwinding
the stack (so finally blocks close files and child processes, and the command prints how to go on) while
something is.

A signal raised as KeyboardInterrupt at an arbitrary point of start-up (inside an extension module's import or
a torch call) was seen to end the interpreter by SIGINT (exit -2) once in ~16 tries; before a run folder is
held there is nothing to clean up, so the command exits 130 there without unwinding. Library use (import
testbed) never sees these handlers: only the CLI installs them.
"""

from __future__ import annotations

import contextlib
import os
import signal
from collections.abc import Iterator


def pid_alive(pid: int) -> bool:
    """Whether a process with this pid exists (signal 0 asks without sending; any POSIX system), e.g. the
    writer whose pid names a temp file or a staging folder: one that is gone was killed mid-write."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # it exists, owned by someone else
        return True
    return True


def stop_now(signum: int, frame: object) -> None:
    """Nothing is being written: say so and exit 130 at once."""
    os.write(2, b"interrupted\n")
    os._exit(130)


def unwind(signum: int, frame: object) -> None:
    """Something is being written: unwind as Ctrl-C does (finally blocks run; the command's hint is printed)."""
    raise KeyboardInterrupt


@contextlib.contextmanager
def unwinding() -> Iterator[None]:
    """Inside the block a SIGTERM or Ctrl-C unwinds the stack; outside it, where the CLI installed stop_now,
    it stops at once. Where the CLI did not install stop_now (a library caller), the block changes nothing."""
    if signal.getsignal(signal.SIGTERM) is not stop_now:
        yield
        return
    interactive = signal.getsignal(signal.SIGINT) is stop_now
    signal.signal(signal.SIGTERM, unwind)
    if interactive:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, stop_now)
        if interactive:
            signal.signal(signal.SIGINT, stop_now)
