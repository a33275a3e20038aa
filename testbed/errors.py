"""The error types the CLI prints as one line and exit 2: bad user input, and a worker that died under a command."""


class UserError(Exception):
    """Bad input from the user (a name, a number, a file). The message says what is wrong and what is valid."""


class WorkerDied(UserError):
    """A process the command started (an env worker) died under it, e.g. killed: not bad input, but reported
    the same way, one line and exit 2, as what was written stays consistent and a rerun goes on."""


MISFIT = " (its networks have other sizes or parts: trained with other settings?)"
"""why a checkpoint's state does not load into an agent built from its config"""


def why(e: BaseException) -> str:
    """Why a file could not be read, in the words a user acts on rather than an exception's class name:
    the system's reason for an OSError ("is a directory", "permission denied"), else that its content is not
    what was expected (a truncated file, another program's file, a file of another version)."""
    if isinstance(e, OSError) and e.strerror:
        return e.strerror.lower()
    return "damaged, truncated or of another format"
