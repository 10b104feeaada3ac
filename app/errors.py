"""Errors the command line reports to the user without a traceback."""


class CliError(Exception):
    """A user-facing error: printed as one line, exit status 2."""
