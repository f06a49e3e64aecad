"""Typed exceptions. Every user-facing error derives from `BindgenError`.

Messages name the bad value and, where there is a closed set, the valid choices, so the CLI can
print `str(err)` as one line and exit non-zero.
"""

from __future__ import annotations

from collections.abc import Iterable


class BindgenError(Exception):
    """Root of all bindgen errors."""


class ConfigError(BindgenError, ValueError):
    """A configuration value is invalid."""


class UnknownChoiceError(ConfigError):
    """A name is not one of a closed set of choices."""

    def __init__(self, what: str, value: object, choices: Iterable[str]):
        self.what = what
        self.value = value
        self.choices = sorted(choices)
        super().__init__(f"unknown {what} {value!r}; valid choices: {', '.join(self.choices)}")


class OutputExistsError(BindgenError, FileExistsError):
    """The output path exists and overwrite was not requested."""


class ShapeError(BindgenError, ValueError):
    """A tensor or array has the wrong shape, dtype or device."""


class Interrupted(BindgenError):
    """A run was stopped by a signal after saving what it needs to resume.

    Attributes:
        signum: The signal (SIGTERM = 15, SIGINT = 2); the CLI exits with 128 + signum.
    """

    def __init__(self, message: str, signum: int):
        self.signum = int(signum)
        super().__init__(message)


def choice(what: str, value: str, choices: Iterable[str]) -> str:
    """Returns `value` if it is one of `choices`, else raises `UnknownChoiceError`."""
    choices = list(choices)
    if value not in choices:
        raise UnknownChoiceError(what, value, choices)
    return value
