"""The error a ``torquematch`` verb raises for bad input."""


class CommandError(Exception):
    """Bad input to a verb (an option, a file, an environment variable): the entry point
    prints it as one line and exits 2."""
