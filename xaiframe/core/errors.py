"""The error type CLI commands raise for bad user input (one line, exit code 2)."""


class UsageError(Exception):
    """Bad input from the command line: printed as ``xaiframe: error: ...``, exit code 2."""
