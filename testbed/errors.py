"""The one error type for bad user input: the CLI prints its message on one line and exits 2."""


class UserError(Exception):
    """Bad input from the user (a name, a number, a file). The message says what is wrong and what is valid."""
