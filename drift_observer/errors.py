"""Errors the command line reports as one line and a non-zero exit, without a traceback."""


class CliError(Exception):
    """A user-facing failure: bad input file, bad argument, rejected parameter.

    ``exit_code`` is what the process exits with (1 by default).
    """

    def __init__(self, message: str, exit_code: int = 1) -> None:
        super().__init__(message)
        self.exit_code = exit_code
