"""The one exception family of fgslam: every error a user can cause is an ``FgslamError``."""

from __future__ import annotations


class FgslamError(Exception):
    """Base class of all errors fgslam raises on purpose.

    The CLI prints ``str(error)`` as one line and exits with code 1, so messages must say
    what is wrong and where (file, line/row, field) in a single sentence.
    """


class InputError(FgslamError):
    """Malformed or inconsistent user input (files, arrays, parameters)."""

    def __init__(self, message: str, *, path: object | None = None, line: int | None = None):
        where = ""
        if path is not None:
            where = f"{path}"
            if line is not None:
                where += f":{line}"
            where += ": "
        super().__init__(where + message)
        self.path = path
        self.line = line


class ConfigError(FgslamError):
    """An invalid configuration value."""


class OutputExistsError(FgslamError):
    """An output directory already holds results and ``force`` was not given."""


class FgslamWarning(UserWarning):
    """Input that is accepted but doubtful (e.g. a log written by an older fgslam, without row counts)."""
