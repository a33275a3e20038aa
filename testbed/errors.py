"""The error types the CLI prints as one line and exit 2: bad user input, and a worker that died under a command."""


class UserError(Exception):
    """Bad input from the user (a name, a number, a file). The message says what is wrong and what is valid."""


class WorkerDied(UserError):
    """A process the command started (an env worker) died under it, e.g. killed: not bad input, but reported
    the same way, one line and exit 2, as what was written stays consistent and a rerun goes on."""
