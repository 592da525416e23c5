"""Errors a user can cause, each with an exit code and a hint.

The CLI prints ``RailsightError`` as one line (message and hint) without a
traceback and exits with ``exit_code``.  Library code raises the most specific
kind below; anything else escaping to the CLI is a bug and keeps its traceback.
"""

from __future__ import annotations


class RailsightError(Exception):
    """Base class of errors caused by input, settings or the environment.

    Parameters
    ----------
    message
        What was wrong, naming the file or setting.
    hint
        What the user can do about it (optional).
    exit_code
        Process exit code used by the CLI; subclasses set a default.
    """

    exit_code: int = 1

    def __init__(self, message: str, hint: str | None = None, exit_code: int | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.hint = hint
        if exit_code is not None:
            self.exit_code = exit_code

    def __str__(self) -> str:
        if self.hint:
            return f"{self.message} ({self.hint})"
        return self.message


class ParameterError(RailsightError):
    """A command-line parameter or setting has an impossible value."""

    exit_code = 2


class ConfigError(RailsightError):
    """``railsight.yaml`` or another settings file is invalid."""

    exit_code = 2


class InputError(RailsightError):
    """An input file is missing, unreadable or does not hold what it should."""

    exit_code = 3


class FormatError(InputError):
    """An input file is readable but its content is malformed."""


class ProjectError(RailsightError):
    """The project folder is missing, incomplete, or a stage's inputs are absent."""

    exit_code = 4


class ProcessingError(RailsightError):
    """The data could not be processed to a result (e.g. too few usable views)."""

    exit_code = 5
